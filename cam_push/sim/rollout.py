"""Closed-loop rollouts: the controller at every 1 ms physics step, in one ``lax.scan``.

The controller is the balancer (``wbc``), and with ``cam_enabled`` also the CAM reference
generator (``cam_reference``) and the motion optimization (``motion_opt``) that feed it.

A physics step is split around the controller so that every stage runs once per step, on fresh
kinematics (MJX's own ``step`` would need a second forward pass for that)::

    fwd_position (kinematics, CoM, inertia, contacts at the current q)
      -> controller (CAM reference, motion optimization, balancer; reads those quantities and
         qvel; writes ctrl)
      -> push (xfrc_applied at the current pelvis pose)
      -> fwd_velocity -> fwd_actuation -> fwd_acceleration -> constraint solve -> integrate

Static settings are a frozen ``RolloutConfig``; everything a user sweeps or differentiates is in
``RolloutParams`` (a pytree of arrays), so ``jax.vmap(rollout, in_axes=(None, ..., 0))`` batches
over it and ``jax.jvp`` differentiates through it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cam_push import dynamics
from cam_push.control import cam_reference, motion_opt, wbc
from cam_push.robot import toro
from cam_push.sim import contact_solve as _contact_solve
from cam_push.sim import metrics, push
from cam_push.sim.summary import (
    Record,
    RolloutSummary,
    initial_summary,
    measured_cop,
    update_summary,
)

__all__ = [
    "DESIGN_NAMES",
    "Design",
    "PlantParams",
    "RolloutConfig",
    "RolloutParams",
    "RolloutResult",
    "RolloutState",
    "Simulator",
    "apply_design",
    "batched",
    "default_design",
    "default_params",
    "design_of",
    "initial_state",
    "make_simulator",
    "quiet_steps",
    "with_storage_bound",
]


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static rollout settings (hashable; changing one recompiles)."""

    support: str = "double"  # "double" (keyframe `stand`) | "single_right" (`stand_right`)
    horizon_s: float = 3.0
    cam_enabled: bool = False  # the CAM hip strategy (Sec. III); False: plain balancer
    tau_z_max: float = 20.0  # N m, predefined z-axis torque limit of the virtual foot (Sec. III-C)
    record: bool = False  # return a per-step time series (for `simulate`, plots)
    wbc: wbc.WbcConfig | None = None  # defaults to WbcConfig(support)
    motion: motion_opt.MotionOptConfig | None = None  # defaults to MotionOptConfig(support)
    criteria: metrics.RecoveryCriteria = dataclasses.field(default_factory=metrics.RecoveryCriteria)
    # Model uncertainty: the physics uses ``params.plant`` (scaled masses, sole friction) while the
    # controller keeps the nominal model. Off: ``params.plant`` is ignored and each step runs
    # one forward-kinematics pass instead of two.
    plant_variation: bool = False
    # N m, temperature of the CAM reference's smoothed threshold logic (``cam_reference.step``'s
    # ``smoothing``; 0 = the exact logic of eqs. 23-24). For gradients
    # (``cam_push.studies.gradients``).
    cam_smoothing: float = 0.0
    # After the robot has fallen (``metrics``: a fall criterion violated, or diverged) its two
    # QPs stop iterating and reuse the last tick's solutions (``qp.SKIPPED``). A fall is final
    # (such a rollout is never recovered, whatever follows), so ``recovered`` is unchanged;
    # what changes is the motion after the fall, hence the margins, summaries and fell /
    # diverged statuses of fallen rollouts. Under ``vmap`` every QP loop runs as many
    # iterations as its slowest problem, and fallen robots' QPs are the slowest (the budget of
    # 200 on many ticks): a stability map (``region``), which reads only ``recovered``, turns it
    # on; the default keeps the controller working after the fall.
    freeze_qps_after_fall: bool = False
    # Forward-mode tangents of MJX's constraint solve (the contact forces): "implicit" (the
    # exact minimizer's, one Cholesky solve per tangent at the primal's active set;
    # ``_contact_solve``) or "unrolled" (jvp through every Newton iteration, as
    # ``mjx.solve``). The primal is the same either way.
    contact_tangents: str = "implicit"

    def __post_init__(self):
        if self.support not in wbc.SUPPORT_MODES:
            raise ValueError(f"support must be one of {wbc.SUPPORT_MODES}, got {self.support!r}")
        if self.horizon_s <= 0:
            raise ValueError(f"horizon_s must be > 0, got {self.horizon_s}")
        if self.contact_tangents not in _contact_solve.CONTACT_TANGENTS:
            raise ValueError(
                f"contact_tangents must be one of {_contact_solve.CONTACT_TANGENTS}, "
                f"got {self.contact_tangents!r}"
            )
        if self.wbc is None:
            object.__setattr__(self, "wbc", wbc.WbcConfig(support=self.support))
        elif self.wbc.support != self.support:
            raise ValueError("wbc.support must equal support")
        if self.motion is None:
            object.__setattr__(self, "motion", motion_opt.MotionOptConfig(support=self.support))
        elif self.motion.support != self.support:
            raise ValueError("motion.support must equal support")

    @property
    def keyframe(self) -> str:
        return "stand" if self.support == "double" else "stand_right"


class PlantParams(NamedTuple):
    """The simulated robot's deviation from the controller's nominal model (robustness studies).

    Used only with ``RolloutConfig.plant_variation``.
    """

    mass_scale: jax.Array  # () every body's mass and rotational inertia times this (CoM unchanged)
    friction: jax.Array  # () sliding friction coefficient of the sole-floor contacts (nominal 1)


class RolloutParams(NamedTuple):
    """Traced inputs of one rollout."""

    balancer: wbc.BalancerParams
    push: push.PushParams
    cam: cam_reference.CamRefParams  # alpha, beta per axis (eqs. 23, 27)
    motion: motion_opt.MotionOptParams  # Q_l, Q_p, K_p, K_a (eqs. 13-17)
    plant: PlantParams


class Design(NamedTuple):
    """The design parameters of the hip strategy that sweeps vary and the tuner optimizes.

    The four gain matrices are diagonal; each is given as one scaling of its hand-tuned default
    (``motion_opt.default_params``), so ``kp = 2`` doubles every entry of K_p.
    """

    alpha: jax.Array  # (3,) in [0, 1], activation threshold per axis x, y, z (eq. 23)
    beta: jax.Array  # (3,) in (0, 1], CAM reduction speed per axis (eq. 27)
    kp: jax.Array  # () > 0, scaling of K_p, posture convergence gain (eq. 16)
    ql: jax.Array  # () > 0, scaling of Q_l, CAM task weight (eq. 13)
    qp: jax.Array  # () > 0, scaling of Q_p, posture task weight (eq. 13)
    ka: jax.Array  # () > 0, scaling of K_a, limit-avoidance gain (eqs. 17, 17')
    mu: jax.Array  # () in (0, 2], friction coefficient assumed by the wrench QP (Sec. II-B)


# Scalar names of the design parameters, as configs and result tables spell them.
DESIGN_NAMES = (
    *(f"alpha_{a}" for a in "xyz"),
    *(f"beta_{a}" for a in "xyz"),
    "kp",
    "ql",
    "qp",
    "ka",
    "mu",
)


class RolloutResult(NamedTuple):
    metrics: metrics.RolloutMetrics
    summary: RolloutSummary
    record: Record | None


class RolloutState(NamedTuple):
    """Everything one rollout carries from one 1 ms tick to the next (``lax.scan``'s carry);
    ``Simulator.prefix`` returns it and ``Simulator.rollout_from`` continues from it."""

    dx: mjx.Data
    wbc: wbc.WbcState
    metrics: metrics.MetricsState
    cam: cam_reference.CamRefState
    motion: motion_opt.MotionOptState
    # The reference generator reads the balancer's ankle torque of the previous tick (1 ms): the
    # torque of this tick depends on the command the generator is about to produce.
    tau_ankle: jax.Array  # (3,) N m
    f_vz: jax.Array  # () N
    summary: RolloutSummary


class Simulator(NamedTuple):
    """Everything a rollout needs that does not change between rollouts (build once)."""

    cfg: RolloutConfig
    mx: mjx.Model
    idx: dynamics.ModelIndex
    push_ids: push.PushIds
    dx0: mjx.Data  # the keyframe state with position stages evaluated
    cmd: wbc.Command  # the balancing reference (hold the keyframe posture)
    torque_limit: jax.Array  # (n,) N m
    gravity: jax.Array  # (3,)
    total_mass: jax.Array  # ()
    layout: motion_opt.Layout  # adjusted DoF of the motion optimization
    limits: motion_opt.MotionLimits
    # (2, 2) m, [[x_min, y_min], [x_max, y_max]]: the support rectangle of the virtual stance
    # foot relative to its centre (the hull of both soles in double support, the stance sole in
    # single support); the measured CoP's margin (RolloutSummary) is taken against it
    support_box: jax.Array
    support_center: jax.Array  # (2,) m, world xy of the virtual foot at the start
    half_gap: jax.Array  # () m, half the lateral distance of the sole centres (0: single support)
    joint_qpos: tuple[int, ...]  # qpos indices of the limited hinge joints
    joint_mid: jax.Array  # (n_lim,) rad, middle of their ranges
    joint_half: jax.Array  # (n_lim,) rad, half-widths of their ranges
    joint_dofs: tuple[int, ...]  # qvel indices of the same joints
    joint_rate: jax.Array  # (n_lim,) rad/s, their velocity limits (toro.velocity_limits)
    leg_actuators: tuple[int, ...]  # actuator (motor) indices of toro.LEG_JOINTS

    @property
    def n_steps(self) -> int:
        return round(self.cfg.horizon_s / float(self.mx.opt.timestep))

    @property
    def weight(self) -> jax.Array:
        """() N, the robot's weight m g (the soles' total vertical force standing)."""
        return self.total_mass * (-self.gravity[2])

    def virtual_foot_box(self, balancer: wbc.BalancerParams, f_vz: jax.Array) -> jax.Array:
        """The CoP rectangle of eq. (22), ``(2, 2)`` m relative to the virtual foot centre: the
        area the wrench QP lets the combined CoP reach, so that eq. (23)'s thresholds are
        fractions of the limit the balancer enforces.

        Each sole's CoP lies within ``c = cop_margin * half-size`` of its centre (``wbc``'s CoP
        rows). In double support each sole also carries at least ``fz_min``, so the combined
        CoP reaches the hull's side only as far as the other sole's share allows: with ``f_vz``
        N in all, the outer sole carrying ``f_vz - fz_min`` at ``g + c_y`` and the other
        ``fz_min`` at ``-g + c_y`` (``g = half_gap``), its lateral reach from the virtual foot's
        centre is ``c_y + g (1 - 2 fz_min / f_vz)``; the ``g`` term is zero once
        ``f_vz <= 2 fz_min``. ``balancer``: ``BalancerParams`` (traced ``cop_margin``,
        ``fz_min``); ``f_vz``: () N, the total vertical contact force."""
        hx, hy = (balancer.cop_margin * h for h in toro.SOLE_HALF_SIZE)
        share = jnp.clip(1.0 - 2.0 * balancer.fz_min / jnp.maximum(f_vz, 1e-9), 0.0, 1.0)
        reach = hy + self.half_gap * share
        return jnp.stack([jnp.stack([-hx, -reach]), jnp.stack([hx, reach])])

    def capture_area(self, balancer: wbc.BalancerParams) -> metrics.CaptureArea:
        """The recovery margin's capture area (``metrics.CaptureArea``): the CoP rectangle of
        ``virtual_foot_box`` with the soles carrying the robot's weight, about the virtual
        foot's start, and the pendulum's omega = sqrt(g / z_0), z_0 the CoM's height above the
        stance soles at the keyframe."""
        soles = self.dx0.site_xpos[np.array(self.idx.sole_sites), 2]
        stance = soles if self.cfg.support == "double" else soles[:1]
        z0 = self.cmd.com[2] - jnp.mean(stance)
        return metrics.CaptureArea(
            center=self.support_center,
            half=self.virtual_foot_box(balancer, self.weight)[1],
            omega=jnp.sqrt(-self.gravity[2] / z0),
        )

    def rollout(self, params: RolloutParams) -> RolloutResult:
        """Run one closed-loop rollout (pure; jit/vmap/jvp it).

        Matrix products are traced at full float32 precision: on NVIDIA GPUs JAX's default
        lets float32 matmuls run in TensorFloat-32 (10-bit mantissa), with which the closed loop
        falls at pushes it recovers from on a CPU in float32 and float64 (on an H100: a 16 N s
        push at 45 deg; docs/performance.md, "Precision"). It changes nothing in float64 or on
        a CPU.
        """
        with jax.default_matmul_precision("highest"):
            return _rollout(self, params)

    def prefix(self, params: RolloutParams, n_steps: int) -> RolloutState:
        """The state after the first ``n_steps`` ticks (static) of ``rollout(params)``.

        With ``n_steps <= quiet_steps(sim, start_s)`` the push has not acted yet, so one prefix
        serves every impulse of a case: ``rollout_from(p, prefix(q, k), k)`` is ``rollout(p)``
        for any ``p`` that differs from ``q`` in ``push.impulse_Ns`` only (the force before the
        window is exactly 0 whatever the impulse), up to round-off: the split scan compiles to
        other fusions (tests/test_region.py measures it). Not with ``record``.
        """
        if self.cfg.record:
            raise ValueError("prefix: a recording rollout keeps its whole time series")
        with jax.default_matmul_precision("highest"):
            state, _ = _advance(self, params, initial_state(self, params), 0, n_steps)
            return state

    def rollout_from(
        self, params: RolloutParams, state: RolloutState, first_step: int
    ) -> RolloutResult:
        """``rollout(params)`` continued from ``state`` = the state before tick ``first_step``
        (static; e.g. ``prefix(params, first_step)``) to the horizon. Not with ``record``."""
        if self.cfg.record:
            raise ValueError("rollout_from: a recording rollout keeps its whole time series")
        with jax.default_matmul_precision("highest"):
            state, rec = _advance(self, params, state, first_step, self.n_steps - first_step)
            return _finish(self, params, state, rec)


def quiet_steps(sim: Simulator, start_s: float) -> int:
    """Ticks before a push starting at ``start_s`` (s) can act: ``k`` such that ticks
    ``0 .. k - 1`` run at least one tick before ``start_s`` (``push.push_force`` is exactly 0
    there; the tick of slack absorbs the round-off of the accumulated ``dx.time``), clipped
    to ``[0, horizon]``."""
    dt = float(sim.mx.opt.timestep)
    k = int(np.floor(start_s / dt)) - 1
    return int(min(max(k, 0), sim.n_steps))


def make_simulator(
    cfg: RolloutConfig, m: mujoco.MjModel | None = None, dtype=jnp.float64
) -> Simulator:
    """Build the static parts of a rollout for ``cfg`` (model on the default JAX device)."""
    # The default float64 becomes float32 where JAX runs without x64 (CAM_PUSH_PRECISION=
    # float32), as JAX would truncate it anyway: here once, not with a warning per array.
    dtype = jax.dtypes.canonicalize_dtype(dtype)
    m = toro.load_model() if m is None else m
    idx = dynamics.model_index(m)
    mx = mjx.put_model(m, impl="jax")
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(cfg.keyframe).id)
    mujoco.mj_forward(m, d)
    dx0 = mjx.put_data(m, d, impl="jax")
    dx0 = _fwd_position(mx, dx0)
    frame = dynamics.centroidal_frame(mx, dx0, idx)
    cmd = wbc.reference_command(frame, dx0.qpos, idx)
    lay = motion_opt.layout(m, idx, cfg.support)
    # Support area of the virtual stance foot, relative to its centre (Sec. III-B): the hull of
    # both soles in double support (soles side by side, world-aligned), the stance sole else.
    hx, hy = toro.SOLE_HALF_SIZE
    soles = np.asarray(frame.sole_pos)
    half_gap = 0.5 * abs(soles[0, 1] - soles[1, 1]) if cfg.support == "double" else 0.0
    support_box = np.array([[-hx, -hy - half_gap], [hx, hy + half_gap]])
    centre = soles[:, :2].mean(axis=0) if cfg.support == "double" else soles[0, :2]
    hinge = [
        j
        for j in range(m.njnt)
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and m.jnt_limited[j]
    ]
    rng = m.jnt_range[hinge]
    motor_of = {int(m.actuator_trnid[i, 0]): i for i in range(m.nu)}
    rate = toro.velocity_limits(m)[[motor_of[j] for j in hinge]]
    return Simulator(
        cfg=cfg,
        mx=mx,
        idx=idx,
        push_ids=push.push_ids(m),
        dx0=dx0,
        cmd=cmd,
        torque_limit=jnp.asarray(m.actuator_ctrlrange[:, 1], dtype),
        gravity=jnp.asarray(m.opt.gravity, dtype),
        total_mass=jnp.asarray(m.body_subtreemass[0], dtype),
        layout=lay,
        limits=motion_opt.motion_limits(m, lay, cfg.motion, dtype),
        support_box=jnp.asarray(support_box, dtype),
        support_center=jnp.asarray(centre, dtype),
        half_gap=jnp.asarray(half_gap, dtype),
        joint_qpos=tuple(int(m.jnt_qposadr[j]) for j in hinge),
        joint_mid=jnp.asarray(rng.mean(axis=1), dtype),
        joint_half=jnp.asarray(0.5 * (rng[:, 1] - rng[:, 0]), dtype),
        joint_dofs=tuple(int(m.jnt_dofadr[j]) for j in hinge),
        joint_rate=jnp.asarray(rate, dtype),
        leg_actuators=tuple(motor_of[m.joint(n).id] for n in toro.LEG_JOINTS),
    )


def default_params(sim: Simulator, push_params: push.PushParams | None = None) -> RolloutParams:
    """Default gains, the paper's alpha = 0.9, beta = 0.4 on every axis, and (unless given) no
    push."""
    dt = sim.total_mass.dtype
    if push_params is None:
        push_params = push.PushParams(
            impulse_Ns=jnp.asarray(0.0, dt),
            direction_deg=jnp.asarray(0.0, dt),
            duration_s=jnp.asarray(0.1, dt),
            start_s=jnp.asarray(1.0, dt),
            height_offset_m=jnp.asarray(0.0, dt),
        )
    return RolloutParams(
        balancer=wbc.default_balancer_params(sim.idx, dt),
        push=push_params,
        cam=cam_reference.CamRefParams(
            alpha=jnp.full(3, 0.9, dt), beta=jnp.full(3, 0.4, dt), l_max=jnp.full(3, jnp.inf, dt)
        ),
        motion=motion_opt.default_params(sim.layout, dt),
        plant=PlantParams(
            mass_scale=jnp.asarray(1.0, dt),
            friction=jnp.asarray(float(sim.mx.pair_friction[0, 0]), dt),
        ),
    )


def default_design(dtype=jnp.float64) -> Design:
    """The paper's alpha = 0.9, beta = 0.4 on every axis, unit gain scalings, mu = 0.5."""
    dtype = jax.dtypes.canonicalize_dtype(dtype)  # float32 without x64, as in make_simulator
    one = jnp.asarray(1.0, dtype)
    return Design(
        alpha=jnp.full(3, 0.9, dtype),
        beta=jnp.full(3, 0.4, dtype),
        kp=one,
        ql=one,
        qp=one,
        ka=one,
        mu=jnp.asarray(0.5, dtype),
    )


def apply_design(sim: Simulator, params: RolloutParams, design: Design) -> RolloutParams:
    """``params`` with the design parameters set; the gain scalings multiply the defaults of
    ``motion_opt.default_params`` (not ``params``'), so applying twice is idempotent.

    Pure and differentiable in ``design`` (forward and reverse mode).
    """
    base = motion_opt.default_params(sim.layout, sim.total_mass.dtype)
    motion = motion_opt.MotionOptParams(
        ql=base.ql * design.ql,
        qp=base.qp * design.qp,
        kp=base.kp * design.kp,
        ka=base.ka * design.ka,
        ka_leg=base.ka_leg * design.ka,
    )
    return params._replace(
        cam=params.cam._replace(alpha=design.alpha, beta=design.beta),  # keeps the bound l_max
        motion=motion,
        balancer=params.balancer._replace(mu=design.mu),
    )


def with_storage_bound(params: RolloutParams, l_max) -> RolloutParams:
    """``params`` with the CAM storage bound of the reference generator set (not in the paper;
    ``cam_reference``'s "Storage bound").

    Args:
        l_max: (3,) or broadcastable, N m s, bound on |l_ref| per axis x, y, z; entries <= 0
            mean no bound on that axis (the paper's generator), stored as +inf.
    """
    dt = params.cam.alpha.dtype
    lm = jnp.broadcast_to(jnp.asarray(l_max, dt), params.cam.alpha.shape)
    return params._replace(cam=params.cam._replace(l_max=jnp.where(lm > 0, lm, jnp.inf)))


def design_of(design: Design) -> dict[str, float]:
    """A (host) design as ``{name: value}`` in ``DESIGN_NAMES`` order."""
    a, b = np.asarray(design.alpha), np.asarray(design.beta)
    out = {f"alpha_{x}": float(a[i]) for i, x in enumerate("xyz")}
    out |= {f"beta_{x}": float(b[i]) for i, x in enumerate("xyz")}
    out |= {k: float(getattr(design, k)) for k in ("kp", "ql", "qp", "ka", "mu")}
    return out


def plant_model(mx: mjx.Model, plant: PlantParams) -> mjx.Model:
    """The simulated robot: masses and inertias scaled, sole-floor friction replaced (traced)."""
    fr = mx.pair_friction.at[:, :2].set(plant.friction)
    return mx.replace(
        body_mass=mx.body_mass * plant.mass_scale,
        body_inertia=mx.body_inertia * plant.mass_scale,
        pair_friction=fr,
    )


# MJX's position stages as one jitted function. Called inside a traced rollout it becomes a
# nested call, which XLA inlines; its trace is made once per model and data shapes and reused by
# every call site (each tick, the rollout's end) and by every later program of the process,
# instead of tracing MJX's kinematics afresh each time.
_fwd_position = jax.jit(mjx.fwd_position)


def _tied_to(params: RolloutParams, state: RolloutState) -> RolloutState:
    """``state``, value for value, but computed from every float leaf of ``params``.

    Each leaf gets ``+ z`` with ``z = -0.0`` (exactly: ``x + (-0.0)`` is ``x`` for every
    float, signed zeros and NaN included), ``z`` built from ``params`` so that it is batched
    wherever ``params`` is and has a tangent wherever ``params`` has. ``lax.scan``'s batching
    and forward-mode rules find the carry's batched and differentiated parts by a fixed point
    that re-transforms the whole tick once per round; a carry that starts as constants (the
    keyframe, controllers at rest) takes about four rounds, a carry tied to ``params`` one, and
    the trace of a batched rollout about half the time. The outputs are bit for bit the same
    (with ``plant_variation`` the same to round-off: XLA fuses the program differently).
    """
    zeros = [
        jnp.sum(jnp.where(jnp.isfinite(x), x, 0.0) * 0.0)  # +-0.0, finite
        for x in jax.tree.leaves(params)
        if jnp.issubdtype(jnp.result_type(x), jnp.floating)
    ]
    z = -jnp.abs(sum(zeros))  # -0.0

    def tie(x):
        x = jnp.asarray(x)
        if x.dtype == jnp.bool_:
            return x | (z > 0)
        return x + z.astype(x.dtype)  # integers: int(-0.0) = 0

    return jax.tree.map(tie, state)


def _physics_after_control(
    mx: mjx.Model, dx: mjx.Data, contact_tangents: str = "implicit"
) -> mjx.Data:
    """The velocity, actuation, acceleration, constraint and integration stages of a step
    (``mjx.step``'s after ``fwd_position``); ``contact_tangents``: ``RolloutConfig``'s."""
    dx = mjx.fwd_velocity(mx, dx)
    dx = mjx.fwd_actuation(mx, dx)
    dx = mjx.fwd_acceleration(mx, dx)
    dx = _contact_solve.solve(mx, dx, contact_tangents)
    if mx.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return mjx.implicit(mx, dx)
    return mjx.euler(mx, dx)


def _rollout(sim: Simulator, params: RolloutParams) -> RolloutResult:
    state, rec = _advance(sim, params, initial_state(sim, params), 0, sim.n_steps)
    return _finish(sim, params, state, rec)


def initial_state(sim: Simulator, params: RolloutParams) -> RolloutState:
    """The state before the first tick: the keyframe, controller states at rest (the margin's
    capture area depends on ``params.balancer``'s ``cop_margin`` and ``fz_min``)."""
    cfg, mx = sim.cfg, sim.mx
    dtype = sim.total_mass.dtype
    area = sim.capture_area(params.balancer)
    return RolloutState(
        dx=sim.dx0,
        wbc=wbc.init_state(cfg.wbc, dtype),
        metrics=metrics.init(mx, sim.dx0, cfg.support, area, jnp.zeros(2, dtype)),
        cam=cam_reference.init_state(dtype),
        motion=motion_opt.init_state(sim.cmd, sim.layout, cfg.motion),
        tau_ankle=jnp.zeros(3, dtype),
        f_vz=sim.weight,
        summary=initial_summary(dtype),
    )


def _plant(sim: Simulator, params: RolloutParams) -> mjx.Model:
    """The physics model; the controller always uses the nominal ``sim.mx``."""
    return plant_model(sim.mx, params.plant) if sim.cfg.plant_variation else sim.mx


# The stages of a tick (``_advance``), also timed one by one by benchmarks/profile_bench.py.


def _cam_stage(sim: Simulator, params: RolloutParams, carry: RolloutState):
    """The CAM reference of this tick (eqs. 22-27) from the last tick's ankle torque and
    vertical force: ``(CamRefState, CamRefOutput, tau_min (3,) N m, tau_max (3,) N m)``. The
    limits of eq. (22) come from the CoP rectangle the wrench QP enforces at that force
    (``Simulator.virtual_foot_box``)."""
    cfg = sim.cfg
    box = sim.virtual_foot_box(params.balancer, carry.f_vz)
    tau_min, tau_max = cam_reference.torque_limits(carry.f_vz, box[0], box[1], cfg.tau_z_max)
    cam_state, cam_out = cam_reference.step(
        params.cam,
        carry.cam,
        carry.tau_ankle,
        tau_min,
        tau_max,
        float(sim.mx.opt.timestep),
        cfg.cam_smoothing,
    )
    return cam_state, cam_out, tau_min, tau_max


def _motion_stage(
    sim: Simulator,
    params: RolloutParams,
    carry: RolloutState,
    pd: dynamics.PaperDynamics,
    l_ref: jax.Array,
    qp_active: jax.Array | None = None,
):
    """The balancer's command (eq. 5) for ``l_ref`` (3,) N m s: the motion optimization's
    (eqs. 13-17) with ``cam_enabled``, else the held posture:
    ``(MotionOptState, wbc.Command, MotionOptOutput)``. ``qp_active``: see ``_qp_active``."""
    cfg = sim.cfg
    if cfg.cam_enabled:
        return motion_opt.step(
            params.motion,
            cfg.motion,
            sim.layout,
            sim.limits,
            carry.motion,
            pd,
            sim.cmd,
            l_ref,
            float(sim.mx.opt.timestep),
            carry.dx.qpos,
            qp_active,
        )
    # Plain balancer: the reference generator still runs (it reports what the hip strategy
    # would have been asked for) but nothing moves the upper body.
    dtype = l_ref.dtype
    zk = jnp.zeros(len(sim.layout.task), dtype)
    mout = motion_opt.MotionOptOutput(
        xdot_opt=zk,
        xdot_lo=zk,
        xdot_hi=zk,
        l_cmd=jnp.zeros(3, dtype),
        qp_status=jnp.zeros((), jnp.int32),
        qp_iterations=jnp.zeros((), jnp.int32),
        qp_q=zk,
        leg_lo=jnp.full(len(sim.layout.leg_dofs), -jnp.inf, dtype),
        leg_hi=jnp.full(len(sim.layout.leg_dofs), jnp.inf, dtype),
    )
    return carry.motion, sim.cmd, mout


def _balance_stage(
    sim: Simulator,
    params: RolloutParams,
    carry: RolloutState,
    frame: dynamics.CentroidalFrame,
    pd: dynamics.PaperDynamics,
    dxc: mjx.Data,
    cmd: wbc.Command,
    qp_active: jax.Array | None = None,
):
    """The balancer (eqs. 5-9, its wrench QP included) at the measured state: ``dxc`` is the
    controller's (nominal model's) data with the position stages evaluated, ``frame`` and
    ``pd`` its quantities: ``(WbcState, WbcOutput)``. ``qp_active``: see ``_qp_active``."""
    return wbc.balance(
        params.balancer,
        sim.cfg.wbc,
        carry.wbc,
        sim.mx,
        dxc,
        frame,
        pd,
        cmd,
        sim.torque_limit,
        sim.gravity,
        sim.total_mass,
        sim.idx,
        qp_active,
        feedforward=sim.cfg.cam_enabled,
    )


def _qp_active(cfg: RolloutConfig, m: metrics.MetricsState) -> jax.Array | None:
    """() bool, False once the rollout has fallen or diverged, with
    ``cfg.freeze_qps_after_fall``; None (always solve) without."""
    if not cfg.freeze_qps_after_fall:
        return None
    return ~(jnp.isfinite(m.fall_time_s) | m.diverged)


class _Post(NamedTuple):
    """What a tick computes between the balancer and the physics (``_post_stage``)."""

    dx: mjx.Data  # torques applied, the push's force set
    metrics: metrics.MetricsState
    cop: jax.Array  # (2,) m, world xy, measured (``measured_cop``)
    contact_fz: jax.Array  # () N
    summary: RolloutSummary


def _post_stage(
    sim: Simulator,
    params: RolloutParams,
    mp: mjx.Model,
    carry: RolloutState,
    dx: mjx.Data,
    frame: dynamics.CentroidalFrame,
    out: wbc.WbcOutput,
    t,
) -> _Post:
    """Apply the torques and the push to ``dx`` (plant model ``mp``), update the recovery
    metrics at time ``t`` (s), measure the CoP and fold the tick into the summary."""
    # A diverged state must not poison the controller's warm start of the next tick.
    dx = dx.replace(ctrl=jnp.where(jnp.isfinite(out.tau), out.tau, 0.0))
    dx = push.apply_push(mp, dx, params.push, sim.push_ids.body, sim.push_ids.site)
    legs = np.array(sim.leg_actuators)
    usage = metrics.leg_torque_usage(dx.ctrl[legs], sim.torque_limit[legs])
    mstate = metrics.update(sim.cfg.criteria, carry.metrics, mp, dx, t, frame.com_vel[:2], usage)
    cop, fz = measured_cop(mp, dx)
    summary = update_summary(sim, carry.summary, frame.cam, out.tau_hip, cop, fz, dx.qpos, dx.qvel)
    return _Post(dx, mstate, cop, fz, summary)


def _advance(
    sim: Simulator, params: RolloutParams, state: RolloutState, first_step: int, n_steps: int
) -> tuple[RolloutState, Record | None]:
    """Ticks ``first_step .. first_step + n_steps - 1`` (static) from ``state``."""
    cfg, mx, idx = sim.cfg, sim.mx, sim.idx
    dt = float(mx.opt.timestep)
    mp = _plant(sim, params)

    def step(carry: RolloutState, k):
        t = k * dt
        dx = _fwd_position(mp, carry.dx)
        # What the controller believes: the nominal model's mass-dependent quantities (CoM,
        # CMM, M) at the measured state; kinematics are the same for both models.
        dxc = _fwd_position(mx, carry.dx) if cfg.plant_variation else dx
        frame = dynamics.centroidal_frame(mx, dxc, idx)
        pd = dynamics.paper_dynamics(frame, dynamics.inertia_matrix(mx, dxc), idx)
        # CAM reference (eqs. 22-27) and motion optimization (eqs. 13-17) -> command (eq. 5).
        cam_state, cam_out, tau_min, tau_max = _cam_stage(sim, params, carry)
        active = _qp_active(cfg, carry.metrics)
        mstate_opt, cmd, mout = _motion_stage(sim, params, carry, pd, cam_out.l_ref, active)
        wstate, out = _balance_stage(sim, params, carry, frame, pd, dxc, cmd, active)
        post = _post_stage(sim, params, mp, carry, dx, frame, out, t)
        dx = post.dx
        rec = None
        if cfg.record:
            rec = Record(
                t=jnp.asarray(t, frame.com.dtype),
                com=frame.com,
                com_vel=frame.com_vel,
                cam=frame.cam,
                pelvis_height=dx.xpos[idx.base_body, 2],
                cop=post.cop,
                contact_fz=post.contact_fz,
                w_des=out.w_des,
                wrench=out.wrench,
                tau_v=out.tau_v,
                tau_ankle=out.tau_ankle,
                tau_hip=out.tau_hip,
                f_vz=out.f_vz,
                push_force=push.push_force(params.push, t),
                tau=out.tau,
                qp_status=out.qp_status,
                qp_iterations=out.qp_iterations,
                motion_qp_iterations=mout.qp_iterations,
                qpos=dx.qpos,
                qvel=dx.qvel,
                phase=cam_out.phase,
                l_ref=cam_out.l_ref,
                l_cmd=mout.l_cmd,
                tau_min=tau_min,
                tau_max=tau_max,
                xdot_opt=mout.xdot_opt,
                xdot_lo=mout.xdot_lo,
                xdot_hi=mout.xdot_hi,
                motion_q=mout.qp_q,
                motion_leg_lo=mout.leg_lo,
                motion_leg_hi=mout.leg_hi,
            )
        dx = _physics_after_control(mp, dx, cfg.contact_tangents)
        new = RolloutState(
            dx=dx,
            wbc=wstate,
            metrics=post.metrics,
            cam=cam_state,
            motion=mstate_opt,
            tau_ankle=out.tau_ankle,
            f_vz=out.f_vz,
            summary=post.summary,
        )
        return new, rec

    state = _tied_to(params, state)
    return jax.lax.scan(step, state, jnp.arange(first_step, first_step + n_steps))


def _finish(
    sim: Simulator, params: RolloutParams, state: RolloutState, rec: Record | None
) -> RolloutResult:
    """The rollout's result from its state after the last tick."""
    mp = _plant(sim, params)
    final = _fwd_position(mp, state.dx)
    com_ref = sim.cmd.com[:2]
    # final CoM via the whole-body subtree (metrics reads subtree_com[0])
    result = metrics.finalize(sim.cfg.criteria, state.metrics, final, com_ref)
    return RolloutResult(metrics=result, summary=state.summary, record=rec)


# Rows per block of ``vmap_blocks`` on the CPU backend. jaxlib 0.10.2's batched LAPACK kernels
# (potrf, syevd, trsm: the QPs' factorizations) split a large batch over XLA:CPU's intra-op
# pool and wait for it; when two such kernels run at once on a 2-core machine both pool workers
# wait and nothing runs (measured: ``batched`` at 256 CAM rollouts hung with both workers in
# ``jax::ParallelBatchMap``, gdb). Blocks of 16 rows have never hung here (the test suite and
# 1 320 finite-difference rollouts in blocks of 16).
CPU_BLOCK = 16


def vmap_blocks(fn, block: int | None = None):
    """``jax.vmap(fn)`` over axis 0 of every argument, run as ``lax.map`` over blocks of
    ``block`` rows when the batch is larger (padded with the last row; results trimmed).

    ``block=None``: ``CPU_BLOCK`` on the CPU backend, unblocked elsewhere (decided at trace
    time). Same results as ``jax.vmap(fn)`` row by row; one compiled program for any batch.
    """
    v = jax.vmap(fn)

    def run(*args):
        b = jax.tree.leaves(args)[0].shape[0]
        size = block if block is not None else (CPU_BLOCK if jax.default_backend() == "cpu" else 0)
        if size <= 0 or b <= size:
            return v(*args)
        nb = -(-b // size)

        def split(x):
            x = jnp.concatenate([x, jnp.repeat(x[-1:], nb * size - b, axis=0)])
            return x.reshape(nb, size, *x.shape[1:])

        out = jax.lax.map(lambda a: v(*a), jax.tree.map(split, args))
        return jax.tree.map(lambda y: y.reshape(nb * size, *y.shape[2:])[:b], out)

    return run


def batched(sim: Simulator):
    """A jitted ``vmap`` of ``sim.rollout`` over a leading batch axis of ``params`` (in blocks
    on the CPU: ``vmap_blocks``).

    Build it once and reuse it: each new batch shape compiles once.
    """
    return jax.jit(vmap_blocks(sim.rollout))


def to_numpy(tree):
    """Device arrays -> numpy (host) for writing results."""
    return jax.tree.map(np.asarray, tree)
