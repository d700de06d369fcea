"""What two separately compiled programs of one closed-loop rollout can promise.

Two jit compilations of the same float64 computation (a split scan against the whole one,
another batch shape or device count, a traced flag that changes nothing until it acts) fuse
and order their float operations differently, so each result may differ by ~eps = 2.2e-16
relative; the CPU's vector width and thread count change it further, so one machine's
bitwise agreement promises nothing on the next. The tests that compare such programs use the
bounds below; where a test compares one compiled function with itself, bit equality stays.

Per tick. Both QPs of the controller end with the polish (cam_push.qp): a solve of the KKT
system at the active set, to round-off (test_qp_sim: the in-loop wrench solutions match
quadprog to 2.4e-11). Its residual, ~1e-13 in the wrench QP's scaled units, over P's weakest
curvature (reg = 1e-3: the internal wrench between the feet) is 1e-10 units = 1e-8 N, and
through the leg Jacobians (<= 2.1 m summed) 3e-8 N m of joint torque (measured between the
profiled stages and the tick: 6e-10 N m, tests/test_bench.py).

Over a rollout the robot stays upright in. The closed loop is stable and damped there, so a
torque error of that size moves the state by its static compliance, not by its sum over the
ticks: the CoM and the CoP by 3e-8 N m / (m g = 777 N) = 4e-11 m, a free joint by
3e-8 N m / (k_f = 150 N m/rad) = 2e-10 rad. The slacks and the margin (normalized by 0.03 ..
0.2 m and 5 deg = 0.087 rad) and the summary's peaks then move by <= 3e-9 relative; measured
with every float input nudged by 4 and 64 ulps (the 0.3 s region batch): <= 2e-12.
``UPRIGHT_RTOL`` leaves 30x over the estimate; ``UPRIGHT_ATOL`` (in the compared quantity's own
unit: m, rad, N m s, all O(0.01 .. 10) here) covers the values that are ~0.

Once the robot falls, nothing is promised but the verdict. The fall is unstable: the same
nudge of 4 ulps grew to 2e-6 m at the fall time (a 90 N s push) and to 0.2 in the margin at
the end. Verdicts (recovered, status) are compared only for rows whose margin is at least
``VERDICT_MARGIN`` from 0, far beyond the 7.5e-4 measured between two programs of one fall
(tests/test_region.py); a fall's time is a tick, and a crossing that lands within round-off of
a tick boundary moves by one, so fall times are compared to ``FALL_TIME_ATOL``.
"""

from __future__ import annotations

UPRIGHT_RTOL = 1e-7
UPRIGHT_ATOL = 1e-9
VERDICT_MARGIN = 0.05
FALL_TIME_ATOL = 1e-3 + 1e-9  # s, one 1 ms tick (and the float time's rounding)
