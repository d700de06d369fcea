"""Passivity-based whole-body balancer (paper Sec. II-B, eqs. 4-9; refs. [20]-[22]).

One tick, given this tick's kinematics (``dynamics.CentroidalFrame``, ``dynamics.PaperDynamics``)
and the commanded task-space trajectory (``Command``):

1. CoM and hip impedance ``w_imp_c`` (eq. 6) and free-joint impedance ``tau_imp_f`` (eq. 7).
2. Desired CoM wrench (eq. 8): ``w_des = w_ff - w_g - w_imp_c (- Ad_l^T w_imp_l)``, with the
   feedforward ``w_ff = M_c nudot_cmd + C_c nu_cmd`` (eq. 20, complete:
   ``nudot_cmd = J^-1 (xddot_cmd - Jdot nu_cmd)``; ``dynamics.commanded_motion``) and, in single
   support, the CoM-mapped wrench of the swing foot's Cartesian impedance (paper Sec. IV-B,
   ref. [22]).
3. Wrench distribution: a QP over the sole wrenches ``w_grf = (f_r, t_r, f_l, t_l)`` (world axes,
   at the sole contact-surface centres) minimizing ``|Ad^T w_grf - w_des|_Q^2 + reg |w_grf|^2``
   subject to unilateral contact, Coulomb friction (the pyramid inscribed in the cone), bounded
   normal force, bounded torque about z and CoP inside each sole; solved by ``cam_push.qp``,
   warm-started every tick.
4. Joint torques by eq. (9):
   ``tau = M_q nudot_cmd + C_q nu_cmd - J'^T w_grf (- J'_l^T w_imp_l) - S_f^T tau_imp``, clipped
   to the motor limits.

Sign convention. ``w_imp = K (x - x_cmd) + D (xdot - xdot_cmd)`` grows with the error, and it is
subtracted (eq. 4: ``M dnudot + C dnu = tau_ext - J^T w_imp``), so ``w_des`` is restoring.
``w_g = (m g0, 0)`` with ``g0 = (0, 0, -9.81)``: ``-w_g`` is the upward weight support.

Feedforward and the hip torque. With the hip strategy the command moves the trunk, arms (and the
swing sole), so ``nu_cmd != 0``: the Coriolis term ``C nu_cmd`` and the ``Jdot nu_cmd`` part of
the commanded acceleration are part of eq. (20). With them, and with the commanded CoM at rest
(``xdot_c^cmd = xddot_c^cmd = 0``, Sec. III-B), ``f_ff = 0`` and the hip torque of eq. (19) is
the rate of change of the commanded CAM, ``tau_hip = tau_ff_b = ldot_cmd`` (eq. 21;
``tests/test_feedforward.py`` checks it against MuJoCo's C functions). A held posture (the plain
balancer) has ``nu_cmd = 0`` and a zero feedforward, which ``balance(feedforward=False)`` skips.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cam_push import qp
from cam_push.dynamics import CentroidalFrame, ModelIndex, PaperDynamics, commanded_motion, skew
from cam_push.robot import toro

__all__ = [
    "FZ_MIN_WEIGHT_SHARE",
    "SUPPORT_MODES",
    "WRENCH_LINEAR_SOLVER",
    "BalancerParams",
    "Command",
    "WbcConfig",
    "WbcOutput",
    "WbcState",
    "WrenchProblem",
    "balance",
    "default_balancer_params",
    "init_state",
    "orientation_error",
    "reference_command",
    "virtual_foot",
    "wrench_problem",
]

SUPPORT_MODES = ("double", "single_right")

# Variable scaling of the wrench QP: forces in 100 N, torques in 10 N m, so the ADMM iterates are
# O(1) in every coordinate (its tolerances are absolute).
_F_SCALE = 100.0
_T_SCALE = 10.0
_N_ROWS_PER_FOOT = 11
# Half-width of the friction pyramid inscribed in the cone of unit coefficient.
_PYRAMID_INSCRIBED = 1.0 / np.sqrt(2.0)

# The wrench QP's ADMM linear solves (``qp.ADMMSettings.linear_solver``): the explicit inverse
# plus one refinement step. In float32 the plain inverse's residual error (~cond(K) eps ~ 0.1 here)
# stalls the ADMM, which then runs its whole 200-iteration budget on every tick; the refined
# inverse converges like the Cholesky solves (25 iterations per tick) with matvecs only, the
# fastest of the three on a GPU (docs/balancer.md, "Wrench distribution").
WRENCH_LINEAR_SOLVER = "inverse_refined"


@dataclasses.dataclass(frozen=True)
class WbcConfig:
    """Static settings of the balancer (hashable; a change recompiles)."""

    support: str = "double"  # "double" | "single_right"
    qp_settings: qp.QPSettings = dataclasses.field(
        default_factory=lambda: qp.QPSettings(
            tolerances=qp.Tolerances(eps_abs=1e-5, eps_rel=1e-5),
            admm=qp.ADMMSettings(max_iter=200, linear_solver=WRENCH_LINEAR_SOLVER),
        )
    )

    def __post_init__(self):
        if self.support not in SUPPORT_MODES:
            raise ValueError(f"support must be one of {SUPPORT_MODES}, got {self.support!r}")

    @property
    def contact(self) -> tuple[bool, bool]:
        """(right, left) sole in contact."""
        return (True, self.support == "double")


class BalancerParams(NamedTuple):
    """Traced gains of the balancer (a pytree of arrays: vmap- and differentiable).

    Diagonal matrices are stored as their diagonals.
    """

    kc: jax.Array  # (3,) N/m, CoM stiffness K_c (eq. 6), world axes
    dc: jax.Array  # (3,) N s/m, CoM damping D_c
    kb: jax.Array  # (3,) N m/rad, hip rotational stiffness Sigma_b, world axes
    db: jax.Array  # (3,) N m s/rad, hip rotational damping B_b
    kf: jax.Array  # (n_f,) N m/rad, free-joint stiffness K_f (eq. 7)
    df: jax.Array  # (n_f,) N m s/rad, free-joint damping D_f
    k_swing: jax.Array  # (6,) N/m and N m/rad, swing-sole Cartesian stiffness (single support)
    d_swing: jax.Array  # (6,) N s/m and N m s/rad, swing-sole damping
    mu: jax.Array  # () friction coefficient of the wrench QP's Coulomb cone (inscribed pyramid)
    fz_min: jax.Array  # () N, minimum normal force of a stance sole (unilateral, with margin)
    fz_max: jax.Array  # () N, maximum normal force of a sole
    tz_coef: jax.Array  # () m, |t_z| <= tz_coef * f_z (bounded torque about z)
    cop_margin: jax.Array  # () in (0, 1], fraction of the sole half-size usable by the CoP
    w_force: jax.Array  # () QP weight of the CoM force residual, 1/N^2 (scaled units)
    w_torque: jax.Array  # () QP weight of the CoM torque residual, 1/(N m)^2
    reg: jax.Array  # () QP regularization of the sole wrenches (scaled units). It alone fixes
    # the internal (null-space) wrench between the feet in double support: at 1e-4 float32
    # round-off sets it (hip-roll torque spikes at rest); 1e-3 biases the CoM wrench by ~0.1 %.


# Share of the robot's weight that the wrench QP leaves at least on each stance sole (fz_min).
FZ_MIN_WEIGHT_SHARE = 0.05


def default_balancer_params(idx: ModelIndex, dtype=jnp.float64) -> BalancerParams:
    """Gains for TORO (79.2 kg). The paper does not give them. The CoM impedance has the natural
    frequencies ``sqrt(Kc / m)``, 5.0 rad/s horizontally and 6.2 vertically, and is critically
    damped on every axis, ``Dc = 2 sqrt(Kc m)`` (N s/m): the CoM returns without overshoot, as
    fast as this stiffness allows. ``Dc`` sets the peak of the ankle torque of eq. (19) that a
    short push causes (docs/balancer.md, "Default gains").

    Each stance sole carries between ``FZ_MIN_WEIGHT_SHARE`` (5 %) and twice the robot's weight
    (the paper's "bounded normal force"). The lower bound keeps a sole that the QP unloads in
    flat contact: at its limit the QP puts that sole's CoP on a corner, and a sole pressed with
    10 N there rocks on that corner and slides (docs/balancer.md, "Default gains")."""
    nf = len(idx.free_dofs)

    def a(v):
        return jnp.asarray(v, dtype=dtype)

    kc = np.array([2000.0, 2000.0, 3000.0])
    weight = toro.PAPER_MASS_KG * 9.81  # N
    return BalancerParams(
        kc=a(kc),
        dc=a(2.0 * np.sqrt(kc * toro.PAPER_MASS_KG)),
        kb=a([400.0, 400.0, 300.0]),
        db=a([60.0, 60.0, 40.0]),
        kf=a(np.full(nf, 150.0)),
        df=a(np.full(nf, 8.0)),
        k_swing=a([1500.0, 1500.0, 1500.0, 150.0, 150.0, 150.0]),
        d_swing=a([80.0, 80.0, 80.0, 8.0, 8.0, 8.0]),
        mu=a(0.5),
        fz_min=a(FZ_MIN_WEIGHT_SHARE * weight),
        fz_max=a(2.0 * weight),
        tz_coef=a(0.02),
        cop_margin=a(0.95),
        w_force=a(1.0),
        w_torque=a(10.0),
        reg=a(1e-3),
    )


class Command(NamedTuple):
    """Commanded task-space trajectory of one tick (inputs of eqs. 5-7)."""

    com: jax.Array  # (3,) m, commanded CoM x_c^cmd, world
    rot_base: jax.Array  # (3, 3) commanded hip orientation R_b^cmd
    q_free: jax.Array  # (n_f,) rad, commanded free joints q_f^cmd
    swing_pos: jax.Array  # (3,) m, commanded left-sole position (single support)
    swing_rot: jax.Array  # (3, 3) commanded left-sole orientation
    xdot: jax.Array  # (nbar,) commanded task velocity xdot^cmd (eq. 5), order of eq. (2)
    xddot: jax.Array  # (nbar,) commanded task acceleration


def reference_command(frame: CentroidalFrame, qpos: jax.Array, idx: ModelIndex) -> Command:
    """Hold the current posture: the balancing reference of Sec. III-B (zero rates)."""
    nbar = idx.nv
    return Command(
        com=frame.com,
        rot_base=frame.rot_base,
        q_free=qpos[idx.free_qpos],
        swing_pos=frame.sole_pos[1],
        swing_rot=frame.sole_rot[1],
        xdot=jnp.zeros(nbar, frame.com.dtype),
        xddot=jnp.zeros(nbar, frame.com.dtype),
    )


class WbcState(NamedTuple):
    """Controller memory between ticks: the wrench QP's warm start."""

    qp: qp.QPSolution


class WbcOutput(NamedTuple):
    """What one tick computed (all world-aligned axes)."""

    tau: jax.Array  # (n,) N m, joint torques after clipping, motor order
    wrench: jax.Array  # (12,) desired sole wrenches (f_r, t_r, f_l, t_l), N and N m, at the soles
    w_des: jax.Array  # (6,) desired CoM wrench (eq. 8 right-hand side), N and N m about the CoM
    w_ff: jax.Array  # (6,) feedforward wrench (eq. 20)
    tau_v: jax.Array  # (3,) N m, contact torque of the virtual stance foot (eq. 18)
    tau_ankle: jax.Array  # (3,) N m, ankle-strategy part (eq. 19)
    tau_hip: jax.Array  # (3,) N m, hip-strategy part (eq. 19, = ldot_cmd by eq. 21)
    f_vz: jax.Array  # () N, total vertical force of the virtual foot (eq. 22)
    qp_status: jax.Array  # () int32, wrench-QP status (cam_push.qp codes)
    qp_iterations: jax.Array  # () int32


def orientation_error(rot: jax.Array, rot_cmd: jax.Array) -> jax.Array:
    """Rotation error ``(3,)`` rad, world axes: ``R_cmd vee(skew part of R_cmd^T R)``.

    Small-angle exact (``= R_cmd log(R_cmd^T R)``); its gradient is the torque of a rotational
    spring of unit stiffness, the ``tau_r(Sigma, R_cmd^T R)`` of eq. (6) for isotropic Sigma.
    """
    e = rot_cmd.T @ rot
    v = 0.5 * jnp.stack([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    return rot_cmd @ v


def virtual_foot(frame: CentroidalFrame, support: str) -> jax.Array:
    """Virtual stance foot position ``x_v: (3,)`` m (Sec. III-B): the soles' midpoint in double
    support, the right sole in single support."""
    if support == "double":
        return 0.5 * (frame.sole_pos[0] + frame.sole_pos[1])
    return frame.sole_pos[0]


def _constraint_rows(frame: CentroidalFrame, params: BalancerParams, contact) -> tuple:
    """Contact constraints ``l <= A w <= u`` of the wrench QP, ``A: (22, 12)`` (unscaled w).

    Coulomb friction ``|f_t| <= mu f_z`` (sole axes) is linearized by the four-sided pyramid
    inscribed in the cone, ``|f_x|, |f_y| <= (mu / sqrt 2) f_z``: every wrench the QP allows obeys
    Coulomb's law with ``mu``. (The circumscribed pyramid ``|f_x|, |f_y| <= mu f_z`` admits
    ``|f_t|`` up to ``sqrt(2) mu f_z`` on its edges, and the QP uses those edges: a sole unloaded to
    ``fz_min`` then takes 0.70 ``f_z`` of tangential force against ``mu`` = 0.5.)
    """
    hx, hy = toro.SOLE_HALF_SIZE
    rows, lo, hi = [], [], []
    dt = frame.com.dtype
    inf = jnp.asarray(jnp.inf, dt)
    z3 = jnp.zeros(3, dt)
    cx, cy = params.cop_margin * hx, params.cop_margin * hy
    mu_t = params.mu * _PYRAMID_INSCRIBED
    for i in range(2):
        r = frame.sole_rot[i]  # sole -> world; local f = R^T f_world
        ex, ey, ez = r[:, 0], r[:, 1], r[:, 2]

        def row(f, t, _i=i):
            blocks = [z3] * 4
            blocks[2 * _i], blocks[2 * _i + 1] = f, t
            return jnp.concatenate(blocks)

        foot_rows = [
            row(ez, z3),  # normal force
            row(ex - mu_t * ez, z3),  # friction pyramid inscribed in the cone, +x
            row(-ex - mu_t * ez, z3),
            row(ey - mu_t * ez, z3),
            row(-ey - mu_t * ez, z3),
            row(-cy * ez, ex),  # CoP y = t_x / f_z in [-cy, cy]
            row(-cy * ez, -ex),
            row(-cx * ez, ey),  # CoP x = -t_y / f_z in [-cx, cx]
            row(-cx * ez, -ey),
            row(-params.tz_coef * ez, ez),  # |t_z| <= tz_coef f_z
            row(-params.tz_coef * ez, -ez),
        ]
        rows += foot_rows
        if contact[i]:
            lo.append(params.fz_min[None])
            hi.append(params.fz_max[None])
        else:  # a swing sole carries no wrench: f_z = 0 and the cone rows force the rest to 0
            lo.append(jnp.zeros(1, dt))
            hi.append(jnp.zeros(1, dt))
        lo.append(jnp.full(_N_ROWS_PER_FOOT - 1, -inf))
        hi.append(jnp.zeros(_N_ROWS_PER_FOOT - 1, dt))
    return jnp.stack(rows), jnp.concatenate(lo), jnp.concatenate(hi)


class WrenchProblem(NamedTuple):
    """The wrench-distribution QP in OSQP form, in scaled variables ``w = scale * x``."""

    P: jax.Array  # (12, 12)
    q: jax.Array  # (12,)
    A: jax.Array  # (22, 12)
    l: jax.Array  # (22,)
    u: jax.Array  # (22,)
    scale: jax.Array  # (12,) N (forces) and N m (torques) per unit of x


def wrench_problem(
    params: BalancerParams,
    frame: CentroidalFrame,
    pd: PaperDynamics,
    w_des: jax.Array,
    contact: tuple[bool, bool],
) -> WrenchProblem:
    """Build the QP ``min |Ad^T w - w_des|_Q^2 + reg |x|^2`` s.t. the contact constraints.

    ``w_des: (6,)`` N and N m about the CoM (eq. 8); ``contact``: (right, left) in contact.
    """
    dt = frame.com.dtype
    ad = pd.adjoint.reshape(2, 6, 6)
    scale = jnp.asarray(np.tile(np.r_[[_F_SCALE] * 3, [_T_SCALE] * 3], 2), dt)
    ad_t = jnp.concatenate([ad[0].T, ad[1].T], axis=1) * scale[None, :]  # (6, 12)
    qw = jnp.concatenate([jnp.full(3, params.w_force), jnp.full(3, params.w_torque)])
    # Residual weights in scaled units (1/(100 N)^2 ...) keep P's entries O(1).
    qw = qw * jnp.asarray(np.r_[[1 / _F_SCALE**2] * 3, [1 / _T_SCALE**2] * 3], dt)
    P = ad_t.T @ (qw[:, None] * ad_t) + params.reg * jnp.eye(12, dtype=dt)
    q = -ad_t.T @ (qw * w_des)
    A, lo, hi = _constraint_rows(frame, params, contact)
    return WrenchProblem(P=P, q=q, A=A * scale[None, :], l=lo, u=hi, scale=scale)


def init_state(cfg: WbcConfig, dtype=jnp.float64) -> WbcState:
    """Cold warm-start: half the weight on each stance sole (single support: all on the right)."""
    n, m = 12, 2 * _N_ROWS_PER_FOOT
    x = np.zeros(n)
    share = 0.5 if cfg.support == "double" else 1.0
    x[2] = share * toro.PAPER_MASS_KG * 9.81 / _F_SCALE
    if cfg.support == "double":
        x[8] = x[2]
    z = jnp.zeros(m, dtype)
    sol = qp.QPSolution(
        x=jnp.asarray(x, dtype),
        y=jnp.zeros(m, dtype),
        z=z,
        status=jnp.zeros((), jnp.int32),
        primal_residual=jnp.zeros((), dtype),
        dual_residual=jnp.zeros((), dtype),
        iterations=jnp.zeros((), jnp.int32),
        rho=jnp.full(m, cfg.qp_settings.admm.rho, dtype),
    )
    return WbcState(qp=sol)


def balance(
    params: BalancerParams,
    cfg: WbcConfig,
    state: WbcState,
    mx: mjx.Model,
    dx: mjx.Data,
    frame: CentroidalFrame,
    pd: PaperDynamics,
    cmd: Command,
    torque_limit: jax.Array,
    gravity: jax.Array,
    total_mass: jax.Array,
    idx: ModelIndex,
    qp_active: jax.Array | None = None,
    feedforward: bool = True,
) -> tuple[WbcState, WbcOutput]:
    """One balancer tick (eqs. 5-9).

    Args:
      mx, dx: the controller's model and its data at the measured state, position stages
        evaluated (``mjx.fwd_position``); ``frame`` and ``pd`` are this tick's of ``(mx, dx)``.
      torque_limit: (n,) N m; gravity: (3,) m/s^2; total_mass: () kg.
      qp_active: () bool or None; False skips the wrench QP (``qp.solve_qp``'s ``active``: the
        last tick's wrenches are reused).
      feedforward: static; False when ``cmd`` holds a posture (zero rates and accelerations, the
        plain balancer), whose feedforward of eq. (20) is exactly zero and is not computed.
    """
    dt = frame.com.dtype
    contact = cfg.contact
    n = idx.n
    free_slots = idx.joint_slot(idx.free_dofs)
    qpos, qvel = dx.qpos, dx.qvel

    # Commanded velocities (eq. 5) and the feedforward of eqs. (8), (9), (20) in nu coordinates.
    if feedforward:
        motion = commanded_motion(mx, dx, frame, pd, idx, cmd.xdot, cmd.xddot)
        nu_cmd, f_ff = motion.nu, motion.force
    else:
        nu_cmd = jnp.zeros(idx.nv, dt)
        f_ff = jnp.zeros(idx.nv, dt)

    # Impedances (eqs. 6, 7).
    w_imp = jnp.concatenate(
        [
            params.kc * (frame.com - cmd.com) + params.dc * (frame.com_vel - nu_cmd[0:3]),
            params.kb * orientation_error(frame.rot_base, cmd.rot_base)
            + params.db * (frame.omega_base - nu_cmd[3:6]),
        ]
    )
    qf = qpos[idx.free_qpos]
    qdf = qvel[np.array(idx.free_dofs)]
    tau_imp_f = params.kf * (qf - cmd.q_free) + params.df * (qdf - nu_cmd[6:][free_slots])

    # Desired CoM wrench (eq. 8): feedforward (eq. 20), gravity, impedance.
    w_ff = f_ff[0:6]
    w_g = jnp.concatenate([total_mass * gravity, jnp.zeros(3, dt)])
    w_des = w_ff - w_g - w_imp
    ad = pd.adjoint.reshape(2, 6, 6)  # sole twist = Ad_i nu_c + J'_i qdot
    jl = pd.leg_jac.reshape(2, 6, n)
    w_swing = jnp.zeros(6, dt)
    if not contact[1]:
        v_l = frame.jac_soles[1] @ qvel
        w_swing = jnp.concatenate(
            [
                params.k_swing[:3] * (frame.sole_pos[1] - cmd.swing_pos)
                + params.d_swing[:3] * (v_l[:3] - cmd.xdot[12:15]),
                params.k_swing[3:] * orientation_error(frame.sole_rot[1], cmd.swing_rot)
                + params.d_swing[3:] * (v_l[3:] - cmd.xdot[15:18]),
            ]
        )
        w_des = w_des - ad[1].T @ w_swing

    prob = wrench_problem(params, frame, pd, w_des, contact)
    sol = qp.solve_qp(
        prob.P,
        prob.q,
        prob.A,
        prob.l,
        prob.u,
        init=state.qp,
        settings=cfg.qp_settings,
        active=qp_active,
    )
    wrench = sol.x * prob.scale

    # Joint torques (eq. 9).
    tau = f_ff[6:] - pd.leg_jac.T @ wrench
    if not contact[1]:
        tau = tau - jl[1].T @ w_swing
    tau = tau.at[free_slots].add(-tau_imp_f)
    tau = jnp.clip(tau, -torque_limit, torque_limit)

    # Virtual stance foot torques (eqs. 18, 19), for the CAM reference and the records.
    x_vc = frame.com - virtual_foot(frame, cfg.support)
    adv = jnp.concatenate([skew(x_vc), jnp.eye(3, dtype=dt)], axis=1)  # Ad_v,rot^-T, (3, 6)
    w_ankle = -w_g - w_imp
    if not contact[1]:
        w_ankle = w_ankle - ad[1].T @ w_swing
    tau_hip = adv @ w_ff
    tau_ankle = adv @ w_ankle
    out = WbcOutput(
        tau=tau,
        wrench=wrench,
        w_des=w_des,
        w_ff=w_ff,
        tau_v=tau_hip + tau_ankle,
        tau_ankle=tau_ankle,
        tau_hip=tau_hip,
        f_vz=w_des[2],
        qp_status=sol.status,
        qp_iterations=sol.iterations,
    )
    return WbcState(qp=sol), out
