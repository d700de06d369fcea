"""The QP solver on the project's own wrench-distribution problems, sampled from simulation.

A pushed closed-loop rollout (double support, 20 N s from behind, the CoP reaches the sole edge)
is recorded; at 40 of its ticks the wrench QP is rebuilt from the recorded state and desired CoM
wrench and compared with qpsolvers' quadprog and daqp, both as solved afresh with the default
settings and as solved inside the loop (warm-started, the controller's budget).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from test_qp import assert_matches_reference

from cam_push import dynamics, rollout, wbc

N_SAMPLES = 40


@pytest.fixture(scope="module")
def sampled_problems(toro_model):
    sim = rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=2.0, record=True))
    p = rollout.default_params(sim)
    p = p._replace(push=p.push._replace(impulse_Ns=jnp.asarray(20.0), start_s=jnp.asarray(0.5)))
    res = rollout.to_numpy(jax.jit(sim.rollout)(p))
    assert bool(res.metrics.recovered)
    rec = res.record
    # half the samples during and right after the push, where constraints are active
    steps = np.unique(
        np.r_[np.linspace(0, 1999, N_SAMPLES // 2), np.linspace(500, 900, N_SAMPLES // 2)]
    ).astype(int)
    datas = []
    for k in steps:
        d = mujoco.MjData(toro_model)
        d.qpos[:], d.qvel[:] = rec.qpos[k], rec.qvel[k]
        datas.append(mjx.put_data(toro_model, d, impl="jax"))
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *datas)
    bal = p.balancer

    @jax.jit
    @jax.vmap
    def problem(dx, w_des):
        dx = mjx.fwd_position(sim.mx, dx)
        frame = dynamics.centroidal_frame(sim.mx, dx, sim.idx)
        pd = dynamics.paper_dynamics(frame, dynamics.inertia_matrix(sim.mx, dx), sim.idx)
        return wbc.wrench_problem(bal, frame, pd, w_des, (True, True))

    # writable copies: quadprog rejects the read-only buffers of device arrays
    prob = jax.tree.map(np.array, problem(batch, jnp.asarray(rec.w_des[steps])))
    x_loop = rec.wrench[steps] / prob.scale
    return prob, x_loop, rec, steps


def test_fresh_solves_match_quadprog_and_daqp(sampled_problems):
    prob, _, _, _ = sampled_problems
    errs = assert_matches_reference(prob.P, prob.q, prob.A, prob.l, prob.u, tol=1e-4)
    assert max(float(np.max(e)) for e in errs.values()) < 1e-4


def test_in_loop_solutions_match_quadprog(sampled_problems):
    """The controller's warm-started solves (eps 1e-5, at most 200 iterations) are as accurate
    (measured: 2.4e-11 relative)."""
    prob, x_loop, rec, steps = sampled_problems
    assert np.all(rec.qp_status[steps] == 0)
    errs = assert_matches_reference(
        prob.P, prob.q, prob.A, prob.l, prob.u, x=x_loop, tol=1e-6, references=("quadprog",)
    )
    assert float(np.max(errs["quadprog"])) < 1e-6  # measured 2.4e-11 (polish)


def test_samples_include_active_cop_constraints(sampled_problems):
    """The sample is not trivial: some ticks have a CoP row at its bound."""
    prob, x_loop, _, _ = sampled_problems
    ax = np.einsum("bmn,bn->bm", prob.A, x_loop)
    active = np.isclose(ax, prob.u, atol=1e-3)[:, 5:9]  # CoP rows of the right sole
    assert active.any()
