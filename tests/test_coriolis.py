"""How large are the velocity-product (Coriolis/centrifugal) torques the balancer leaves out?

``cam_push.control.wbc`` omits the Coriolis feedforward ``C nu_cmd`` of eqs. (8), (9), (20) (it
vanishes in balancing, ``nu_cmd = 0``) and the feedback never compensates ``C(q, qdot) qdot``
either; its docs call the velocity-product terms negligible in balancing. This measures them along a
real closed loop: a 20 N s push from behind (0.1 s at t = 1 s) in double support, 3 s, plain
balancer. At every 10th recorded step MuJoCo's C API gives the bias force at the recorded state; its
velocity part ``c(q, qdot) = qfrc_bias(q, qdot) - qfrc_bias(q, 0)`` on the 27 joint rows is compared
with the gravity torques ``g(q) = qfrc_bias(q, 0)`` on the same rows.

Measured (float64, CPU): max |c_joints| = 0.146 N m (t = 1.08 s, left knee), max |g_joints| =
12.9 N m, ratio 1.13 %. The bound below is about 2.7x that.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cam_push.sim import metrics, rollout

IMPULSE_NS = 20.0
EVERY = 10
RATIO_BOUND = 0.03  # measured 0.0113
C_MAX_BOUND_NM = 0.4  # measured 0.146 N m


@pytest.fixture(scope="module")
def bias_terms(toro_model):
    sim = rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=3.0, record=True))
    params = rollout.default_params(sim)
    params = params._replace(push=params.push._replace(impulse_Ns=jnp.asarray(IMPULSE_NS)))
    res = rollout.to_numpy(jax.jit(sim.rollout)(params))
    m = toro_model
    d = mujoco.MjData(m)
    joints = np.arange(6, m.nv)
    c, g = [], []
    for qpos, qvel in zip(res.record.qpos[::EVERY], res.record.qvel[::EVERY], strict=True):
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_forward(m, d)
        full = d.qfrc_bias[joints].copy()
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        grav = d.qfrc_bias[joints].copy()
        c.append(full - grav)
        g.append(grav)
    return res, np.array(c), np.array(g)


def test_rollout_is_a_real_push(bias_terms, toro_model):
    """The measurement is taken on a recovered push that did move the robot."""
    res, c, _ = bias_terms
    res_dt = toro_model.opt.timestep
    assert c.shape == (300, 27)
    assert bool(res.metrics.recovered) and res.metrics.status == metrics.STATUS_RECOVERED
    # a half-sine force from behind (+x) whose time integral is the impulse
    f = res.record.push_force
    assert np.abs(f[:, 1:]).max() < 1e-9 and f[:, 0].min() >= 0.0
    assert f[:, 0].sum() * float(res_dt) == pytest.approx(IMPULSE_NS, rel=1e-3)
    com_x = res.record.com[:, 0]
    assert com_x.max() - com_x[0] > 5e-3
    # joints actually moved (velocity products need velocities)
    assert np.abs(res.record.qvel[:, 6:]).max() > 0.3


def test_velocity_product_torques_small_against_gravity(bias_terms):
    _, c, g = bias_terms
    c_max = np.abs(c).max()
    g_max = np.abs(g).max()
    ratio = c_max / g_max
    print(f"max |c_joints| = {c_max:.4f} N m, max |g_joints| = {g_max:.3f} N m, ratio {ratio:.4f}")
    assert g_max > 1.0  # gravity torques are not degenerate
    assert ratio < RATIO_BOUND, ratio
    assert c_max < C_MAX_BOUND_NM, c_max
