"""Online CAM reference generator for push recovery (paper Sec. III-C, eqs. 22-27).

The generator turns the ankle-strategy contact torque of the virtual stance foot,
``tau_ankle_v`` (eq. 19), into a reference centroidal angular momentum ``l_ref_c`` (CAM) and its
rate ``ldot_ref_c``, the input of the CAM-based motion optimization (Sec. III-A). It runs
independently per axis i in {x, y, z} of the (world-aligned) virtual stance foot, through four
phases (``phase`` values):

0. idle: before the first push; ``l_ref = ldot_ref = 0``.
1. CAM generation, active while the ankle torque leaves the band spanned by the thresholds
   ``tau_thres = alpha tau_min/max`` (eq. 23), i.e. ``tau_ankle > alpha tau_max`` or
   ``tau_ankle < alpha tau_min``. The rate is the excess over the threshold on the exceeded side
   (eq. 24), ``ldot_ref = tau_thres - tau_ankle``, and ``l_ref`` its explicit-Euler integral,
   ``l_ref[k] = l_ref[k-1] + dt ldot_ref[k]``. A push above ``alpha tau_max`` thus generates
   negative CAM, whose rate ``ldot_ref = tau_hip`` (eq. 21) brings ``tau_v = tau_hip +
   tau_ankle`` (eq. 19) back onto the threshold.
2. CAM reduction: from the tick after the last phase-1 tick (time t2), the cubic of eq. (25),

       l_ref(t) = a0 + a1 s + a2 s^2 + a3 s^3,      s = (t - t2) / T in [0, 1],

   with the boundary conditions ``l(0) = l2`` and ``l'(0) / T = ldot2`` (the last phase-1
   ``l_ref`` and ``ldot_ref``: C1 continuity, no jump in ``tau_hip``), ``l(1) = 0`` and
   ``l'(1) = 0``, hence

       a0 = l2,   a1 = ldot2 T,   a2 = -3 l2 - 2 ldot2 T,   a3 = 2 l2 + ldot2 T,

   evaluated in the equivalent cubic-Hermite form ``l = (1 - s)^2 (l2 (1 + 2 s) + a1 s)``,
   ``dl/ds = (1 - s) (a1 (1 - 3 s) - 6 l2 s)``, which vanish exactly (not only up to rounding)
   at ``s = 1``. Its duration is eq. (26), ``T = 3 |l2| / (2 ldot_max)``, with eq. (27)
   ``ldot_max = beta max |ldot_ref|`` over that phase 1 (the running maximum is reset whenever a
   new phase 1 starts).
3. posture recovery: ``l_ref = ldot_ref = 0`` (the posture task of the motion optimizer then
   returns the robot to its reference pose).

A new excursion past a threshold starts phase 1 again at any time (from phases 0, 2 or 3),
continuing from the current ``l_ref``.

Peak rate of phase 2. Eq. (26) is exactly the duration for which the cubic with zero initial
slope (``ldot2 = 0``, the continuous-time case: ``tau_ankle`` is continuous, so eq. 24 vanishes at
t2) has peak rate ``6 |l2| s (1 - s) / T = 3 |l2| / (2 T) = ldot_max`` at ``s = 1/2``. With the
C1 initial slope, let ``r = ldot2 T / l2 = 3 ldot2 sign(l2) / (2 ldot_max)`` (``r >= 0`` when the
last phase-1 rate still drives ``l_ref`` away from zero, the usual case, ``|r| = O(dt)`` for a
smooth ankle torque). The rate towards zero then peaks at ``s* = (3 + 2 r) / (3 (2 + r))`` with

    max |ldot_ref| = ldot_max * 2 (r + 3)^2 / (9 (r + 2))   (= ldot_max (1 + r/6 + O(r^2))),

valid for ``r >= -3/2`` (``s*`` in [0, 1]); for ``r > 3 / sqrt(2)`` the initial outward rate
``|ldot2|`` is the larger one. The paper's T is kept as is, so the peak rate differs from
``ldot_max`` by the factor above (above 1 for r > 0, ~1 + r/6; below 1 for -3/2 < r < 0);
``tests/test_cam_reference.py`` checks this relation for a smooth and an abrupt release.

Discrete time. One call of ``step`` is one control tick of length ``dt``; ``out.l_ref`` is the
reference at the end of the tick. The k-th phase-2 tick (k = 1, 2, ...) evaluates the cubic at
``s = min(k dt / T, 1)``, t2 being the start of the first phase-2 tick; phase 2 lasts the
ticks that start before ``t2 + T`` (``ceil(T / dt)``, up to rounding of the accumulated time),
the last of which gives exactly ``l_ref = ldot_ref = 0``. T is clamped to ``>= dt`` (degenerate
``l2 = 0`` or ``ldot_max = 0``, e.g. ``beta = 0``): phase 2 then lasts one tick.

Storage bound (not in the paper). The paper's phase 1 lasts as long as the ankle torque stays
past the threshold, however much CAM that asks for; but the trunk and arms can hold only so
much within their velocity and position limits, and once the motion optimization cannot follow,
the commanded CAM falls back at a rate the support cannot carry (docs/cam.md measures this for
pushes from behind). With
``CamRefParams.l_max`` set, phase 1 also ends on the tick its ``|l_ref|`` reaches ``l_max``
(clipped there; the tick's ``ldot_ref`` is the rate actually realized, which phase 2 continues
C1 from), and phase 2 starts on the next tick even though the ankle torque may still be past
the threshold. The axis is then disarmed: no phase 1 starts again until ``tau_ankle`` has been
back inside the band once, and none while ``|l_ref| >= l_max`` (phase 2's overshoot, below).
The bound applies to phase 1: phase 2's cubic, starting with the outward rate ``ldot2``, peaks
at ``phase2_overshoot_factor(r) l_max`` (``r = ldot2 T / l2 <= 1.5 / beta`` here, e.g. factor
1.38 for r = 3.75). ``l_max = None`` (the default) or ``inf`` is the paper's generator exactly.

Everything is pure ``jnp`` and branch-free (``jnp.where`` per axis): ``step`` can be ``jit``-ed,
``vmap``-ed over parameters and states, scanned, and differentiated in forward mode w.r.t.
``alpha``, ``beta`` and the torques. The derivative is that of the active phase's formula; it
ignores the discrete phase switches (a switch time moves with the inputs), but it is finite.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "GENERATION",
    "IDLE",
    "PHASE_NAMES",
    "POSTURE_RECOVERY",
    "REDUCTION",
    "CamRefOutput",
    "CamRefParams",
    "CamRefState",
    "init_state",
    "phase2_overshoot_factor",
    "phase2_peak_rate_factor",
    "rollout",
    "step",
    "torque_limits",
]

IDLE, GENERATION, REDUCTION, POSTURE_RECOVERY = 0, 1, 2, 3
PHASE_NAMES = ("idle", "CAM generation", "CAM reduction", "posture recovery")


class CamRefParams(NamedTuple):
    """Design parameters per axis (x, y, z) of the virtual stance foot.

    Attributes:
        alpha: (3,) threshold factor of eq. (23), in [0, 1] (paper: 0.7-0.9 work well); the hip
            strategy starts when ``tau_ankle`` passes ``alpha tau_max`` or ``alpha tau_min``.
        beta: (3,) reduction-speed factor of eq. (27), in (0, 1] (paper: 0.3-0.5); larger beta,
            shorter phase 2.
        l_max: (3,) N m s, > 0, or None (the default: the paper's generator, no bound). Not in
            the paper: the |l_ref| at which phase 1 ends (see "Storage bound" in the module
            docstring). ``inf`` entries leave their axis unbounded.
    """

    alpha: jax.Array
    beta: jax.Array
    l_max: jax.Array | None = None

    @classmethod
    def make(cls, alpha=0.9, beta=0.4, l_max=None, dtype=None) -> CamRefParams:
        """From numbers or (3,) arrays; scalars apply to all axes (paper, Sec. IV: 0.9, 0.4)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return cls(
            alpha=jnp.broadcast_to(jnp.asarray(alpha, dtype), (3,)),
            beta=jnp.broadcast_to(jnp.asarray(beta, dtype), (3,)),
            l_max=None if l_max is None else jnp.broadcast_to(jnp.asarray(l_max, dtype), (3,)),
        )


class CamRefState(NamedTuple):
    """Generator state carried between ticks; every field (3,), one entry per axis x, y, z.

    Attributes:
        phase: int32, phase of the last tick (0 idle, 1 generation, 2 reduction, 3 recovery).
        l_ref: N m s, reference CAM at the end of the last tick.
        ldot_ref: N m, reference CAM rate of the last tick.
        t_phase2: s, time since the start t2 of the current phase 2 at the end of the last tick
            (0 in phases 0 and 1; frozen in phase 3).
        T: s, duration of the current (or last) phase 2, eq. (26), clamped to >= dt.
        l2: N m s, l_ref at t2 (initial value of the cubic, eq. 25).
        ldot2: N m, last phase-1 ldot_ref (initial slope of the cubic, C1).
        ldot_peak: N m, running max |ldot_ref| of the current (or last) phase 1 (eq. 27 before
            the factor beta); reset when a new phase 1 starts.
        armed: bool, whether an excursion past the threshold may start phase 1. False from the
            tick a storage bound (``CamRefParams.l_max``) ended phase 1 until ``tau_ankle`` is
            back inside the band; always True without a bound.
    """

    phase: jax.Array
    l_ref: jax.Array
    ldot_ref: jax.Array
    t_phase2: jax.Array
    T: jax.Array
    l2: jax.Array
    ldot2: jax.Array
    ldot_peak: jax.Array
    armed: jax.Array


class CamRefOutput(NamedTuple):
    """This tick's reference, per axis (3,).

    Attributes:
        l_ref: N m s, reference CAM l_ref_c (end of the tick), world-aligned virtual-foot axes.
        ldot_ref: N m, its rate ldot_ref_c (= the hip torque tau_hip_v asked for, eq. 21).
        phase: int32, phase of this tick.
    """

    l_ref: jax.Array
    ldot_ref: jax.Array
    phase: jax.Array


def init_state(dtype=None) -> CamRefState:
    """All axes idle (phase 0), ``l_ref = 0``; floats of ``dtype`` (default: jax's float)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    z = jnp.zeros(3, dtype)
    return CamRefState(
        phase=jnp.zeros(3, jnp.int32),
        l_ref=z,
        ldot_ref=z,
        t_phase2=z,
        T=z,
        l2=z,
        ldot2=z,
        ldot_peak=z,
        armed=jnp.ones(3, bool),
    )


def torque_limits(f_vz, cop_min_xy, cop_max_xy, tau_z_max) -> tuple[jax.Array, jax.Array]:
    """Contact-torque limits of the virtual stance foot, eq. (22): ``(tau_min, tau_max)``, (3,) N m.

    Conventions: ``(f_v, tau_v)`` is the total ground-reaction wrench on the robot at the virtual
    foot centre x_v, world-aligned axes, ``f_vz > 0`` pushing up. A CoP p at the sole plane gives
    ``tau_v = p x f_v``, so ``tau_x = p_y f_z`` and ``tau_y = -p_x f_z``, i.e. eq. (22)
    ``p_v = (-tau_y, tau_x) / f_z``. With p_v in the rectangle ``[cop_min, cop_max]`` (relative to
    x_v, world x/y):

        tau_x in [f_z y_min, f_z y_max],   tau_y in [-f_z x_max, -f_z x_min],
        tau_z in [-tau_z_max, tau_z_max]   (predefined, [21], [22]).

    ``tau_min < 0 < tau_max`` (as ``step`` assumes) holds when the rectangle contains x_v and
    ``f_z > 0``. ``f_vz`` is clamped to >= 0 (no contact: zero xy limits).

    Args:
        f_vz: () N, total vertical contact force.
        cop_min_xy, cop_max_xy: (2,) m, corners (x_min, y_min), (x_max, y_max) of the support
            rectangle relative to the virtual foot centre.
        tau_z_max: () or broadcastable, N m, bound on |tau_z| (>= 0).
    """
    f = jnp.maximum(jnp.asarray(f_vz), 0.0)
    cop_min_xy = jnp.asarray(cop_min_xy)
    cop_max_xy = jnp.asarray(cop_max_xy)
    tz = jnp.asarray(tau_z_max)
    x_min, y_min = cop_min_xy[..., 0], cop_min_xy[..., 1]
    x_max, y_max = cop_max_xy[..., 0], cop_max_xy[..., 1]
    tau_min = jnp.stack(jnp.broadcast_arrays(f * y_min, -f * x_max, -tz), axis=-1)
    tau_max = jnp.stack(jnp.broadcast_arrays(f * y_max, -f * x_min, tz), axis=-1)
    return tau_min, tau_max


def phase2_peak_rate_factor(r):
    """Peak |rate| of the phase-2 cubic towards zero over ``ldot_max``: ``2 (r+3)^2 / (9 (r+2))``.

    ``r = ldot2 T / l2`` (dimensionless initial slope; see the module docstring), valid for
    ``r >= -3/2``; 1 for ``r = 0``.
    """
    return 2.0 * (r + 3.0) ** 2 / (9.0 * (r + 2.0))


def phase2_overshoot_factor(r):
    """Peak |l_ref| of the phase-2 cubic over |l2|: ``(1 - s)^2 (1 + (2 + r) s)`` at
    ``s = r / (3 (2 + r))`` for ``r > 0`` (the last phase-1 rate still drives ``l_ref`` outward),
    1 for ``r <= 0``; ``r = ldot2 T / l2`` as in ``phase2_peak_rate_factor``.
    """
    r = jnp.maximum(jnp.asarray(r), 0.0)
    s = r / (3.0 * (2.0 + r))
    return (1.0 - s) ** 2 * (1.0 + (2.0 + r) * s)


def _phase2_duration(l2, ldot_peak, beta, dt):
    """Eq. (26) with eq. (27): ``T = 3 |l2| / (2 beta ldot_peak)``, clamped to >= dt."""
    ldot_max = beta * ldot_peak
    ok = ldot_max > 0.0
    # Double-where: ldot_max = 0 (beta = 0, or no phase-1 rate) would divide by zero and give a NaN
    # tangent even where the result is masked; divide by a harmless 1 there and mask.
    safe = jnp.where(ok, ldot_max, 1.0)
    T = jnp.where(ok, 1.5 * jnp.abs(l2) / safe, 0.0)
    return jnp.maximum(T, dt)  # l2 = 0 or ldot_max = 0: the shortest phase 2, one tick


def _cubic(l2, ldot2, T, s):
    """Eq. (25) at s in [0, 1] (Hermite form, exact zeros at s = 1): (l, dl/dt)."""
    a1 = ldot2 * T
    one_s = 1.0 - s
    l = one_s * one_s * (l2 * (1.0 + 2.0 * s) + a1 * s)
    dl_ds = one_s * (a1 * (1.0 - 3.0 * s) - 6.0 * l2 * s)
    return l, dl_ds / T  # T >= dt > 0: safe


def _soft_hinge(x, temperature: float):
    """``max(x, 0)`` smoothed: ``k softplus(x / k)`` for temperature ``k > 0`` (N m)."""
    return temperature * jax.nn.softplus(x / temperature)


def step(
    params: CamRefParams,
    state: CamRefState,
    tau_ankle,
    tau_min,
    tau_max,
    dt,
    smoothing: float = 0.0,
) -> tuple[CamRefState, CamRefOutput]:
    """One tick of the CAM reference generator (eqs. 23-27), every axis independently.

    Args:
        params: ``CamRefParams`` (alpha, beta: (3,)).
        state: ``CamRefState`` after the previous tick (``init_state()`` at the start).
        tau_ankle: (3,) N m, ankle-strategy contact torque of the virtual stance foot this tick
            (eq. 19), world-aligned axes at the virtual foot centre (see ``torque_limits``).
        tau_min, tau_max: (3,) N m, contact-torque limits this tick, ``tau_min < 0 < tau_max``
            (eq. 22 for x, y via ``torque_limits``; predefined for z).
        dt: () s, tick length (> 0).
        smoothing: static, N m, temperature k of the smoothed threshold logic (0: the exact
            logic of eqs. 23-24, the default). With ``k > 0`` the phase-1 rate of eq. (24) is the
            soft hinge ``ldot1 = -k softplus((tau_ankle - alpha tau_max) / k) + k softplus((alpha
            tau_min - tau_ankle) / k)`` (the exact ``thres - tau_ankle`` outside the band, 0
            inside, as k -> 0), and the tick's output is blended between the phase-1 value and
            the value of the other phases with the weight ``sigmoid(d / k)``, d the signed
            excess over the nearer threshold (> 0 outside the band), so that ``l_ref`` and
            ``ldot_ref`` are continuous in alpha and tau_ankle at the threshold crossing. The
            phase bookkeeping (``phase``, the start of phase 2, eq. 26's T, the peak of eq. 27)
            keeps the exact decisions. See docs/tuning.md for the bias this introduces.

    Returns:
        ``(state, out)``: the new state and ``CamRefOutput`` (l_ref, ldot_ref, phase) of this tick.
    """
    if smoothing < 0:
        raise ValueError(f"smoothing must be >= 0, got {smoothing}")
    alpha, beta = params.alpha, params.beta
    prev = state.phase
    dt = jnp.asarray(dt, state.l_ref.dtype)

    # Phase 1 (eqs. 23, 24): excursion past the threshold on either side.
    thr_max, thr_min = alpha * tau_max, alpha * tau_min
    above, below = tau_ankle > thr_max, tau_ankle < thr_min
    outside = above | below
    bounded = params.l_max is not None  # static: the paper's generator has no storage bound
    if bounded:
        # A (re)start needs the axis armed and |l_ref| below the bound: inside phase 2's overshoot
        # hump (up to phase2_overshoot_factor * l_max) a restart would clip l_ref back to l_max
        # in one tick, a jump of up to 0.4 l_max (and a spike of its rate).
        ready = state.armed & (jnp.abs(state.l_ref) < params.l_max)
        push = outside & ready
    else:
        push = outside
    thres = jnp.where(above, thr_max, thr_min)
    ldot1 = thres - tau_ankle
    if smoothing > 0:
        d_hi, d_lo = tau_ankle - thr_max, thr_min - tau_ankle
        ldot1 = _soft_hinge(d_lo, smoothing) - _soft_hinge(d_hi, smoothing)
        weight = jax.nn.sigmoid(jnp.maximum(d_hi, d_lo) / smoothing)
        if bounded:
            weight = jnp.where(ready, weight, 0.0)  # not ready: no phase-1 contribution
    l1 = state.l_ref + dt * ldot1  # explicit Euler from the current l_ref (also on a restart)
    armed = state.armed
    if bounded:
        # Storage bound: phase 1 stops building CAM at |l_ref| = l_max, and this is its last
        # tick; the rate reported is the one realized (the C1 slope phase 2 starts from).
        hit = push & (jnp.abs(l1) >= params.l_max)
        l1 = jnp.clip(l1, -params.l_max, params.l_max)
        ldot1 = jnp.where(hit, (l1 - state.l_ref) / dt, ldot1)  # dt > 0
        # Disarmed until the ankle torque is back inside the band, so that the excursion that
        # hit the bound does not restart phase 1 on the next tick.
        armed = jnp.where(hit, False, jnp.where(outside, state.armed, True))
    peak1 = jnp.where(
        prev == GENERATION, jnp.maximum(state.ldot_peak, jnp.abs(ldot1)), jnp.abs(ldot1)
    )

    # Phase 2 (eqs. 25-27): entered on the first tick after phase 1, from the last phase-1 values.
    entering = (prev == GENERATION) & ~push
    T = jnp.where(entering, _phase2_duration(state.l_ref, state.ldot_peak, beta, dt), state.T)
    l2 = jnp.where(entering, state.l_ref, state.l2)
    ldot2 = jnp.where(entering, state.ldot_ref, state.ldot2)
    t_start = jnp.where(entering, 0.0, state.t_phase2)  # time since t2 at this tick's start
    in_reduction = (entering | (prev == REDUCTION)) & ~push & (t_start < T)
    t_end = t_start + dt
    s = jnp.minimum(t_end / T, 1.0)
    l_c, ldot_c = _cubic(l2, ldot2, T, s)

    phase = jnp.where(
        push,
        GENERATION,
        jnp.where(in_reduction, REDUCTION, jnp.where(prev == IDLE, IDLE, POSTURE_RECOVERY)),
    ).astype(jnp.int32)
    zero = jnp.zeros_like(l1)
    if smoothing > 0:
        # The value of the other phases as if this tick were not phase 1 (continuous blend).
        entering_np = prev == GENERATION
        T_np = jnp.where(
            entering_np, _phase2_duration(state.l_ref, state.ldot_peak, beta, dt), state.T
        )
        l2_np = jnp.where(entering_np, state.l_ref, state.l2)
        ldot2_np = jnp.where(entering_np, state.ldot_ref, state.ldot2)
        t0_np = jnp.where(entering_np, 0.0, state.t_phase2)
        red_np = (entering_np | (prev == REDUCTION)) & (t0_np < T_np)
        l_np, ldot_np = _cubic(l2_np, ldot2_np, T_np, jnp.minimum((t0_np + dt) / T_np, 1.0))
        l_other = jnp.where(red_np, l_np, zero)
        ldot_other = jnp.where(red_np, ldot_np, zero)
        l_ref = weight * l1 + (1.0 - weight) * l_other
        ldot_ref = weight * ldot1 + (1.0 - weight) * ldot_other
    else:
        l_ref = jnp.where(push, l1, jnp.where(in_reduction, l_c, zero))
        ldot_ref = jnp.where(push, ldot1, jnp.where(in_reduction, ldot_c, zero))
    t_phase2 = jnp.where(
        phase == REDUCTION, t_end, jnp.where(phase == POSTURE_RECOVERY, t_start, zero)
    )
    new = CamRefState(
        phase=phase,
        l_ref=l_ref,
        ldot_ref=ldot_ref,
        t_phase2=t_phase2,
        T=T,
        l2=l2,
        ldot2=ldot2,
        ldot_peak=jnp.where(push, peak1, state.ldot_peak),
        armed=armed,
    )
    return new, CamRefOutput(l_ref=l_ref, ldot_ref=ldot_ref, phase=phase)


def rollout(
    params: CamRefParams,
    tau_ankle,
    tau_min,
    tau_max,
    dt,
    state: CamRefState | None = None,
    smoothing: float = 0.0,
) -> tuple[CamRefState, CamRefOutput]:
    """``step`` over a torque sequence with ``lax.scan``.

    Args:
        tau_ankle: (N, 3) N m, one row per tick.
        tau_min, tau_max: (N, 3) or (3,) N m (constant limits are broadcast).
        dt: () s.
        state: initial state (default ``init_state`` in the dtype of ``tau_ankle``).
        smoothing: static, N m, temperature of the smoothed threshold logic (see ``step``).

    Returns:
        ``(final state, outputs)`` with every output field stacked to (N, 3).
    """
    tau_ankle = jnp.asarray(tau_ankle)
    if state is None:
        state = init_state(tau_ankle.dtype)
    tau_min = jnp.broadcast_to(tau_min, tau_ankle.shape)
    tau_max = jnp.broadcast_to(tau_max, tau_ankle.shape)

    def body(st, xs):
        return step(params, st, *xs, dt, smoothing)

    return jax.lax.scan(body, state, (tau_ankle, tau_min, tau_max))
