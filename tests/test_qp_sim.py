"""The QP solver on the project's own wrench-distribution and motion-optimization problems,
sampled from simulation.

A pushed closed-loop rollout (double support, 20 N s from behind, the CoP reaches the sole edge)
is recorded; at 40 of its ticks the wrench QP is rebuilt from the recorded state and desired CoM
wrench and compared with qpsolvers' quadprog and daqp, both as solved afresh with the default
settings and as solved inside the loop (warm-started, the controller's budget). Likewise the
motion optimization's box QP (13)-(17) along a pushed CAM rollout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from helpers import assert_matches_reference
from mujoco import mjx

from cam_push import dynamics
from cam_push.control import wbc
from cam_push.sim import rollout

N_SAMPLES = 40


def _recorded_states(toro_model, rec, steps) -> mjx.Data:
    """The recorded (qpos, qvel) of ``steps`` as a batch of MJX data (positions not computed)."""
    datas = []
    for k in steps:
        d = mujoco.MjData(toro_model)
        d.qpos[:], d.qvel[:] = rec.qpos[k], rec.qvel[k]
        datas.append(mjx.put_data(toro_model, d, impl="jax"))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *datas)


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
    batch = _recorded_states(toro_model, rec, steps)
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


def test_float32_refined_inverse_converges_where_the_inverse_stalls(sampled_problems):
    """float32, cold starts, the controller's tolerance: the explicit inverse's residual error
    (cond(K) eps, cond ~2e6) stalls the ADMM, which runs far past its converged count; one
    refinement step converges like the Cholesky solves (measured on these 40 samples: 75
    iterations each on every one, against a mean of 450 for the inverse, which hits the
    budget of 1000 on some)."""
    from cam_push import qp

    prob, x_loop, _, _ = sampled_problems
    args = [jnp.asarray(a, jnp.float32) for a in (prob.P, prob.q, prob.A, prob.l, prob.u)]
    iters = {}
    for ls in qp.LINEAR_SOLVERS:
        s = qp.QPSettings(
            tolerances=qp.Tolerances(eps_abs=1e-5, eps_rel=1e-5),
            admm=qp.ADMMSettings(max_iter=1000, linear_solver=ls),
        )
        sol = jax.jit(jax.vmap(lambda *a, s=s: qp.solve_qp(*a, settings=s)))(*args)
        assert np.all(np.asarray(sol.status) == qp.SOLVED), ls  # the polish saves the inverse
        iters[ls] = np.asarray(sol.iterations)
        err = np.abs(np.asarray(sol.x) - x_loop).max(axis=1) / (1 + np.abs(x_loop).max(axis=1))
        assert err.max() < 3e-2, ls  # float32 on cond 2e6 (measured 1.2e-2 for each solver)
    print({ls: (float(np.mean(it)), int(np.max(it))) for ls, it in iters.items()})
    assert iters["inverse_refined"].max() <= iters["cholesky"].max() + 25
    assert np.mean(iters["inverse"]) > 4 * np.mean(iters["inverse_refined"])


def test_samples_include_active_cop_constraints(sampled_problems):
    """The sample is not trivial: some ticks have a CoP row at its bound."""
    prob, x_loop, _, _ = sampled_problems
    ax = np.einsum("bmn,bn->bm", prob.A, x_loop)
    active = np.isclose(ax, prob.u, atol=1e-3)[:, 5:9]  # CoP rows of the right sole
    assert active.any()


# ---------------------------------------------------------------------------------------------
# The motion optimization's box QP (13)-(17), sampled from a CAM rollout


@pytest.fixture(scope="module")
def sampled_motion_problems(toro_model):
    """A pushed CAM rollout (30 N s from the front: the y-axis reference runs phases 1-3, some
    velocity bounds become active, at 308 of its ticks); the box
    QP of every sampled tick is rebuilt from the recorded state (A_a), the weights and the
    recorded q and bounds."""
    from cam_push.control import motion_opt

    sim = rollout.make_simulator(
        rollout.RolloutConfig("double", horizon_s=1.5, cam_enabled=True, record=True)
    )
    p = rollout.default_params(sim)
    push = p.push._replace(
        impulse_Ns=jnp.asarray(30.0), direction_deg=jnp.asarray(180.0), start_s=jnp.asarray(0.3)
    )
    res = rollout.to_numpy(jax.jit(sim.rollout)(p._replace(push=push)))
    rec = res.record
    active = np.flatnonzero((rec.phase != 0).any(axis=1))
    assert len(active) > 100  # the hip strategy ran
    steps = np.unique(np.r_[active[:: max(1, len(active) // 30)], [0, 200]]).astype(int)
    batch = _recorded_states(toro_model, rec, steps)
    task = np.array(sim.layout.task)
    w = motion_opt.default_params(sim.layout)

    @jax.jit
    @jax.vmap
    def hessian(dx):
        dx = mjx.fwd_position(sim.mx, dx)
        frame = dynamics.centroidal_frame(sim.mx, dx, sim.idx)
        pd = dynamics.paper_dynamics(frame, dynamics.inertia_matrix(sim.mx, dx), sim.idx)
        a_a = pd.a_bar[:, task]
        return a_a.T @ (w.ql[:, None] * a_a) + jnp.diag(w.qp)

    P = np.array(hessian(batch))
    q, lo, hi = (np.array(a[steps]) for a in (rec.motion_q, rec.xdot_lo, rec.xdot_hi))
    return P, q, lo, hi, np.array(rec.xdot_opt[steps])


def test_motion_qps_from_simulation_match_quadprog(sampled_motion_problems):
    """Fresh solves (``solve_box_qp``, default settings) and the controller's warm-started
    in-loop solutions match quadprog on the box QPs the CAM rollout posed."""
    from cam_push import qp

    P, q, lo, hi, x_loop = sampled_motion_problems
    n = q.shape[1]
    eye = np.broadcast_to(np.eye(n), (len(q), n, n))
    sol = jax.jit(jax.vmap(qp.solve_box_qp))(P, q, lo, hi)
    assert np.all(np.asarray(sol.status) == 0)
    errs = assert_matches_reference(P, q, eye, lo, hi, x=np.asarray(sol.x), tol=1e-6)
    assert max(float(np.max(e)) for e in errs.values()) < 1e-6
    errs = assert_matches_reference(P, q, eye, lo, hi, x=x_loop, tol=1e-4, references=("quadprog",))
    # the sample is not trivial: some ticks have velocity bounds active
    at_bound = np.isclose(x_loop, lo, atol=1e-9) | np.isclose(x_loop, hi, atol=1e-9)
    assert at_bound.any()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_batch_solves_match_quadprog(sampled_problems, dtype):
    """solve_qp_batch (method "ipm": the primal-form first pass, the correction stage, the
    tail) on the sampled wrench QPs, as cold solves: every one solved, float64 within 1e-6 of
    quadprog, float32 within the float32 bound on these cond ~2e6 problems (see the test
    above)."""
    from cam_push import qp

    prob, _, _, _ = sampled_problems
    args = [np.asarray(a, dtype) for a in (prob.P, prob.q, prob.A, prob.l, prob.u)]
    s = qp.QPSettings(method="ipm", polish=qp.PolishSettings(active_set_iter=4))
    b = qp.BatchSettings(correction_size=8)
    sol = jax.jit(lambda *a: qp.solve_qp_batch(*a, settings=s, batch=b))(*args)
    assert np.all(np.asarray(sol.status) == qp.SOLVED)
    x = np.asarray(sol.x, np.float64)
    tol = 1e-6 if dtype == np.float64 else 3e-2  # measured 2.5e-11 / 1.1e-2
    errs = assert_matches_reference(
        prob.P, prob.q, prob.A, prob.l, prob.u, x=x, tol=tol, references=("quadprog",)
    )
    print(dtype.__name__, "max error vs quadprog", float(np.max(errs["quadprog"])))
