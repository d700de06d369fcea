"""What a rollout measures besides its recovery metrics, tick by tick.

``RolloutSummary``: the peaks of one rollout (CAM, hip torque, the measured CoP's distance to the
support edge, joint range and speed usage), accumulated online without storing a trajectory:
``initial_summary`` before the first tick, ``update_summary`` folds in each tick. ``Record``: the
per-step time series a recording rollout (``RolloutConfig.record``) keeps. ``measured_cop``: the
CoP and normal force of the sole-floor contacts from the constraint forces of the last solve.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

__all__ = ["Record", "RolloutSummary", "initial_summary", "measured_cop", "update_summary"]


class RolloutSummary(NamedTuple):
    """Peaks of one rollout, accumulated online (no trajectory stored)."""

    cam_peak: jax.Array  # (3,) N m s, max_t |L| per world axis (measured CAM about the CoM)
    hip_torque_peak: jax.Array  # () N m, max_t |tau_hip| (eq. 19)
    cop_margin_min: jax.Array  # () m, min over ticks with contact of the measured CoP's signed
    # distance to the edge of the support rectangle (negative: outside); +inf without contact
    joint_limit_usage_max: jax.Array  # () max_t, joints |q - mid| / half-range (1: at a limit)
    joint_speed_usage_max: jax.Array  # () max_t, joints |qdot| / velocity limit (1: at it)
    # The joints the motion optimization moves (motion_opt.layout; eqs. 15, 17 bound them):
    opt_joint_usage_max: jax.Array  # () max_t, those joints' |q - mid| / half-range (measured q)
    opt_speed_usage_max: jax.Array  # () max_t, their |qdot| / velocity limit (measured qdot)


class Record(NamedTuple):
    """Per-step time series (leading axis: step), world axes."""

    t: jax.Array  # (T,) s, time at the start of the step
    com: jax.Array  # (T, 3) m
    com_vel: jax.Array  # (T, 3) m/s
    cam: jax.Array  # (T, 3) N m s, measured CAM about the CoM
    pelvis_height: jax.Array  # (T,) m
    cop: jax.Array  # (T, 2) m, CoP of the measured contact forces (NaN-free: 0 without contact)
    contact_fz: jax.Array  # (T,) N, total measured normal force
    w_des: jax.Array  # (T, 6) N and N m, desired CoM wrench (eq. 8)
    wrench: jax.Array  # (T, 12) N and N m, the wrench QP's sole wrenches (f_r, t_r, f_l, t_l)
    tau_v: jax.Array  # (T, 3) N m, virtual stance-foot torque (eq. 18)
    tau_ankle: jax.Array  # (T, 3) N m (eq. 19)
    tau_hip: jax.Array  # (T, 3) N m (eq. 19)
    f_vz: jax.Array  # (T,) N
    push_force: jax.Array  # (T, 3) N
    tau: jax.Array  # (T, n) N m, commanded joint torques
    qp_status: jax.Array  # (T,) int32
    qp_iterations: jax.Array  # (T,) int32, wrench QP's ADMM iterations
    motion_qp_iterations: jax.Array  # (T,) int32, motion QP's ADMM iterations (0 with CAM off)
    qpos: jax.Array  # (T, nq)
    qvel: jax.Array  # (T, nv)
    phase: jax.Array  # (T, 3) int32, CAM reference phase per axis (0 idle .. 3 recovery)
    l_ref: jax.Array  # (T, 3) N m s, reference CAM
    l_cmd: jax.Array  # (T, 3) N m s, commanded CAM (motion optimization output)
    tau_min: jax.Array  # (T, 3) N m, virtual-foot torque limits (eq. 22)
    tau_max: jax.Array  # (T, 3) N m
    xdot_opt: jax.Array  # (T, k) optimized velocities (zeros with CAM off)
    xdot_lo: jax.Array  # (T, k) their bounds (eq. 17)
    xdot_hi: jax.Array  # (T, k)
    motion_q: jax.Array  # (T, k) linear term of the motion-optimization QP (13) (zeros, CAM off)
    motion_leg_lo: jax.Array  # (T, 12) bounds of its leg rows (17') (-inf / +inf: none)
    motion_leg_hi: jax.Array  # (T, 12)


def initial_summary(dtype) -> RolloutSummary:
    """The summary before the first tick: zero peaks, no CoP margin yet (+inf)."""
    return RolloutSummary(
        cam_peak=jnp.zeros(3, dtype),
        hip_torque_peak=jnp.zeros((), dtype),
        cop_margin_min=jnp.asarray(jnp.inf, dtype),
        joint_limit_usage_max=jnp.zeros((), dtype),
        joint_speed_usage_max=jnp.zeros((), dtype),
        opt_joint_usage_max=jnp.zeros((), dtype),
        opt_speed_usage_max=jnp.zeros((), dtype),
    )


def update_summary(sim, s: RolloutSummary, cam, tau_hip, cop, fz, qpos, qvel) -> RolloutSummary:
    """Fold one tick into the running peaks (see ``RolloutSummary``)."""
    lo = sim.support_center + sim.support_box[0]
    hi = sim.support_center + sim.support_box[1]
    edge = jnp.min(jnp.concatenate([cop - lo, hi - cop]))
    # Only ticks that carry weight: without contact the CoP is undefined (0 by convention).
    edge = jnp.where(fz > 0.1 * sim.weight, edge, jnp.inf)
    q = qpos[np.array(sim.joint_qpos)]
    usage = jnp.max(jnp.abs(q - sim.joint_mid) / sim.joint_half)
    speed = jnp.max(jnp.abs(qvel[np.array(sim.joint_dofs)]) / sim.joint_rate)
    slots = np.array(sim.layout.joint_slots)  # the optimized joints, motion_opt.limits order
    lim = sim.limits
    q_opt = qpos[np.array(sim.idx.joint_qpos)[slots]]
    qd_opt = qvel[np.array(sim.idx.joint_dofs)[slots]]
    opt_usage = jnp.max(
        jnp.abs(q_opt - 0.5 * (lim.q_hi + lim.q_lo)) / (0.5 * (lim.q_hi - lim.q_lo))
    )
    opt_speed = jnp.max(jnp.abs(qd_opt) / lim.qd_max)
    # Double where: the norm's gradient at tau_hip = 0 would be NaN.
    sq = jnp.sum(tau_hip**2)
    hip = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    return RolloutSummary(
        cam_peak=jnp.maximum(s.cam_peak, jnp.abs(cam)),
        hip_torque_peak=jnp.maximum(s.hip_torque_peak, hip),
        cop_margin_min=jnp.minimum(s.cop_margin_min, edge),
        joint_limit_usage_max=jnp.maximum(s.joint_limit_usage_max, usage),
        joint_speed_usage_max=jnp.maximum(s.joint_speed_usage_max, speed),
        opt_joint_usage_max=jnp.maximum(s.opt_joint_usage_max, opt_usage),
        opt_speed_usage_max=jnp.maximum(s.opt_speed_usage_max, opt_speed),
    )


def measured_cop(mx: mjx.Model, dx: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """CoP ``(2,)`` m (world xy) and total normal force ``()`` N of the sole-floor contacts.

    Uses the constraint forces of the last solve (``efc_force``) through ``mjx``'s contact-force
    decoding. A contact that is not active has zero force, so it does not bias the mean.
    """
    ncon = dx._impl.contact.dist.shape[0]
    forces = jnp.stack(
        [mjx._src.support.contact_force(mx, dx, i, to_world_frame=True)[:3] for i in range(ncon)]
    )
    pos = dx._impl.contact.pos
    fz = jnp.maximum(forces[:, 2], 0.0)
    total = jnp.sum(fz)
    # Double where: without contact (flight, fall) the CoP is undefined; report 0 and keep the
    # gradient finite.
    safe = jnp.where(total > 1e-6, total, 1.0)
    cop = jnp.where(total > 1e-6, jnp.einsum("c,ci->i", fz, pos[:, :2]) / safe, 0.0)
    return cop, total
