"""CAM-based whole-body motion optimization (paper Sec. III-A, eqs. 10-17).

Each tick, a box QP over the velocities ``xdot_a`` of the adjusted task DoF (eq. 13)::

    min  1/2 d_l' Q_l d_l + 1/2 d_p' Q_p d_p
    d_l = A_a xdot_a + A_u xdot_u^ref - l_ref            (14a)  CAM task
    d_p = xdot_a - xdot_a^d                               (14b)  posture task
    xdot_a^d = xdot_a^ref + K_p (x_a^ref - x_a^opt)       (16)
    max(K_a (x_lo - x_opt), v_lo) <= xdot_a <= min(K_a (x_hi - x_opt), v_hi)   (15), (17)

solved with ``cam_push.qp.solve_box_qp`` (warm-started). The optimized velocities are integrated
to the commanded positions ``x_a^opt`` and numerically differentiated to the commanded
accelerations; together with the unchanged DoF (held at their reference, ``xdot_u^ref = 0`` in
balancing, Sec. III-B) they form the balancer's ``Command`` (eq. 5), whose feedforward gives the
hip torque of eq. (21).

Adjusted DoF, as in the paper's experiments (Sec. IV-B), in the task-velocity order of eq. (2)
``xdot = (xdot_c, w_b, nu_r, nu_l, qdot_f)``: the hip angular velocity (3), the waist joint and
the first four joints of each arm (9); in single support also the swing (left) sole's
translational velocity (3). Position "limits" of the hip orientation and the swing sole are boxes
around the reference (``hip_range_rad``, ``swing_range_m``); the joints use the model's ranges
and velocity limits.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cam_push import qp, toro
from cam_push.dynamics import ModelIndex, PaperDynamics
from cam_push.wbc import Command, orientation_error

__all__ = [
    "ADJUSTED_ARM_JOINTS",
    "FULL_LIMITS",
    "BoxProblem",
    "JointLimitShare",
    "Layout",
    "MotionLimits",
    "MotionOptConfig",
    "MotionOptOutput",
    "MotionOptParams",
    "MotionOptState",
    "box_problem",
    "default_params",
    "init_state",
    "layout",
    "motion_limits",
    "step",
]

# The first four joints of each arm (shoulder sagittal, frontal, self rotation, elbow).
ADJUSTED_ARM_JOINTS = (*toro.JOINT_GROUPS["right_arm"][:4], *toro.JOINT_GROUPS["left_arm"][:4])
_ADJUSTED_JOINTS = (*toro.JOINT_GROUPS["waist"], *ADJUSTED_ARM_JOINTS)


class JointLimitShare(NamedTuple):
    """Shares of the model's joint limits that eq. (17) lets the commanded motion use (static,
    hashable; 1, 1: the limits as in the paper). The balancer tracks the command through an
    impedance and overshoots it, so below 1 leaves room for that (docs/cam.md, measured)."""

    rate: float = 1.0  # of the joint velocity limits
    range: float = 1.0  # of the joint position range, centred on its middle


FULL_LIMITS = JointLimitShare()  # the paper: all of the model's limits


@dataclasses.dataclass(frozen=True)
class MotionOptConfig:
    """Static settings (hashable)."""

    support: str = "double"
    hip_range_rad: float = 0.35  # |hip orientation - reference| per axis (x_a limits of w_b)
    hip_rate_max: float = 2.0  # rad/s, velocity limit of the hip angular velocity
    swing_range_m: float = 0.10  # |swing sole - reference| per axis (single support)
    swing_rate_max: float = 1.0  # m/s
    # Shares of the joint velocity and position limits that (17) lets the command use.
    joint_share: JointLimitShare = FULL_LIMITS
    # Acceleration limits of the commanded motion. Not in the paper's eq. (17): without them the
    # box-QP solution jumps when a bound of (17) switches on, and its numerical derivative (the
    # feedforward of eqs. 8, 9, 20) spikes to hundreds of rad/s^2, saturating the motors.
    hip_accel_max: float = 20.0  # rad/s^2
    joint_accel_max: float = 30.0  # rad/s^2
    swing_accel_max: float = 10.0  # m/s^2
    qp_settings: qp.QPSettings = dataclasses.field(
        default_factory=lambda: qp.QPSettings(max_iter=200, eps_abs=1e-7, eps_rel=1e-7)
    )


class Layout(NamedTuple):
    """Static positions of the adjusted DoF (k of them), derived from the model index."""

    task: tuple[int, ...]  # (k,) positions in xdot (eq. 2 order)
    unchanged: tuple[int, ...]  # (nbar - k,) the other positions
    n_hip: int  # 3: the hip angular velocity comes first
    joint_free_slots: tuple[int, ...]  # positions of the adjusted joints inside q_free
    joint_slots: tuple[int, ...]  # their positions in the n-joint vector (motor order)
    n_swing: int  # 0 (double support) or 3 (single support), last in the layout


def layout(m: mujoco.MjModel, idx: ModelIndex, support: str) -> Layout:
    dofs = toro.dof_indices(m, _ADJUSTED_JOINTS)
    free = list(idx.free_dofs)
    free_slots = tuple(free.index(int(d)) for d in dofs)
    task = [3, 4, 5] + [18 + s for s in free_slots]
    n_swing = 0
    if support == "single_right":
        task += [12, 13, 14]  # translational velocity of the left sole (nu_l)
        n_swing = 3
    unchanged = tuple(i for i in range(idx.nv) if i not in task)
    return Layout(
        task=tuple(task),
        unchanged=unchanged,
        n_hip=3,
        joint_free_slots=free_slots,
        joint_slots=tuple(int(s) for s in idx.joint_slot(tuple(int(d) for d in dofs))),
        n_swing=n_swing,
    )


class MotionLimits(NamedTuple):
    """Joint ranges and velocity limits of the adjusted joints (arrays, static per model)."""

    q_lo: jax.Array  # (k_j,) rad
    q_hi: jax.Array  # (k_j,) rad
    qd_max: jax.Array  # (k_j,) rad/s


def motion_limits(m: mujoco.MjModel, lay: Layout, dtype=jnp.float64) -> MotionLimits:
    ids = [m.joint(n).id for n in _ADJUSTED_JOINTS]
    vel = toro.velocity_limits(m)[np.array(lay.joint_slots)]
    return MotionLimits(
        q_lo=jnp.asarray(m.jnt_range[ids, 0], dtype),
        q_hi=jnp.asarray(m.jnt_range[ids, 1], dtype),
        qd_max=jnp.asarray(vel, dtype),
    )


class MotionOptParams(NamedTuple):
    """Traced weights and gains (diagonals) of eqs. (13), (16), (17)."""

    ql: jax.Array  # (3,) 1/(N m s)^2, CAM task weight Q_l
    qp: jax.Array  # (k,) posture task weight Q_p (units of xdot_a^-2)
    kp: jax.Array  # (k,) 1/s, posture convergence gain K_p (eq. 16)
    ka: jax.Array  # (k,) 1/s, limit-avoidance gain K_a (eq. 17)


def default_params(lay: Layout, dtype=jnp.float64) -> MotionOptParams:
    """Hand-tuned defaults. Q_l >> Q_p: the CAM task dominates while l_ref != 0; K_p sets the
    posture recovery of phase 3 (time constant 1/K_p)."""
    k = len(lay.task)
    qp_w = np.full(k, 0.02)
    qp_w[: lay.n_hip] = 0.5  # keep the trunk from doing all the work (it carries the head)
    return MotionOptParams(
        ql=jnp.asarray([1.0, 1.0, 1.0], dtype),
        qp=jnp.asarray(qp_w, dtype),
        kp=jnp.asarray(np.full(k, 2.0), dtype),
        ka=jnp.asarray(np.full(k, 10.0), dtype),
    )


class MotionOptState(NamedTuple):
    """Integrated commanded positions of the adjusted DoF and the QP warm start."""

    rot_base: jax.Array  # (3, 3) R_b^opt
    q_joints: jax.Array  # (k_j,) rad, waist + arm joints
    swing_pos: jax.Array  # (3,) m, left sole (single support; else unused)
    xdot: jax.Array  # (k,) last optimized velocities (for the numerical acceleration)
    qp: qp.QPSolution


class MotionOptOutput(NamedTuple):
    xdot_opt: jax.Array  # (k,) optimized velocities
    xdot_lo: jax.Array  # (k,) lower bounds of eq. (17)
    xdot_hi: jax.Array  # (k,) upper bounds of eq. (17)
    l_cmd: jax.Array  # (3,) N m s, commanded CAM A_a xdot_opt + A_u xdot_u^ref
    qp_status: jax.Array  # () int32
    qp_iterations: jax.Array  # () int32, ADMM iterations of the box QP (0: solved by active sets)
    qp_q: jax.Array  # (k,) linear term q of QP (13); with P = A_a^T Q_l A_a + Q_p, the whole QP


def init_state(ref: Command, lay: Layout, cfg: MotionOptConfig) -> MotionOptState:
    dt = ref.com.dtype
    k = len(lay.task)
    q0 = ref.q_free[np.array(lay.joint_free_slots)]
    sol = qp.QPSolution(
        x=jnp.zeros(k, dt),
        y=jnp.zeros(k, dt),
        z=jnp.zeros(k, dt),
        status=jnp.zeros((), jnp.int32),
        primal_residual=jnp.zeros((), dt),
        dual_residual=jnp.zeros((), dt),
        iterations=jnp.zeros((), jnp.int32),
        rho=jnp.full(k, cfg.qp_settings.rho, dt),
    )
    return MotionOptState(
        rot_base=ref.rot_base, q_joints=q0, swing_pos=ref.swing_pos, xdot=jnp.zeros(k, dt), qp=sol
    )


def _rotate(rot: jax.Array, w: jax.Array, dt: float) -> jax.Array:
    """``exp(skew(w dt)) rot``: world-frame angular velocity integration (Rodrigues).

    Gradient-safe at w = 0: the double where keeps ``sin(a)/a`` finite in both branches.
    """
    v = w * dt
    a2 = jnp.dot(v, v)
    small = a2 < 1e-12
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    s = jnp.where(small, 1.0 - a2 / 6.0, jnp.sin(a) / a)
    c = jnp.where(small, 0.5 - a2 / 24.0, (1.0 - jnp.cos(a)) / jnp.where(small, 1.0, a2))
    x, y, z = v
    o = jnp.zeros_like(x)
    k = jnp.array([[o, -z, y], [z, o, -x], [-y, x, o]])
    return (jnp.eye(3, dtype=rot.dtype) + s * k + c * (k @ k)) @ rot


class BoxProblem(NamedTuple):
    """The box QP (13)-(17) of one tick: ``min 1/2 x'Px + q'x``, ``lo <= x <= hi``, x = xdot_a."""

    P: jax.Array  # (k, k)
    q: jax.Array  # (k,)
    lo: jax.Array  # (k,) the box (15) via (17), clipped by the acceleration limits
    hi: jax.Array  # (k,)
    a_a: jax.Array  # (3, k) A_a, eq. (10)
    l_u: jax.Array  # (3,) N m s, A_u xdot_u^ref: the CAM of the DoF not adjusted


def box_problem(
    params: MotionOptParams,
    cfg: MotionOptConfig,
    lay: Layout,
    lim: MotionLimits,
    state: MotionOptState,
    pd: PaperDynamics,
    ref: Command,
    l_ref: jax.Array,
    dt: float,
) -> BoxProblem:
    """The QP that ``step`` solves this tick (arguments as for ``step``)."""
    task = np.array(lay.task)
    a_a = pd.a_bar[:, task]  # (3, k), eq. (10)
    a_u = pd.a_bar[:, np.array(lay.unchanged)]
    xdot_u_ref = ref.xdot[np.array(lay.unchanged)]
    xdot_a_ref = ref.xdot[task]
    nh, ns = lay.n_hip, lay.n_swing
    nj = len(lay.joint_slots)

    # Deviation of the optimized posture from the reference, x_a^ref - x_a^opt, per DoF block.
    e_hip = orientation_error(state.rot_base, ref.rot_base)  # x_opt - x_ref, rad, world
    q_ref = ref.q_free[np.array(lay.joint_free_slots)]
    dev = [-e_hip, q_ref - state.q_joints]
    if ns:
        dev.append(ref.swing_pos - state.swing_pos)
    dev = jnp.concatenate(dev)
    xdot_d = xdot_a_ref + params.kp * dev  # (16)

    # Box (15) via (17): distances to the position limits, clipped by the velocity limits.
    hip = jnp.full(nh, cfg.hip_range_rad, dev.dtype)
    share = cfg.joint_share
    # The position range shrunk about its middle to the configured share (1: unchanged).
    inset = 0.5 * (1.0 - share.range) * (lim.q_hi - lim.q_lo)
    dist_lo = [-hip - e_hip, lim.q_lo + inset - state.q_joints]
    dist_hi = [hip - e_hip, lim.q_hi - inset - state.q_joints]
    v_max = [jnp.full(nh, cfg.hip_rate_max, dev.dtype), share.rate * lim.qd_max]
    if ns:
        e_sw = state.swing_pos - ref.swing_pos
        rng = jnp.full(ns, cfg.swing_range_m, dev.dtype)
        dist_lo.append(-rng - e_sw)
        dist_hi.append(rng - e_sw)
        v_max.append(jnp.full(ns, cfg.swing_rate_max, dev.dtype))
    v_max = jnp.concatenate(v_max)
    lo = jnp.maximum(params.ka * jnp.concatenate(dist_lo), -v_max)
    hi = jnp.minimum(params.ka * jnp.concatenate(dist_hi), v_max)
    # Outside a limit (possible after a disturbance) the box would be empty: keep it non-empty
    # by letting the bound nearer to zero give way, which steers back inside.
    lo = jnp.minimum(lo, hi)
    # Acceleration limits win over (17): clip the box into the reachable velocities of this tick
    # (always non-empty), so the commanded motion stays twice differentiable.
    acc = np.concatenate(
        [
            np.full(nh, cfg.hip_accel_max),
            np.full(nj, cfg.joint_accel_max),
            np.full(ns, cfg.swing_accel_max),
        ]
    )
    a_lo, a_hi = state.xdot - acc * dt, state.xdot + acc * dt
    lo, hi = jnp.clip(lo, a_lo, a_hi), jnp.clip(hi, a_lo, a_hi)

    # QP (13): P = A_a' Q_l A_a + Q_p, q = -A_a' Q_l (l_ref - A_u xdot_u^ref) - Q_p xdot_d.
    target = l_ref - a_u @ xdot_u_ref
    P = a_a.T @ (params.ql[:, None] * a_a) + jnp.diag(params.qp)
    q = -a_a.T @ (params.ql * target) - params.qp * xdot_d
    return BoxProblem(P=P, q=q, lo=lo, hi=hi, a_a=a_a, l_u=a_u @ xdot_u_ref)


def step(
    params: MotionOptParams,
    cfg: MotionOptConfig,
    lay: Layout,
    lim: MotionLimits,
    state: MotionOptState,
    pd: PaperDynamics,
    ref: Command,
    l_ref: jax.Array,
    dt: float,
    qp_active: jax.Array | None = None,
) -> tuple[MotionOptState, Command, MotionOptOutput]:
    """One tick of eqs. (13)-(17): returns the new state and the balancer's ``Command``.

    Args:
      params, cfg, lay, lim: weights, static settings, DoF layout, joint limits.
      state: integrated positions of the adjusted DoF.
      pd: this tick's ``PaperDynamics`` (for ``A_bar`` of eq. 3).
      ref: the planner's reference (``reference_command``: hold the posture, zero rates).
      l_ref: (3,) N m s, reference CAM from ``cam_reference`` (world axes).
      dt: s, control period.
      qp_active: () bool or None; False skips the box QP (``qp.solve_box_qp``'s ``active``:
        the last tick's velocities are reused).
    """
    prob = box_problem(params, cfg, lay, lim, state, pd, ref, l_ref, dt)
    lo, hi, q = prob.lo, prob.hi, prob.q
    nh, ns = lay.n_hip, lay.n_swing
    nj = len(lay.joint_slots)
    task = np.array(lay.task)
    sol = qp.solve_box_qp(
        prob.P, q, lo, hi, init=state.qp, settings=cfg.qp_settings, active=qp_active
    )
    xdot = jnp.clip(sol.x, lo, hi)

    # Integrate to commanded positions; differentiate to commanded accelerations.
    rot = _rotate(state.rot_base, xdot[:nh], dt)
    qj = state.q_joints + dt * xdot[nh : nh + nj]
    sw = state.swing_pos + dt * xdot[nh + nj :] if ns else state.swing_pos
    xddot_a = (xdot - state.xdot) / dt
    q_free = ref.q_free.at[np.array(lay.joint_free_slots)].set(qj)
    cmd = ref._replace(
        rot_base=rot,
        q_free=q_free,
        swing_pos=sw,
        xdot=ref.xdot.at[task].set(xdot),
        xddot=ref.xddot.at[task].set(xddot_a),
    )
    new = MotionOptState(rot_base=rot, q_joints=qj, swing_pos=sw, xdot=xdot, qp=sol)
    out = MotionOptOutput(
        xdot_opt=xdot,
        xdot_lo=lo,
        xdot_hi=hi,
        l_cmd=prob.a_a @ xdot + prob.l_u,
        qp_status=sol.status,
        qp_iterations=sol.iterations,
        qp_q=q,
    )
    return new, cmd, out
