# What `make quickstart` runs (CPU, about a minute): a 5 N s push from behind, double support.
name: quickstart
support: double
horizon_s: 2.0
push:
  start_s: 0.5
  impulse_Ns: 5.0
  direction_deg: 0.0
  duration_s: 0.1
controller:
  cam_enabled: false
