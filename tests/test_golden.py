"""Golden numbers: the QP solvers' solutions, a short closed-loop rollout's summary and a tiny
stability map's boundary, pinned (float64, CPU) so that a change of the code's structure can be
checked to leave every result where it was.

The stored values (``tests/golden/qp.npz``, ``tests/golden/closed_loop.json``) were computed by
this file's ``compute_*`` functions; ``python tests/test_golden.py`` writes them again (only
for an intended change of the numbers, said so in its commit).

What is compared, and how tightly:

* QPs (``solve_qp`` under ``vmap`` with several settings, ``solve_qp_batch``, ``solve_box_qp``,
  warm starts, skipped problems, forward-mode tangents): statuses exactly; ``x``, ``y``, ``z``
  of solved problems to ``QP_RTOL`` relative to ``1 + |value|_inf`` of the problem; iteration
  counts to one termination check (``EXIT_SLACK``), and ``x`` of unsolved problems (the last
  iterate of an infeasible one) only where the count is the same: two compilations of one
  solve may round differently, which can move an exit by one check (tests/test_qp.py's
  ``assert_same_solve``). On the machine that wrote the file the results are bit-identical.
* The rollout: verdict and status exactly, every number of the summary to tests/tolerances.py's
  bounds for a rollout the robot stays upright in.
* The map: each direction's status and bracket exactly.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_problems, bucket_problems, infeasible_batch, random_qp_batch
from tolerances import UPRIGHT_ATOL, UPRIGHT_RTOL

from cam_push import qp

GOLDEN = Path(__file__).resolve().parent / "golden"
QP_FILE = GOLDEN / "qp.npz"
LOOP_FILE = GOLDEN / "closed_loop.json"

QP_RTOL = 1e-9
# one ADMM termination check (QPSettings' default check_interval)
EXIT_SLACK = 25
FIELDS = ("x", "y", "z", "status", "iterations", "primal_residual", "dual_residual")

# The problems: 24 feasible QPs of test_qp.py's first bucket (n 6..12 padded to 12 x 24) and 4
# primal- and 4 dual-infeasible ones; the benchmark's 12 x 24 problems for solve_qp_batch's
# default path; 16 box QPs.
N_FEASIBLE = 24


def _mixed():
    probs, _ = bucket_problems(1, N_FEASIBLE, 12, 24, 6)
    prim, dual = infeasible_batch(11, 4)
    return tuple(np.concatenate(v) for v in zip(probs, prim, dual, strict=True))


# vmap(solve_qp) settings: the ADMM's three linear solves, a loose ADMM tolerance with the
# polish's active-set corrections, the ADMM without a polish, the interior-point method in both
# forms and phases.
SOLVE_QP_SETTINGS = {
    "admm": qp.QPSettings(),
    "admm_refined_loose_corrected": qp.QPSettings(
        tolerances=qp.Tolerances(eps_abs=1e-3, eps_rel=1e-3),
        admm=qp.ADMMSettings(linear_solver="inverse_refined"),
        polish=qp.PolishSettings(active_set_iter=8),
    ),
    "admm_cholesky_no_polish": qp.QPSettings(
        admm=qp.ADMMSettings(linear_solver="cholesky"), polish=qp.PolishSettings(enabled=False)
    ),
    "ipm": qp.QPSettings(method="ipm", polish=qp.PolishSettings(active_set_iter=4)),
    "ipm_primal_one_phase": qp.QPSettings(
        method="ipm", ipm=qp.IPMSettings(form="primal", polish_after=None)
    ),
}
IPM4 = SOLVE_QP_SETTINGS["ipm"]


def _fields(sol) -> dict[str, np.ndarray]:
    return {f: np.asarray(getattr(sol, f)) for f in FIELDS}


def compute_qp() -> dict[str, np.ndarray]:
    """Every QP case's solution fields, keyed ``case/field``."""
    out = {}

    def put(case, sol):
        for f, v in _fields(sol).items():
            out[f"{case}/{f}"] = v

    mixed = _mixed()
    for case, st in SOLVE_QP_SETTINGS.items():
        put(case, jax.jit(jax.vmap(lambda *a, st=st: qp.solve_qp(*a, settings=st)))(*mixed))

    # warm start from the ADMM solution after a change of q, every third problem skipped
    P, q, A, l, u = mixed
    x0, y0, z0 = (jnp.asarray(out[f"admm/{f}"]) for f in ("x", "y", "z"))
    init = qp.QPSolution(x0, y0, z0, None, None, None, None, None)
    q2 = q + 1e-2 * np.random.default_rng(31).standard_normal(q.shape)
    active = np.arange(len(q)) % 3 != 0
    warm = jax.jit(
        jax.vmap(lambda P, q, A, l, u, i, a: qp.solve_qp(P, q, A, l, u, init=i, active=a))
    )
    put("admm_warm_skipped", warm(P, q2, A, l, u, init, active))

    # solve_qp_batch: short first pass, several correction and tail trips (test_qp_batch.py's
    # configuration), and the default path on the benchmark's problems
    short = qp.BatchSettings(ipm_steps=3, tail_size=5, correction_size=6)
    batch = jax.jit(lambda *a: qp.solve_qp_batch(*a, settings=IPM4, batch=short))
    put("batch_short_first_pass", batch(*mixed))
    bench = random_qp_batch(1012, 64, 12, 24)
    put("batch_default", jax.jit(lambda *a: qp.solve_qp_batch(*a, settings=IPM4))(*bench))
    admm_first = qp.BatchSettings(admm_iter=25, tail_size=4)
    batch_admm = jax.jit(lambda *a: qp.solve_qp_batch(*a, batch=admm_first))
    put("batch_admm", batch_admm(*mixed[:5]))

    # box QPs: ADMM, the active-set steps first, warm-started with skipped problems
    box = tuple(v[:16] for v in box_problems())
    put("box", jax.jit(jax.vmap(qp.solve_box_qp))(*box))
    as8_settings = qp.QPSettings(box=qp.BoxSettings(active_set_iter=8))
    as8 = jax.jit(jax.vmap(lambda *a: qp.solve_box_qp(*a, settings=as8_settings)))(*box)
    put("box_active_set", as8)
    Pb, qb, lb, ub = box
    qb2 = qb + 0.05 * np.random.default_rng(23).standard_normal(qb.shape)
    bactive = np.arange(len(qb)) % 4 != 0
    as2 = qp.QPSettings(box=qp.BoxSettings(active_set_iter=2))

    def box_warm(P, q, lb, ub, i, a):
        return qp.solve_box_qp(P, q, lb, ub, init=i, active=a, settings=as2)

    put("box_warm_skipped", jax.jit(jax.vmap(box_warm))(Pb, qb2, lb, ub, as8, bactive))

    # forward-mode tangents (implicit differentiation at the final active set)
    rng = np.random.default_rng(4)
    feas = tuple(v[:8] for v in mixed)
    dirs = tuple(rng.standard_normal(v.shape) for v in feas)
    dirs = (
        dirs[0] + np.swapaxes(dirs[0], -1, -2),
        dirs[1],
        dirs[2],
        np.where(np.isfinite(feas[3]), dirs[3], 0.0),
        np.where(np.isfinite(feas[4]), dirs[4], 0.0),
    )
    dirs = (*dirs[:4], np.where(feas[3] == feas[4], dirs[3], dirs[4]))  # equalities stay

    def xy(*a):
        s = qp.solve_qp(*a)
        return s.x, s.y

    _, (tx, ty) = jax.jit(lambda p, d: jax.jvp(jax.vmap(xy), p, d))(feas, dirs)
    out["jvp/x"], out["jvp/y"] = np.asarray(tx), np.asarray(ty)
    dPb = rng.standard_normal(Pb.shape)
    bdirs = (
        dPb + np.swapaxes(dPb, -1, -2),
        rng.standard_normal(qb.shape),
        np.where(np.isfinite(lb), rng.standard_normal(lb.shape), 0.0),
        np.where(np.isfinite(ub), rng.standard_normal(ub.shape), 0.0),
    )

    def bxy(*a):
        s = qp.solve_box_qp(*a)
        return s.x, s.y

    _, (bx, by) = jax.jit(lambda p, d: jax.jvp(jax.vmap(bxy), p, d))(box, bdirs)
    out["box_jvp/x"], out["box_jvp/y"] = np.asarray(bx), np.asarray(by)
    return out


# The closed loop: a pushed CAM-on rollout of 0.3 s (double support, 30 N s from the front at
# 0.1 s for 0.1 s) and a map of 2 directions, 0 .. 60 N s at 5 N s, 0.3 s rollouts in batches
# of 8 (the shapes of tests/test_bench.py's tiny map), CAM off.
ROLLOUT = {
    "name": "golden",
    "support": "double",
    "horizon_s": 0.3,
    "push": {"start_s": 0.1, "impulse_Ns": 30.0, "direction_deg": 180.0, "duration_s": 0.1},
    "controller": {"cam_enabled": True},
}
REGION = {
    "name": "golden",
    "horizon_s": 0.3,
    "resolution_Ns": 5.0,
    "batch_size": 8,
    "push": {
        "start_s": 0.1,
        "duration_s": 0.1,
        "impulse_Ns": {"min": 0.0, "max": 60.0},
        "direction_deg": [0, 180],
    },
    "controller": {"cam_enabled": False},
}
SUMMARY_VERDICT = ("recovered", "status_code")


def compute_rollout() -> dict:
    """The verdict, margin, slacks and peaks of ``ROLLOUT`` (those of ``cam-push simulate``'s
    summary.json)."""
    from cam_push.sim import metrics, rollout
    from cam_push.studies import config, simulate

    cfg = config.load_config(ROLLOUT)
    sim = rollout.make_simulator(simulate.rollout_config(cfg, record=False))
    res = jax.jit(sim.rollout)(simulate.rollout_params(sim, cfg))
    m = jax.tree.map(np.asarray, res.metrics)
    peaks = jax.tree.map(np.asarray, res.summary)
    return {
        "recovered": bool(m.recovered),
        "status_code": int(m.status),
        "margin": float(m.margin),
        "capture_slack": float(m.capture),
        "torque_reserve": float(m.torque_reserve),
        "fall_time_s": float(m.fall_time_s) if np.isfinite(m.fall_time_s) else None,
        **{f"slack_{k}": float(s) for k, s in zip(metrics.SLACK_NAMES, m.slacks, strict=True)},
        **{f"cam_peak_{a}_Nms": float(peaks.cam_peak[k]) for k, a in enumerate("xyz")},
        "hip_torque_peak_Nm": float(peaks.hip_torque_peak),
        "cop_margin_min_m": float(peaks.cop_margin_min),
        "joint_limit_usage_max": float(peaks.joint_limit_usage_max),
        "joint_speed_usage_max": float(peaks.joint_speed_usage_max),
        "opt_joint_usage_max": float(peaks.opt_joint_usage_max),
        "opt_speed_usage_max": float(peaks.opt_speed_usage_max),
    }


def compute_region() -> list[dict]:
    """Each direction's status and bracket of the ``REGION`` map."""
    from cam_push.studies import region

    df = region.run_region(region.load_region_config(REGION), log=lambda *_: None)
    keys = ("direction_deg", "status", "max_impulse_Ns", "upper_bracket_Ns")
    return [{k: row[k] for k in keys} for row in df.to_dict("records")]


def compute_closed_loop() -> dict:
    return {"rollout": compute_rollout(), "region": compute_region()}


def _write() -> None:
    GOLDEN.mkdir(exist_ok=True)
    np.savez_compressed(QP_FILE, **compute_qp())
    LOOP_FILE.write_text(json.dumps(compute_closed_loop(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {QP_FILE} and {LOOP_FILE}")


# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def qp_golden():
    return dict(np.load(QP_FILE)), compute_qp()


def _cases(d: dict) -> list[str]:
    return sorted({k.split("/")[0] for k in d})


def test_qp_cases_are_the_stored_ones(qp_golden):
    ref, new = qp_golden
    assert sorted(ref) == sorted(new)
    assert _cases(ref) == sorted([*SOLUTION_CASES, "jvp", "box_jvp"])


SOLUTION_CASES = (
    *SOLVE_QP_SETTINGS,
    "admm_warm_skipped",
    "batch_short_first_pass",
    "batch_default",
    "batch_admm",
    "box",
    "box_active_set",
    "box_warm_skipped",
)


@pytest.mark.parametrize("case", SOLUTION_CASES)
def test_qp_solutions_are_the_golden_ones(qp_golden, case):
    ref, new = qp_golden
    r = {f: ref[f"{case}/{f}"] for f in FIELDS}
    n = {f: new[f"{case}/{f}"] for f in FIELDS}
    np.testing.assert_array_equal(n["status"], r["status"], err_msg=f"{case} status")
    it_diff = np.abs(n["iterations"] - r["iterations"])
    assert np.all(it_diff <= EXIT_SLACK), (case, it_diff)
    solved = r["status"] == qp.SOLVED
    for f in ("x", "y", "z"):
        size = 1.0 + np.abs(r[f]).max(axis=-1, keepdims=True)
        err = np.abs(n[f] - r[f]) / size
        # an unsolved problem's last iterate: its x where the count is the same (its y grows
        # without bound on an infeasible problem)
        check = solved if f != "x" else solved | (it_diff == 0)
        bad = check[:, None] & (err > QP_RTOL)
        assert not np.any(bad), (case, f, float(err[check].max(initial=0.0)))
    assert solved.any()


@pytest.mark.parametrize("case", ["jvp", "box_jvp"])
def test_qp_tangents_are_the_golden_ones(qp_golden, case):
    ref, new = qp_golden
    for f in ("x", "y"):
        r, n = ref[f"{case}/{f}"], new[f"{case}/{f}"]
        size = 1.0 + np.abs(r).max(axis=-1, keepdims=True)
        assert np.all(np.abs(n - r) / size <= QP_RTOL), (case, f)


@pytest.fixture(scope="module")
def loop_golden():
    return json.loads(LOOP_FILE.read_text())


def test_rollout_summary_is_the_golden_one(loop_golden):
    ref, new = loop_golden["rollout"], compute_rollout()
    assert sorted(ref) == sorted(new)
    for k in SUMMARY_VERDICT:
        assert new[k] == ref[k], k
    assert new["recovered"], "the rollout stays upright: the tolerances below hold"
    for k, v in ref.items():
        if k in SUMMARY_VERDICT or v is None:
            assert new[k] == v, k
            continue
        np.testing.assert_allclose(new[k], v, rtol=UPRIGHT_RTOL, atol=UPRIGHT_ATOL, err_msg=k)


def test_region_boundary_is_the_golden_one(loop_golden):
    assert compute_region() == loop_golden["region"]


if __name__ == "__main__":
    jax.config.update("jax_platforms", "cpu")
    jax.config.update("jax_enable_x64", True)
    sys.exit(_write())
