"""CAM-based whole-body motion optimization (paper Sec. III-A, eqs. 10-17).

Each tick, a QP over the velocities ``xdot_a`` of the adjusted task DoF (eq. 13)::

    min  1/2 d_l' Q_l d_l + 1/2 d_p' Q_p d_p
    d_l = A_a xdot_a + A_u xdot_u^ref - l_ref            (14a)  CAM task
    d_p = xdot_a - xdot_a^d                               (14b)  posture task
    xdot_a^d = xdot_a^ref + K_p (x_a^ref - x_a^opt)       (16)
    max(K_a (x_lo - x_opt), v_lo) <= xdot_a <= min(K_a (x_hi - x_opt), v_hi)   (15), (17)

plus, by default, the extension of eq. (17) the paper names, "singular configurations
prevention": the leg joints, which the hip strategy moves through the balancer's inverse
kinematics (eq. 5), get bounds of the same form on their rates
``qdot_leg = G xdot_a + g_0`` (``G``: the leg rows of ``J^-1`` at the adjusted columns)::

    max(K_a,leg (q_lo - q), -v_leg) <= G xdot_a + g_0 <= min(K_a,leg (q_hi - q), v_leg)   (17')

so that no leg joint is driven into its range (a straightening knee is the singular
configuration of the leg). Without them (``MotionOptConfig.leg_limits=False``) the QP is the
paper's box QP, solved by ``cam_push.qp.solve_box_qp``; with them ``cam_push.qp.solve_qp``
solves it; both are warm-started. The optimized velocities are integrated to the commanded
positions ``x_a^opt`` and numerically differentiated to the commanded accelerations; together
with the unchanged DoF (held at their reference, ``xdot_u^ref = 0`` in balancing, Sec. III-B)
they form the balancer's ``Command`` (eq. 5), whose feedforward gives the hip torque of eq. (21).

Adjusted DoF, as in the paper's experiments (Sec. IV-B), in the task-velocity order of eq. (2)
``xdot = (xdot_c, w_b, nu_r, nu_l, qdot_f)``: the hip angular velocity (3), the waist joint and
the first four joints of each arm (9); in single support also the swing (left) sole's
translational velocity (3).

Limits, all from the model (``motion_limits``; each with its source):

* joints (waist, arms): the model's ranges and the table's velocity limits;
* hip orientation, per axis and sign: the pelvis rotation at which a first leg joint reaches
  its range, and the pelvis rate at which a first leg joint reaches its velocity limit, both
  linearized at the keyframe with the soles, the CoM and the other joints held (the columns
  ``w_b`` of ``J^-1``): the hip is the legs' top, so its limits are theirs;
* swing sole (single support), per axis and sign: the leg's reach, the sole translation (the
  pelvis held) at which a first swing-leg joint reaches its range, at most down to
  ``swing_clearance_m`` above the floor and in to that lateral gap from the stance sole (the
  model has no foot-foot contact); its speed, where a first swing-leg joint reaches its
  velocity limit;
* the posture weight of the swing sole is the joints' (``Q_p`` is per rad/s) times the squared
  leg-joint rate per m/s of sole velocity (``Layout.swing_rad_per_m``), so that a sole velocity
  costs what the joint rates that produce it cost.

Not in the paper's eq. (17): acceleration limits of the commanded motion
(``hip_accel_max``, ``joint_accel_max``, ``swing_accel_max``). Without them the QP solution jumps
when a bound of (17) switches on, and its numerical derivative (the feedforward of eqs. 8, 9,
20) spikes to hundreds of rad/s^2, saturating the motors.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cam_push import dynamics, qp
from cam_push.control.wbc import Command, orientation_error
from cam_push.dynamics import ModelIndex, PaperDynamics
from cam_push.robot import toro

__all__ = [
    "ADJUSTED_ARM_JOINTS",
    "FULL_LIMITS",
    "JointLimitShare",
    "Layout",
    "MotionLimits",
    "MotionOptConfig",
    "MotionOptOutput",
    "MotionOptParams",
    "MotionOptState",
    "MotionProblem",
    "default_params",
    "init_state",
    "layout",
    "motion_limits",
    "motion_problem",
    "solve_problem",
    "step",
]

# The first four joints of each arm (shoulder sagittal, frontal, self rotation, elbow).
ADJUSTED_ARM_JOINTS = (*toro.JOINT_GROUPS["right_arm"][:4], *toro.JOINT_GROUPS["left_arm"][:4])
_ADJUSTED_JOINTS = (*toro.JOINT_GROUPS["waist"], *ADJUSTED_ARM_JOINTS)


class JointLimitShare(NamedTuple):
    """Shares of the model's joint limits that eq. (17) lets the commanded motion use (static,
    hashable; 1, 1: the limits as in the paper). The balancer tracks the command through an
    impedance and overshoots it, so below 1 leaves room for that (docs/cam.md, measured).
    Applies to the adjusted joints and to the leg rows (17')."""

    rate: float = 1.0  # of the joint velocity limits
    range: float = 1.0  # of the joint position range, centred on its middle


FULL_LIMITS = JointLimitShare()  # the paper: all of the model's limits


@dataclasses.dataclass(frozen=True)
class MotionOptConfig:
    """Static settings (hashable)."""

    support: str = "double"
    # The leg rows (17'): bounds on the leg joint rates through J^-1 (the paper's "singular
    # configurations prevention"). False: the paper's box QP (15), (17) alone.
    leg_limits: bool = True
    # m, least height of the swing sole's contact surface above the floor, and least lateral
    # gap between the soles (single support).
    swing_clearance_m: float = 0.02
    # Shares of the joint velocity and position limits that (17) lets the command use.
    joint_share: JointLimitShare = FULL_LIMITS
    # Acceleration limits of the commanded motion (not in the paper; module docstring).
    hip_accel_max: float = 20.0  # rad/s^2
    joint_accel_max: float = 30.0  # rad/s^2
    swing_accel_max: float = 10.0  # m/s^2
    qp_settings: qp.QPSettings = dataclasses.field(
        default_factory=lambda: qp.QPSettings(
            tolerances=qp.Tolerances(eps_abs=1e-7, eps_rel=1e-7),
            admm=qp.ADMMSettings(max_iter=200),
        )
    )

    @property
    def keyframe(self) -> str:
        return "stand" if self.support == "double" else "stand_right"


class Layout(NamedTuple):
    """Static positions of the adjusted DoF (k of them), derived from the model index."""

    task: tuple[int, ...]  # (k,) positions in xdot (eq. 2 order)
    unchanged: tuple[int, ...]  # (nbar - k,) the other positions
    n_hip: int  # 3: the hip angular velocity comes first
    joint_free_slots: tuple[int, ...]  # positions of the adjusted joints inside q_free
    joint_slots: tuple[int, ...]  # their positions in the n-joint vector (motor order)
    n_swing: int  # 0 (double support) or 3 (single support), last in the layout
    leg_dofs: tuple[int, ...]  # (12,) qvel indices of the leg joints (rows of 17')
    leg_qpos: tuple[int, ...]  # (12,) their qpos indices
    # (3,) rad/s per m/s: norm of the leg joint rates per unit swing-sole velocity along x, y, z
    # at the keyframe (single support; ones in double support)
    swing_rad_per_m: tuple[float, ...]


def _task_jacobian_inverse(m: mujoco.MjModel, key: str, idx: ModelIndex):
    """``(qpos, J_x^-1)`` at the keyframe ``key`` (numpy, MuJoCo's C functions)."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(key).id)
    mujoco.mj_forward(m, d)
    return d.qpos.copy(), np.linalg.inv(dynamics.task_jacobian_mj(m, d, idx))


def layout(m: mujoco.MjModel, idx: ModelIndex, support: str) -> Layout:
    dofs = toro.dof_indices(m, _ADJUSTED_JOINTS)
    free = list(idx.free_dofs)
    free_slots = tuple(free.index(int(d)) for d in dofs)
    task = [3, 4, 5] + [18 + s for s in free_slots]
    n_swing = 0
    swing_scale = (1.0, 1.0, 1.0)
    if support == "single_right":
        task += [12, 13, 14]  # translational velocity of the left sole (nu_l)
        n_swing = 3
        _, jinv = _task_jacobian_inverse(m, "stand_right", idx)
        g = jinv[np.array(idx.leg_dofs)][:, 12:15]
        swing_scale = tuple(float(v) for v in np.linalg.norm(g, axis=0))
    unchanged = tuple(i for i in range(idx.nv) if i not in task)
    return Layout(
        task=tuple(task),
        unchanged=unchanged,
        n_hip=3,
        joint_free_slots=free_slots,
        joint_slots=tuple(int(s) for s in idx.joint_slot(tuple(int(d) for d in dofs))),
        n_swing=n_swing,
        leg_dofs=tuple(idx.leg_dofs),
        leg_qpos=tuple(int(v) for v in toro.qpos_indices(m, toro.LEG_JOINTS)),
        swing_rad_per_m=swing_scale,
    )


class MotionLimits(NamedTuple):
    """Limits of the adjusted DoF and of the leg rows (17') (arrays, static per model; see the
    module docstring for their sources)."""

    q_lo: jax.Array  # (k_j,) rad, adjusted joints' ranges
    q_hi: jax.Array  # (k_j,) rad
    qd_max: jax.Array  # (k_j,) rad/s, their velocity limits
    hip_lo: jax.Array  # (3,) rad, < 0: hip orientation limits about x, y, z (world), relative
    hip_hi: jax.Array  # (3,) rad, > 0: to the reference
    hip_rate: jax.Array  # (3,) rad/s, hip angular velocity limits
    swing_lo: jax.Array  # (3,) m, <= 0: swing-sole limits relative to the reference
    swing_hi: jax.Array  # (3,) m, >= 0  (zeros in double support)
    swing_rate: jax.Array  # (3,) m/s, swing-sole velocity limits (ones in double support)
    leg_lo: jax.Array  # (12,) rad, leg joints' ranges (rows of 17')
    leg_hi: jax.Array  # (12,) rad
    leg_rate: jax.Array  # (12,) rad/s, their velocity limits


def _directional_limits(rates: np.ndarray, room_pos, room_neg, rate_max):
    """Per column of ``rates`` (joint rates per unit DoF rate, (n_j, c)) and sign: the DoF
    displacement at which a first joint uses its room (``room_pos``: to the upper limit,
    ``room_neg``: to the lower, (n_j,)), and the DoF rate at which a first joint reaches
    ``rate_max`` (n_j,): ``(lo (c,) <= 0, hi (c,) >= 0, rate (c,))``."""
    lo, hi, rate = [], [], []
    for c in range(rates.shape[1]):
        g = rates[:, c]
        moving = np.abs(g) > 1e-9
        up = np.where(g > 0, room_pos, room_neg)[moving] / np.abs(g[moving])
        down = np.where(g > 0, room_neg, room_pos)[moving] / np.abs(g[moving])
        hi.append(np.min(up))
        lo.append(-np.min(down))
        rate.append(np.min(rate_max[moving] / np.abs(g[moving])))
    return np.array(lo), np.array(hi), np.array(rate)


def motion_limits(
    m: mujoco.MjModel, lay: Layout, cfg: MotionOptConfig | None = None, dtype=jnp.float64
) -> MotionLimits:
    """The limits of eq. (17) and (17') for the model ``m`` (module docstring), evaluated at
    ``cfg``'s keyframe (``stand`` or ``stand_right``)."""
    cfg = MotionOptConfig() if cfg is None else cfg
    idx = dynamics.model_index(m)
    ids = [m.joint(n).id for n in _ADJUSTED_JOINTS]
    vel = toro.velocity_limits(m)
    leg_ids = [m.joint(n).id for n in toro.LEG_JOINTS]
    leg_lo, leg_hi = m.jnt_range[leg_ids, 0], m.jnt_range[leg_ids, 1]
    leg_rate = vel[idx.joint_slot(idx.leg_dofs)]
    q, jinv = _task_jacobian_inverse(m, cfg.keyframe, idx)
    q_leg = q[np.array(lay.leg_qpos)]
    rows = jinv[np.array(lay.leg_dofs)]
    hip_lo, hip_hi, hip_rate = _directional_limits(
        rows[:, 3:6], leg_hi - q_leg, q_leg - leg_lo, leg_rate
    )
    sw_lo, sw_hi, sw_rate = np.zeros(3), np.zeros(3), np.ones(3)
    if lay.n_swing:
        swing_leg = np.arange(6, 12)  # the left leg's rows: the swing sole moves only them
        sw_lo, sw_hi, sw_rate = _directional_limits(
            rows[swing_leg][:, 12:15],
            (leg_hi - q_leg)[swing_leg],
            (q_leg - leg_lo)[swing_leg],
            leg_rate[swing_leg],
        )
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        right, left = (d.site(name).xpos for name in toro.SOLE_SITES)
        sw_lo[2] = max(sw_lo[2], -(float(left[2]) - cfg.swing_clearance_m))
        # The model has no foot-foot contact: the swing sole keeps clear of the stance sole.
        gap = float(left[1] - right[1]) - 2.0 * toro.SOLE_HALF_SIZE[1]
        sw_lo[1] = max(sw_lo[1], -max(gap - cfg.swing_clearance_m, 0.0))

    def a(v):
        return jnp.asarray(v, dtype)

    return MotionLimits(
        q_lo=a(m.jnt_range[ids, 0]),
        q_hi=a(m.jnt_range[ids, 1]),
        qd_max=a(vel[np.array(lay.joint_slots)]),
        hip_lo=a(hip_lo),
        hip_hi=a(hip_hi),
        hip_rate=a(hip_rate),
        swing_lo=a(sw_lo),
        swing_hi=a(sw_hi),
        swing_rate=a(sw_rate),
        leg_lo=a(leg_lo),
        leg_hi=a(leg_hi),
        leg_rate=a(leg_rate),
    )


class MotionOptParams(NamedTuple):
    """Traced weights and gains (diagonals) of eqs. (13), (16), (17), (17')."""

    ql: jax.Array  # (3,) 1/(N m s)^2, CAM task weight Q_l
    qp: jax.Array  # (k,) posture task weight Q_p (units of xdot_a^-2)
    kp: jax.Array  # (k,) 1/s, posture convergence gain K_p (eq. 16)
    ka: jax.Array  # (k,) 1/s, limit-avoidance gain K_a (eq. 17)
    ka_leg: jax.Array  # (12,) 1/s, the same gain for the leg rows (17')


def default_params(lay: Layout, dtype=jnp.float64) -> MotionOptParams:
    """The default weights and gains (docs/cam.md, "Weights").

    ``Q_p``: 0.02 per (rad/s)^2 for the joints, 0.5 for the hip (it carries the trunk and the
    head: the arms do more of the work), the swing sole's the joints' scaled to m/s
    (``Layout.swing_rad_per_m``). ``K_a`` = 10 /s (eq. 17; with it the bounds of (17) ask for no
    more than the acceleration limits near a limit). ``Q_l`` and ``K_p`` set the trade-off the
    paper describes between the CAM task and the posture task: with ``S = A_a Q_p^-1 A_a'`` the
    commanded CAM follows the reference with the gain ``Q_l S / (1 + Q_l S)`` and the posture
    returns, in phase 3, at the rate ``K_p / (1 + Q_l S)`` along the CAM it would make. The
    defaults, ``Q_l = 0.01 / (N m s)^2`` and ``K_p = 10 /s``, are the setting of docs/cam.md's
    "Weights" table with the largest smallest CAM-on over CAM-off recoverable impulse of the
    four sagittal pushes (double and single support, from behind and from the front)."""
    k = len(lay.task)
    qp_w = np.full(k, 0.02)
    qp_w[: lay.n_hip] = 0.5  # keep the trunk from doing all the work (it carries the head)
    if lay.n_swing:
        qp_w[k - lay.n_swing :] = 0.02 * np.square(lay.swing_rad_per_m)
    return MotionOptParams(
        ql=jnp.asarray([0.01, 0.01, 0.01], dtype),
        qp=jnp.asarray(qp_w, dtype),
        kp=jnp.asarray(np.full(k, 10.0), dtype),
        ka=jnp.asarray(np.full(k, 10.0), dtype),
        ka_leg=jnp.asarray(np.full(len(lay.leg_dofs), 10.0), dtype),
    )


class MotionOptState(NamedTuple):
    """Integrated commanded positions of the adjusted DoF and the QP warm start."""

    rot_base: jax.Array  # (3, 3) R_b^opt
    q_joints: jax.Array  # (k_j,) rad, waist + arm joints
    swing_pos: jax.Array  # (3,) m, left sole (single support; else unused)
    xdot: jax.Array  # (k,) last optimized velocities (for the numerical acceleration)
    qp: qp.QPSolution  # y: (k,) box duals, or (k + 12,) with the leg rows (17')


class MotionOptOutput(NamedTuple):
    xdot_opt: jax.Array  # (k,) optimized velocities
    xdot_lo: jax.Array  # (k,) lower bounds of eq. (17)
    xdot_hi: jax.Array  # (k,) upper bounds of eq. (17)
    l_cmd: jax.Array  # (3,) N m s, commanded CAM A_a xdot_opt + A_u xdot_u^ref
    qp_status: jax.Array  # () int32
    qp_iterations: jax.Array  # () int32, ADMM iterations of the QP (0: solved by active sets)
    qp_q: jax.Array  # (k,) linear term q of QP (13); with P = A_a^T Q_l A_a + Q_p, the whole QP
    leg_lo: jax.Array  # (12,) bounds of the leg rows G xdot_a (17'), -inf/+inf without them
    leg_hi: jax.Array  # (12,)


def _n_rows(lay: Layout, cfg: MotionOptConfig) -> int:
    return len(lay.task) + (len(lay.leg_dofs) if cfg.leg_limits else 0)


def init_state(ref: Command, lay: Layout, cfg: MotionOptConfig) -> MotionOptState:
    dt = ref.com.dtype
    k = len(lay.task)
    rows = _n_rows(lay, cfg)
    q0 = ref.q_free[np.array(lay.joint_free_slots)]
    sol = qp.QPSolution(
        x=jnp.zeros(k, dt),
        y=jnp.zeros(rows, dt),
        z=jnp.zeros(rows, dt),
        status=jnp.zeros((), jnp.int32),
        primal_residual=jnp.zeros((), dt),
        dual_residual=jnp.zeros((), dt),
        iterations=jnp.zeros((), jnp.int32),
        rho=jnp.full(rows, cfg.qp_settings.admm.rho, dt),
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


class MotionProblem(NamedTuple):
    """The QP (13)-(17') of one tick: ``min 1/2 x'Px + q'x``, ``lo <= x <= hi``,
    ``leg_lo <= G x <= leg_hi``, x = xdot_a."""

    P: jax.Array  # (k, k)
    q: jax.Array  # (k,)
    lo: jax.Array  # (k,) the box (15) via (17), clipped by the acceleration limits
    hi: jax.Array  # (k,)
    a_a: jax.Array  # (3, k) A_a, eq. (10)
    l_u: jax.Array  # (3,) N m s, A_u xdot_u^ref: the CAM of the DoF not adjusted
    G: jax.Array  # (12, k) rad per unit xdot_a: leg joint rates of the adjusted DoF (17')
    leg_lo: jax.Array  # (12,) rad/s, bounds of G x (17'), relaxed to stay feasible
    leg_hi: jax.Array  # (12,)


def motion_problem(
    params: MotionOptParams,
    cfg: MotionOptConfig,
    lay: Layout,
    lim: MotionLimits,
    state: MotionOptState,
    pd: PaperDynamics,
    ref: Command,
    l_ref: jax.Array,
    dt: float,
    qpos: jax.Array,
) -> MotionProblem:
    """The QP that ``step`` solves this tick (arguments as for ``step``)."""
    task = np.array(lay.task)
    unchanged = np.array(lay.unchanged)
    a_a = pd.a_bar[:, task]  # (3, k), eq. (10)
    a_u = pd.a_bar[:, unchanged]
    xdot_u_ref = ref.xdot[unchanged]
    xdot_a_ref = ref.xdot[task]
    nh, ns = lay.n_hip, lay.n_swing
    nj = len(lay.joint_slots)
    k = len(lay.task)

    # Deviation of the optimized posture from the reference, x_a^ref - x_a^opt, per DoF block.
    e_hip = orientation_error(state.rot_base, ref.rot_base)  # x_opt - x_ref, rad, world
    q_ref = ref.q_free[np.array(lay.joint_free_slots)]
    dev = [-e_hip, q_ref - state.q_joints]
    if ns:
        dev.append(ref.swing_pos - state.swing_pos)
    dev = jnp.concatenate(dev)
    xdot_d = xdot_a_ref + params.kp * dev  # (16)

    # Box (15) via (17): distances to the position limits, clipped by the velocity limits.
    share = cfg.joint_share
    # The position range shrunk about its middle to the configured share (1: unchanged).
    inset = 0.5 * (1.0 - share.range) * (lim.q_hi - lim.q_lo)
    dist_lo = [lim.hip_lo - e_hip, lim.q_lo + inset - state.q_joints]
    dist_hi = [lim.hip_hi - e_hip, lim.q_hi - inset - state.q_joints]
    v_max = [lim.hip_rate, share.rate * lim.qd_max]
    if ns:
        e_sw = state.swing_pos - ref.swing_pos
        dist_lo.append(lim.swing_lo - e_sw)
        dist_hi.append(lim.swing_hi - e_sw)
        v_max.append(lim.swing_rate)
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

    # Leg rows (17'): qdot_leg = G xdot_a + g_0, G the leg rows of J_x^-1 at the adjusted
    # columns (the tick's LU of J_x), g_0 those of the unchanged DoF's reference.
    dtype = lo.dtype
    leg = np.array(lay.leg_dofs)
    if cfg.leg_limits:
        cols = jnp.zeros((pd.task_jac_qvel.shape[0], k), dtype).at[task, np.arange(k)].set(1.0)
        rhs = jnp.concatenate([cols, ref.xdot.at[task].set(0.0)[:, None]], axis=1)
        sol = dynamics.task_jac_solve_qvel(pd, rhs)  # (nv, k + 1)
        G, g0 = sol[leg, :k], sol[leg, k]
        q_leg = qpos[np.array(lay.leg_qpos)]
        leg_inset = 0.5 * (1.0 - share.range) * (lim.leg_hi - lim.leg_lo)
        v_leg = share.rate * lim.leg_rate
        leg_lo = jnp.maximum(params.ka_leg * (lim.leg_lo + leg_inset - q_leg), -v_leg)
        leg_hi = jnp.minimum(params.ka_leg * (lim.leg_hi - leg_inset - q_leg), v_leg)
        leg_lo = jnp.minimum(leg_lo, leg_hi)
        # Feasible by construction: where the acceleration limits do not let a leg joint stop
        # in time, its bounds give way to the rate that braking every adjusted DoF as hard as
        # this tick's box allows produces (the box point nearest rest); otherwise the rows
        # bound G x as (17') asks.
        gx = G @ jnp.clip(jnp.zeros_like(lo), lo, hi)
        leg_lo = jnp.minimum(leg_lo - g0, gx)
        leg_hi = jnp.maximum(leg_hi - g0, gx)
    else:
        G = jnp.zeros((len(leg), k), dtype)
        leg_lo = jnp.full(len(leg), -jnp.inf, dtype)
        leg_hi = jnp.full(len(leg), jnp.inf, dtype)

    # QP (13): P = A_a' Q_l A_a + Q_p, q = -A_a' Q_l (l_ref - A_u xdot_u^ref) - Q_p xdot_d.
    target = l_ref - a_u @ xdot_u_ref
    P = a_a.T @ (params.ql[:, None] * a_a) + jnp.diag(params.qp)
    q = -a_a.T @ (params.ql * target) - params.qp * xdot_d
    return MotionProblem(
        P=P, q=q, lo=lo, hi=hi, a_a=a_a, l_u=a_u @ xdot_u_ref, G=G, leg_lo=leg_lo, leg_hi=leg_hi
    )


def solve_problem(
    prob: MotionProblem,
    cfg: MotionOptConfig,
    init: qp.QPSolution,
    active: jax.Array | None = None,
) -> qp.QPSolution:
    """Solve ``prob`` as ``step`` does: the box QP (``qp.solve_box_qp``) without the leg rows,
    ``qp.solve_qp`` over the rows ``[I; G]`` with them; warm-started from ``init``."""
    if not cfg.leg_limits:
        return qp.solve_box_qp(
            prob.P, prob.q, prob.lo, prob.hi, init=init, settings=cfg.qp_settings, active=active
        )
    k = prob.q.shape[0]
    A = jnp.concatenate([jnp.eye(k, dtype=prob.P.dtype), prob.G])
    return qp.solve_qp(
        prob.P,
        prob.q,
        A,
        jnp.concatenate([prob.lo, prob.leg_lo]),
        jnp.concatenate([prob.hi, prob.leg_hi]),
        init=init,
        settings=cfg.qp_settings,
        active=active,
    )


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
    qpos: jax.Array,
    qp_active: jax.Array | None = None,
) -> tuple[MotionOptState, Command, MotionOptOutput]:
    """One tick of eqs. (13)-(17'): returns the new state and the balancer's ``Command``.

    Args:
      params, cfg, lay, lim: weights, static settings, DoF layout, limits.
      state: integrated positions of the adjusted DoF.
      pd: this tick's ``PaperDynamics`` (``A_bar`` of eq. 3; ``J^-1`` for the leg rows).
      ref: the planner's reference (``reference_command``: hold the posture, zero rates).
      l_ref: (3,) N m s, reference CAM from ``cam_reference`` (world axes).
      dt: s, control period.
      qpos: (nq,) the measured configuration (the leg rows bound the measured leg joints).
      qp_active: () bool or None; False skips the QP (``qp.solve_qp``'s ``active``: the last
        tick's velocities are reused).
    """
    prob = motion_problem(params, cfg, lay, lim, state, pd, ref, l_ref, dt, qpos)
    lo, hi, q = prob.lo, prob.hi, prob.q
    nh, ns = lay.n_hip, lay.n_swing
    nj = len(lay.joint_slots)
    task = np.array(lay.task)
    sol = solve_problem(prob, cfg, state.qp, qp_active)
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
        leg_lo=prob.leg_lo,
        leg_hi=prob.leg_hi,
    )
    return new, cmd, out
