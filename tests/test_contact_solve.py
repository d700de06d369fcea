"""The constraint solve with implicit tangents (cam_push.sim.contact_solve), float64: its primal is
``mjx.solve``'s bit for bit; its tangents match central differences of a converged solve and
``mjx.solve``'s own (unrolled) tangents, one at a time and under ``vmap``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src.types import ConeType

from cam_push.sim import contact_solve, rollout


@pytest.fixture(scope="module")
def case():
    sim = rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=0.1))
    mx = sim.mx
    rng = np.random.default_rng(0)
    # A standing state with random torques and velocities: both soles in contact (some of the
    # pyramid rows active, some not), so the active set is a proper subset.
    ctrl = jnp.asarray(rng.normal(size=mx.nu) * 20.0)
    qvel = jnp.asarray(rng.normal(size=mx.nv) * 0.05)
    # Two tangents of (ctrl, qvel): torques only, velocities only.
    t_ctrl = jnp.stack([jnp.asarray(rng.normal(size=mx.nu)), jnp.zeros(mx.nu)])
    t_qvel = jnp.stack([jnp.zeros(mx.nv), jnp.asarray(rng.normal(size=mx.nv))])

    def solved(m, c, v, tangents):
        d = sim.dx0.replace(ctrl=c, qvel=v)
        d = mjx.fwd_position(m, d)
        d = mjx.fwd_acceleration(m, mjx.fwd_actuation(m, mjx.fwd_velocity(m, d)))
        d = contact_solve.solve(m, d, tangents)
        return d.qacc, d.qfrc_constraint, d._impl.efc_force

    def tangents_of(mode):
        def one(tc, tv):
            return jax.jvp(lambda c, v: solved(mx, c, v, mode), (ctrl, qvel), (tc, tv))[1]

        return jax.jit(jax.vmap(one))(t_ctrl, t_qvel)

    # The reference: the same solve run to convergence (MJX's default budget is 4 Newton
    # iterations), differenced centrally.
    conv = mx.replace(opt=mx.opt.replace(iterations=200, tolerance=1e-15, ls_iterations=50))
    f_conv = jax.jit(jax.vmap(lambda c, v: solved(conv, c, v, "unrolled")))
    h = 1e-6
    plus = f_conv(ctrl + h * t_ctrl, qvel + h * t_qvel)
    minus = f_conv(ctrl - h * t_ctrl, qvel - h * t_qvel)
    fd = [(p - m) / (2 * h) for p, m in zip(plus, minus, strict=True)]
    primal = jax.jit(lambda c, v: (solved(mx, c, v, "implicit"), solved(mx, c, v, "unrolled")))
    return {
        "mx": mx,
        "primal": primal(ctrl, qvel),
        "converged": f_conv(ctrl[None], qvel[None]),
        "implicit": tangents_of("implicit"),
        "unrolled": tangents_of("unrolled"),
        "fd": fd,
    }


def test_the_primal_is_mjx_solve_bit_for_bit(case):
    # Bits, legitimately: one compiled program computes both, and the custom_jvp's primal is
    # mjx.solve itself on the same inputs (the same computation, not another compilation).
    implicit, unrolled = case["primal"]
    for a, b in zip(implicit, unrolled, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    qacc, _, force = implicit
    # the case has a proper active set and a converged 4-iteration solve
    n_active = int(np.sum(np.asarray(force) != 0))
    assert 0 < n_active < force.shape[0]
    np.testing.assert_allclose(qacc, case["converged"][0][0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", ["implicit", "unrolled"])
def test_tangents_match_central_differences(case, mode):
    """qacc, qfrc_constraint, efc_force: each tangent within 1e-6 of the FD's largest entry."""
    for got, fd in zip(case[mode], case["fd"], strict=True):
        got, fd = np.asarray(got), np.asarray(fd)
        scale = np.max(np.abs(fd), axis=1, keepdims=True)
        assert np.all(scale > 0)
        assert np.all(np.abs(got - fd) <= 1e-6 * scale), np.max(np.abs(got - fd) / scale)


def test_implicit_tangents_equal_the_unrolled_ones_of_a_converged_solve(case):
    for a, b in zip(case["implicit"], case["unrolled"], strict=True):
        a, b = np.asarray(a), np.asarray(b)
        scale = np.max(np.abs(b), axis=1, keepdims=True)
        assert np.all(np.abs(a - b) <= 1e-8 * scale), np.max(np.abs(a - b) / scale)


def test_supported_models_and_bad_mode(case):
    mx = case["mx"]
    assert contact_solve.supported(mx)  # TORO: pyramidal cones, no friction loss, dense M
    assert not contact_solve.supported(mx.replace(opt=mx.opt.replace(cone=ConeType.ELLIPTIC)))
    with pytest.raises(ValueError, match="tangents"):
        contact_solve.solve(mx, None, "exact")
    with pytest.raises(ValueError, match="contact_tangents"):
        rollout.RolloutConfig(contact_tangents="exact")
