"""The balancer's feedforward, eq. (20) complete, against MuJoCo's C functions.

* ``dynamics.velocity_products``: ``Jdot_x v`` against ``mj_jacDot`` (the CoM rows as the
  mass-weighted body COM points), ``C(q, v) v`` against ``mj_rne`` without gravity.
* Eq. (21): at states sampled from pushed CAM rollouts in double and single support, the hip
  torque of eq. (19) that the balancer computes equals the rate of change of the commanded CAM,
  ``ldot_cmd = d/dt (A(q) qvel_cmd)`` along the commanded motion, within 1 % of ``|ldot_cmd|``.
  The reference takes the commanded task velocities and accelerations from the record
  (``xdot_opt`` and its difference), maps them through MuJoCo's Jacobians (``mj_jacSite``,
  ``mj_jacSubtreeCom``, ``mj_jacDot``) and differentiates MuJoCo's CMM (``mj_angmomMat``) by
  central differences along the commanded motion.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cam_push import dynamics

EPS = 1e-6  # central-difference step along the commanded motion (s)
EQ21_RTOL = 0.01  # the bound: within 1 % of |ldot_cmd|
LDOT_MIN = 5.0  # N m: sampled ticks where the hip strategy asks for a real torque


def _jdot_v_reference(m, d, idx, v) -> np.ndarray:
    """``Jdot_x v`` (eq. 2 order) from ``mj_jacDot`` at ``d`` (``d.qvel = v``, forwarded)."""
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    a_com = np.zeros(3)
    for b in range(1, m.nbody):
        mujoco.mj_jacDot(m, d, jp, jr, d.xipos[b], b)
        a_com += m.body_mass[b] * (jp @ v)
    rows = [a_com / m.body_mass.sum(), np.zeros(3)]
    for s in idx.sole_sites:
        mujoco.mj_jacDot(m, d, jp, jr, d.site_xpos[s], m.site_bodyid[s])
        rows += [jp @ v, jr @ v]
    return np.concatenate([*rows, np.zeros(len(idx.free_dofs))])


def test_velocity_products_match_mujoco(toro_model, mjx_model, model_idx):
    m, idx = toro_model, model_idx
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    rng = np.random.default_rng(0)
    d.qpos[7:] += 0.1 * rng.standard_normal(m.nv - 6)
    d.qpos[3:7] = [0.98, 0.05, 0.1, -0.05]
    d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
    v = rng.standard_normal(m.nv)
    mujoco.mj_forward(m, d)
    dx = jax.jit(mjx.fwd_position)(mjx_model, mjx.put_data(m, d, impl="jax"))
    vp = jax.jit(lambda dx, v: dynamics.velocity_products(mjx_model, dx, idx, v))(
        dx, jnp.asarray(v)
    )
    d.qvel[:] = v
    mujoco.mj_forward(m, d)
    ref = _jdot_v_reference(m, d, idx, v)
    assert np.abs(ref).max() > 1.0  # a real velocity product, not zeros
    np.testing.assert_allclose(vp.jdot_v, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    gravity = m.opt.gravity.copy()
    try:
        m.opt.gravity[:] = 0.0
        coriolis = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, coriolis)
    finally:
        m.opt.gravity[:] = gravity
    np.testing.assert_allclose(vp.coriolis, coriolis, rtol=0, atol=1e-10 * np.abs(coriolis).max())


def _ldot_cmd_reference(m, idx, qpos, xdot, xddot) -> np.ndarray:
    """``d/dt (A(q) qvel_cmd)`` (N m) along the commanded motion of the task velocities
    ``xdot`` and accelerations ``xddot`` at ``qpos``, from MuJoCo's C functions alone."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    jx = dynamics.task_jacobian_mj(m, d, idx)
    v = np.linalg.solve(jx, xdot)
    d.qvel[:] = v
    mujoco.mj_forward(m, d)
    a = np.linalg.solve(jx, xddot - _jdot_v_reference(m, d, idx, v))

    def cam(h):
        dd = mujoco.MjData(m)
        dd.qpos[:] = qpos
        mujoco.mj_integratePos(m, dd.qpos, v, h)
        mujoco.mj_forward(m, dd)
        mat = np.zeros((3, m.nv))
        mujoco.mj_angmomMat(m, dd, mat, 1)  # the pelvis' subtree: the whole robot
        return mat @ (v + h * a)

    return (cam(EPS) - cam(-EPS)) / (2 * EPS)


@pytest.mark.parametrize("support", ["double", "single_right"])
def test_hip_torque_is_the_commanded_cam_rate(toro_model, model_idx, cam_push_record, support):
    """Eq. (21): tau_hip = ldot_cmd, with the feedforward of eq. (20) complete."""
    sim, rec = cam_push_record(support)
    task = np.array(sim.layout.task)
    dt = float(sim.mx.opt.timestep)
    xd = np.asarray(rec.xdot_opt)
    rate = np.linalg.norm(np.diff(xd, axis=0), axis=1) / dt
    moving = np.flatnonzero(np.linalg.norm(np.asarray(rec.tau_hip), axis=1)[1:] > LDOT_MIN) + 1
    assert len(moving) > 50, len(moving)  # the hip strategy ran
    # spread over the moving ticks, and the ticks of fastest commanded acceleration
    ticks = np.unique(
        np.r_[moving[:: max(1, len(moving) // 12)], moving[np.argmax(rate[moving - 1])]]
    )
    errs = []
    for k in ticks:
        xdot = np.zeros(sim.idx.nv)
        xddot = np.zeros(sim.idx.nv)
        xdot[task] = xd[k]
        xddot[task] = (xd[k] - xd[k - 1]) / dt
        ref = _ldot_cmd_reference(toro_model, model_idx, rec.qpos[k], xdot, xddot)
        got = np.asarray(rec.tau_hip[k])
        errs.append(np.linalg.norm(got - ref) / np.linalg.norm(ref))
    print(f"{support}: {len(ticks)} ticks, max |tau_hip - ldot_cmd| / |ldot_cmd| = {max(errs):.2e}")
    assert max(errs) <= EQ21_RTOL
