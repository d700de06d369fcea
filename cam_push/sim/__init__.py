"""The simulation: the pushed robot under its controller in MJX, and what a run measures.

* ``push``: the push, a horizontal half-sine force pulse on the pelvis.
* ``rollout``: the closed loop: the controller at every 1 ms physics step, in one ``lax.scan``.
* ``summary``: what a rollout measures tick by tick besides its metrics (online peaks, the
  per-step record, the measured CoP).
* ``metrics``: fall / recovery detection and the recovery margin, accumulated online.
* ``contact_solve``: MJX's constraint solve with implicit forward-mode tangents.
* ``video``: finished rollouts rendered to H.264 MP4s and frame strips.
"""
