"""The benchmarks (benchmarks/*_bench.py) on tiny CPU problems, and the persistent compile
cache across process starts.

Shapes are shared with tests/test_region.py (0.3 s horizon, CAM off, batch 8), so the closed
loop compiles once for both files (and not at all with a warm persistent cache).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tolerances import UPRIGHT_ATOL, UPRIGHT_RTOL

from benchmarks import grad_bench, profile_bench, qp_bench, region_bench, rollout_bench
from benchmarks.region_bench import batch_arg
from cam_push._cache import cache_dir
from cam_push.studies import region
from cam_push.studies.config import ConfigError

# 0.3 s rollouts, push 0.1-0.2 s, 0 .. 60 N s at 5 N s: 2 directions x 4 impulses = batch 8.
TINY_REGION = ["--horizon", "0.3", "--resolution", "5", "--max-impulse", "60", "--batch", "8"]
REGION_KEYS = (
    "map_seconds",
    "compile_seconds",
    "rollouts",
    "rollouts_per_s",
    "directions",
    "resolution_Ns",
    "device",
    "dtype",
    "jax_version",
    "date",
)
# 0 .. 60 N s at 4 N s, 2 directions, batch 8 (the shapes above): the default plan takes 4
# impulses per case in 2 rounds (0, 20, 40, 60, then 4 N s steps inside the bracket), --rounds 1
# the 16 impulses 0, 4, .., 60 per case (32 rollouts in 4 calls of 8). The grids nest (and
# are exact in floats), so a monotone boundary gives both the same brackets.
GRID_REGION = [
    *("--directions", "2", "--horizon", "0.3", "--resolution", "4", "--max-impulse", "60"),
    *("--batch", "8"),
]
GRAD_KEYS = ("primal_s", "tangent_2_s", "ratio_2", "device", "batch", "steps", "dtype", "date")


def _same_boundary_within_one(a: list[dict], b: list[dict]) -> None:
    """Two maps' boundary rows from two compiled programs of the closed loop: the same
    directions and statuses, and each ``ok`` direction's brackets of the same width and equal
    or adjacent. The verdicts at the impulses next to the boundary are the two programs' own,
    and one of them within round-off of 0 flips and moves the search to the neighbouring
    bracket (test_region.py's ``_check_brackets_within_one``)."""
    assert [r["direction_deg"] for r in a] == [r["direction_deg"] for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert ra["status"] == rb["status"], (ra, rb)
        if ra["status"] != "ok":
            continue
        wa = ra["upper_bracket_Ns"] - ra["max_impulse_Ns"]
        wb = rb["upper_bracket_Ns"] - rb["max_impulse_Ns"]
        assert wa == pytest.approx(wb, rel=1e-12), (ra, rb)
        lo_a, hi_a, lo_b, hi_b = (
            r[k] for r in (ra, rb) for k in ("max_impulse_Ns", "upper_bracket_Ns")
        )
        assert (lo_a, hi_a) == (lo_b, hi_b) or hi_a == lo_b or hi_b == lo_a, (ra, rb)


# benchmarks/NAME_bench.py's main, by NAME
MAINS = {
    "qp": qp_bench.main,
    "rollout": rollout_bench.main,
    "region": region_bench.main,
    "grad": grad_bench.main,
    "profile": profile_bench.main,
}
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _bench(tmp_path: Path, name: str, *args: str) -> dict:
    out = tmp_path / f"{name}.json"
    assert MAINS[name]([*args, "--json", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def region_runs(tmp_path_factory):
    """The multisection on 2 directions (0, 180 deg) and the bisection on 8 (0, 45, .. deg):
    both with compiled batch 8."""
    tmp = tmp_path_factory.mktemp("bench_region")
    multi = _bench(tmp, "region", "--directions", "2", *TINY_REGION)
    bis = _bench(tmp, "region", "--directions", "8", "--search", "bisection", *TINY_REGION)
    return multi, bis


def test_bench_region_json(region_runs):
    multi, _ = region_runs
    for k in REGION_KEYS:
        assert k in multi, k
    assert (multi["directions"], multi["resolution_Ns"], multi["dtype"]) == (2, 5.0, "float64")
    # 60 / 3 = 20 N s after round 1, / 5 = 4 N s after round 2; the auto plan takes all 4
    # impulses per case that a batch of 8 allows (3 would need a third round)
    assert (multi["search"], multi["points_per_round"], multi["rounds"]) == ("multisection", 4, 2)
    assert multi["compiled_batch"] == 8 and multi["calls"] <= multi["rounds"]
    for k in ("map_seconds", "compile_seconds", "rollouts_per_s", "steps_per_s"):
        assert math.isfinite(multi[k]) and multi[k] > 0, k
    assert multi["rollouts"] <= multi["simulated_rollouts"] == multi["calls"] * 8
    assert sum(multi["process_compiles"][k] for k in ("cache_hits", "compiled")) > 0
    assert len(multi["boundary"]) == 2


def test_bench_region_multisection_equals_bisection(region_runs):
    """Same status and overlapping brackets of at most 5 N s for the shared directions."""
    multi, bis = region_runs
    assert (bis["search"], bis["rounds"], bis["compiled_batch"]) == ("bisection", 6, 8)
    by_dir = {b["direction_deg"]: b for b in bis["boundary"]}
    for m in multi["boundary"]:
        b = by_dir[m["direction_deg"]]
        assert m["status"] == b["status"]
        if m["status"] == "ok":
            for r in (m, b):
                assert r["upper_bracket_Ns"] - r["max_impulse_Ns"] <= 5.0 + 1e-9
            lo = max(m["max_impulse_Ns"], b["max_impulse_Ns"])
            assert lo < min(m["upper_bracket_Ns"], b["upper_bracket_Ns"])
    assert any(m["status"] == "ok" for m in multi["boundary"])


def test_bench_region_shared_prefix_same_boundary(region_runs, tmp_path):
    """The bench's ahead-of-time compile of the shared prefix and its continuation (threshold
    lowered so that the tiny map's 99 ticks before the push are shared): same plan, statuses
    and brackets as the whole rollouts, one prefix call."""
    multi, _ = region_runs
    assert multi["prefix_steps"] == 0  # 99 ticks < MIN_PREFIX_STEPS: not shared by default
    shared = _bench(
        tmp_path, "region", "--directions", "2", "--min-prefix-steps", "50", *TINY_REGION
    )
    # one prefix row: the map's one design serves both directions
    assert (shared["prefix_steps"], shared["prefix_calls"], shared["prefix_batch"]) == (99, 1, 1)
    # each round's wall time; round 1 holds the prefix call
    for r in (shared, multi):
        assert len(r["round_seconds"]) == r["rounds"] and min(r["round_seconds"]) > 0
        assert sum(r["round_seconds"]) <= r["map_seconds"]
    assert multi["prefix_seconds"] == 0.0
    assert 0 < shared["prefix_seconds"] < shared["round_seconds"][0]
    for k in ("rounds", "points_per_round", "compiled_batch", "calls"):
        assert shared[k] == multi[k], k
    # the prefix and its continuation are other programs than the whole rollouts
    _same_boundary_within_one(shared["boundary"], multi["boundary"])


def test_bench_region_one_round_equals_multi_round(tmp_path):
    """``--rounds 1`` (a grid search at the resolution, first failure along the grid) and the
    default multi-round search on the same tiny problem: the same brackets and statuses."""
    multi = _bench(tmp_path, "region", *GRID_REGION)
    one = _bench(tmp_path, "region", *GRID_REGION, "--rounds", "1")
    assert (multi["points_per_round"], multi["rounds"], multi["rounds_requested"]) == (4, 2, None)
    assert multi["compiled_batch"] == 8 and multi["calls"] <= 2
    assert (one["search"], one["points_per_round"], one["rounds"]) == ("multisection", 16, 1)
    assert (one["rounds_requested"], one["batch_requested"], one["compiled_batch"]) == (1, 8, 8)
    assert (one["rollouts"], one["calls"], one["simulated_rollouts"]) == (32, 4, 32)
    # one compiled rollout (batch 8) simulates both searches' impulses, the same floats (the
    # grids nest): the same compiled function on the same inputs, so the same brackets
    assert one["boundary"] == multi["boundary"]
    assert any(b["status"] == "ok" for b in one["boundary"]), one["boundary"]
    for b in one["boundary"]:
        if b["status"] == "ok":
            assert b["upper_bracket_Ns"] - b["max_impulse_Ns"] == 4.0


def test_bench_region_rounds_plan():
    """What ``--rounds`` and ``--batch auto`` plan (no rollout): the GPU map's one round is
    every 0.5 N s step of 0 .. 64 N s, 72 x 129 rollouts in one call."""
    assert batch_arg("auto") is None and batch_arg("0") is None and batch_arg("4096") == 4096
    plan = region.plan_search
    one = region.SearchPlan("multisection", 129, 1, 72 * 129)
    assert plan(72, (0.0, 64.0), 0.5, None, rounds=1) == one
    assert plan(72, (0.0, 64.0), 0.5, None) == one  # auto batch alone: one round
    # a batch of 4096: the same round in 3 calls
    assert plan(72, (0.0, 64.0), 0.5, 4096, rounds=1) == one._replace(batch=4096)
    # 2 rounds: the default plan of batch 4096 (64 / 11 / 13 = 0.45 N s); 3 rounds: 5 impulses
    assert plan(72, (0.0, 64.0), 0.5, None, rounds=2) == plan(72, (0.0, 64.0), 0.5, 4096)
    assert plan(72, (0.0, 64.0), 0.5, None, rounds=3) == region.SearchPlan(
        "multisection", 5, 3, 360
    )
    assert plan(2, (0.0, 60.0), 4.0, 8, rounds=1) == region.SearchPlan("multisection", 16, 1, 8)
    assert plan(2, (0.0, 60.0), 4.0, 8) == region.SearchPlan("multisection", 4, 2, 8)
    with pytest.raises(ConfigError, match="rounds"):
        region.load_region_config({"search": "bisection", "rounds": 1})
    assert region.load_region_config({}).rounds == 0  # default: the batch-size plan


def test_bench_grad_json(tmp_path):
    """The vmap-of-jvp path with 2 tangents (8 compiles the same code with a longer tangent axis,
    and on this CPU runs far too long for a test; docs/performance.md). One jvp program: each
    takes minutes to compile on a 2-core CPU."""
    r = _bench(tmp_path, "grad", "--batch", "2", "--steps", "10", "--tangents", "2")
    for k in GRAD_KEYS:
        assert k in r, k
    assert (r["batch"], r["steps"], r["cam_enabled"]) == (2, 10, True)
    assert r["wrench_linear_solver"] == "inverse_refined"  # the controller's default
    for k in ("primal_s", "tangent_2_s", "ratio_2"):
        assert math.isfinite(r[k]) and r[k] > 0, k
    for k in (2,):
        assert r[f"tangent_{k}_finite_fraction"] == 1.0
        # the jvp's primal output is the primal: another compiled program of a rollout the
        # robot stays up in (10 ticks), so to round-off as tests/tolerances.py bounds it; the
        # margins are < 1
        assert r[f"tangent_{k}_primal_max_abs_diff"] <= UPRIGHT_RTOL * 1.0 + UPRIGHT_ATOL


def test_bench_rollout_json_one_bare_run_per_solver_list(tmp_path):
    """Two wrench-QP solvers against one bare run, the pushes inside the short horizon."""
    out = tmp_path / "rollout.json"
    argv = ["--batch", "2", "--steps", "30", "--cam"]
    argv += ["--wrench-linear-solver", "inverse,inverse_refined", "--json", str(out)]
    assert rollout_bench.main(argv) == 0
    r = json.loads(out.read_text())
    rows = r["runs"]
    assert [x["wrench_linear_solver"] for x in rows] == ["inverse", "inverse_refined"]
    assert rows[0]["bare_steps_per_s"] == rows[1]["bare_steps_per_s"]  # one bare timing
    for x in rows:
        assert (x["batch"], x["steps"], x["cam_enabled"]) == (2, 30, True)
        assert x["push_start_s"] == pytest.approx(0.01)  # a third of the 30 ms horizon
        assert x["closed_loop_steps_per_s"] > 0 and x["closed_over_bare"] > 0
    assert r["closed_loop_steps_per_s"] == rows[-1]["closed_loop_steps_per_s"]


def test_bench_profile_json(tmp_path):
    """Three stages of a CAM-on tick at a mid-push state: times, and the harness subtracted."""
    out = tmp_path / "profile.json"
    argv = ["--batch", "2", "--reps", "3", "--prefix", "60"]
    argv += ["--stages", "null,cam_reference,wrench_qp", "--json", str(out)]
    argv += ["--wrench-check-interval", "5", "--motion-check-interval", "10"]
    assert profile_bench.main(argv) == 0
    r = json.loads(out.read_text())
    assert (r["batch"], r["reps"], r["prefix_ticks"]) == (2, 3, 60)
    assert r["wrench_linear_solver"] == "inverse_refined"  # the controller's default
    assert (r["wrench_check_interval"], r["motion_check_interval"]) == (5, 10)
    assert r["motion_active_set_iter"] == 0  # the controller's default
    st = r["stages"]
    assert set(st) == {"null", "cam_reference", "wrench_qp"}
    for name, x in st.items():
        # compile_s is the first call's wall time less the second's: on a loaded machine a
        # slow second call can make it negative, so only its finiteness is asserted
        assert x["raw_ms_per_tick"] > 0 and math.isfinite(x["compile_s"]), name
        assert x["ms_per_tick"] == pytest.approx(
            max(x["raw_ms_per_tick"] - st["null"]["raw_ms_per_tick"], 0.0) if name != "null" else 0
        )
    # the wrench QP is not added to the sum (it is part of ``balance``)
    assert r["sum_of_stages_ms"] == pytest.approx(st["cam_reference"]["ms_per_tick"])
    assert "tick_ms" not in r


# What the stage-composition test below can promise. The staged physics and the tick are two
# separately jitted programs of the same float64 computation: they fuse and round differently,
# and each QP of the tick stops at the first check its stopping test passes, so the two may
# return different iterates of the same QP. Carried through the tick, at the test's state:
# * wrench QP (ADMM, eps_abs = eps_rel = 1e-5 in scaled units: forces in 100 N, torques in
#   10 N m): its test is relative to |q| ~ 1.2e3 units, and P's curvature spans 1e-3 (reg, the
#   internal wrench between the feet) to 2e3, so the test bounds the error along the weak
#   directions by nothing useful. The earliest exit is: the first check, 25 iterations from
#   the warm start, whose iterate lies 1.6e-4 units (1.4e-2 N) from the solution (measured
#   with the polish off); a program returns that, a later iterate or the polished solution,
#   so the two differ by <= 2 * 1.6e-4 units: 3.2e-2 N, 3.2e-3 N m.
# * motion QP (box QP, eps 1e-7 on rad/s, |xdot| < 1; its exit iterate lies 2e-9 rad/s from
#   the solution): 1e-7 rad/s, differenced over dt = 1 ms into the feedforward acceleration,
#   1e-4 rad/s^2, times M_q's rows (|row| sums <= 11 kg m^2): 1e-3 N m.
# * ctrl: tau = M_q nudot_cmd - J'^T w; a joint's 12 wrench rows of J' sum to <= 2.1 (lever
#   arms <= 1 m): 2.1 * 3.2e-2 + 1e-3 ~ 7e-2 N m.
# * qvel after one step: dt M^-1 dctrl, M's smallest eigenvalue 0.019 kg m^2 (the arms'
#   armature, 0.03 kg m^2, less the coupling): 1e-3 * 7e-2 / 0.019 ~ 4e-3 rad/s. MJX's
#   constraint solve stops at a gradient of 1e-8 meaninertia nv ~ 3e-6 N m, which adds
#   dt 3e-6 / 0.019 ~ 2e-7 rad/s: negligible.
# * qpos: dt qvel: 4e-6 rad (m).
# * xfrc_applied: the push wrench, a closed form of the time and the kinematics (no solver):
#   round-off only, 1e-9 N on 300 N.
# Measured differences are far smaller (ctrl ~1e-9 N m on CPUs: both polishes reach the
# solution to round-off), but that is the compilers' luck, not a promise. A missing or
# mis-wired stage moves ctrl by >= 1.5 N m (measured at this state: CAM reference skipped
# 92 N m, motion command skipped 24 N m, wrench QP skipped 1.6 N m, post stage skipped 1.6 N m
# and the push's 5.8 N), 20x the tolerance and more.
COMPOSE_ATOL = {"ctrl": 7e-2, "qvel": 4e-3, "qpos": 4e-6, "xfrc_applied": 1e-9}


def test_profile_stages_compose_to_the_tick():
    """The profiled stages are the tick's: fed as the tick feeds them (``inputs``), the
    physics after ``post`` gives the state one ``rollout._advance`` tick gives (float64, one
    pushed CAM rollout, mid-push with the hip strategy acting), to ``COMPOSE_ATOL``."""
    import jax
    import jax.numpy as jnp

    from cam_push.sim import rollout

    k = 80
    sim = rollout.make_simulator(
        rollout.RolloutConfig("double", horizon_s=0.1, cam_enabled=True), dtype=jnp.float64
    )
    p = rollout.default_params(sim)
    p = p._replace(push=p.push._replace(impulse_Ns=jnp.asarray(40.0), start_s=jnp.asarray(0.02)))
    fns, inputs = profile_bench._stage_functions(sim, k)
    with jax.default_matmul_precision("highest"):
        st = jax.jit(lambda p: sim.prefix(p, k))(p)
        staged = jax.jit(lambda p, st: fns["physics"](p, st, inputs(p, st)))(p, st)
        ticked = jax.jit(lambda p, st: fns["tick"](p, st, None))(p, st)
    assert float(jnp.abs(st.dx.qvel).max()) > 0.05  # the push is acting: not a standing robot
    # the CAM reference and the motion command act (hip strategy), so their stages count
    assert float(jnp.abs(ticked.motion.xdot).max()) > 0.05  # measured 0.09 rad/s
    for name, atol in COMPOSE_ATOL.items():
        np.testing.assert_allclose(
            getattr(staged, name), getattr(ticked.dx, name), rtol=0, atol=atol, err_msg=name
        )


def test_bench_qp_json_with_both_methods(tmp_path):
    """Rows of both methods on the same problems, each with its accuracy vs quadprog."""
    out = tmp_path / "qp.json"
    argv = ["--quick", "--batch", "4", "--sizes", "6x12", "--no-jaxopt"]
    argv += ["--no-cpu-solvers", "--ref-count", "4", "--our-methods", "admm,ipm"]
    argv += ["--our-ipm-max-iter", "40,2"]
    assert qp_bench.main([*argv, "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["runs"]
    by_name = {r["solver"]: r for r in rows}
    assert set(by_name) == {
        "cam_push.solve_qp",
        "cam_push.solve_qp ipm ipm_max_iter=40",
        "cam_push.solve_qp ipm ipm_max_iter=2",
    }
    admm = by_name["cam_push.solve_qp"]
    ipm, capped = (by_name[f"cam_push.solve_qp ipm ipm_max_iter={k}"] for k in (40, 2))
    assert (admm["ipm_max_iter"], ipm["ipm_max_iter"], capped["ipm_max_iter"]) == (None, 40, 2)
    for r in rows:
        assert r["batch"] == 4 and r["qps_per_s"] > 0
        assert r["accuracy"]["pass_1e-4"] == 1.0 and r["solved_fraction"] == 1.0
    assert ipm["iterations_max"] <= 40 < admm["iterations_max"]
    # two interior-point steps solve none of these: the polish and the ADMM finish them
    assert capped["iterations_max"] > 2


def test_bench_qp_batch_entry(tmp_path):
    """`--our-entry`: jit(vmap(solve_qp)) and jit(solve_qp_batch) rows on the same problems."""
    out = tmp_path / "qp.json"
    argv = ["--quick", "--batch", "4", "--sizes", "6x12", "--no-jaxopt"]
    argv += ["--no-cpu-solvers", "--ref-count", "4", "--our-methods", "ipm"]
    argv += ["--our-entry", "vmap,batch:2:1"]
    assert qp_bench.main([*argv, "--json", str(out)]) == 0
    rows = {r["solver"]: r for r in json.loads(out.read_text())["runs"]}
    assert set(rows) == {"cam_push.solve_qp ipm", "cam_push.solve_qp_batch first=2 corr=1 ipm"}
    batch = rows["cam_push.solve_qp_batch first=2 corr=1 ipm"]
    assert (batch["entry"], batch["first_iter"], batch["first_corrections"]) == ("batch", 2, 1)
    assert rows["cam_push.solve_qp ipm"]["entry"] == "vmap"
    for r in rows.values():
        assert r["accuracy"]["pass_1e-4"] == 1.0 and r["solved_fraction"] == 1.0


@pytest.mark.parametrize(
    "argv",
    [
        ["region", "--directions", "0"],
        ["region", "--resolution", "0"],
        ["region", "--batch", "-1"],
        ["region", "--batch", "many"],
        ["region", "--rounds", "0"],
        ["region", "--rounds", "1", "--points", "3"],
        ["region", "--rounds", "1", "--search", "bisection"],
        ["grad", "--tangents", "9"],
        ["grad", "--tangents", "one"],
        ["grad", "--batch", "0"],
        ["grad", "--wrench-linear-solver", "lu"],
        ["grad", "--contact-tangents", "exact"],
        ["grad", "--contact-tangents", "implicit,implicit"],
        ["profile", "--wrench-linear-solver", "lu"],
        ["rollout", "--motion-active-set-iter", "-1"],
        ["rollout", "--wrench-linear-solver", "lu"],
        ["rollout", "--wrench-linear-solver", "inverse,lu"],
        ["profile", "--stages", "null,qp"],
        ["profile", "--reps", "0"],
        ["region", "--wrench-linear-solver", "lu"],
        ["region", "--wrench-check-interval", "0"],
        ["profile", "--motion-check-interval", "201"],
        ["rollout", "--wrench-check-interval", "five"],
        ["grad", "--motion-active-set-iter", "-2"],
        ["qp", "--our-methods", "simplex"],
        ["qp", "--our-tols", "0"],
        ["qp", "--our-unroll", "yes"],
        ["qp", "--our-ipm-max-iter", "0"],
        ["qp", "--our-ipm-max-iter", "ten"],
        ["qp", "--batch", "many"],
        ["qp", "--our-entry", "tail"],
        ["qp", "--our-entry", "batch:0:2"],
        ["qp", "--our-entry", "batch:6"],
    ],
)
def test_bench_bad_arguments_exit_2(argv, capsys):
    name, *args = argv
    assert MAINS[name](args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


@pytest.mark.slow
def test_second_process_start_compiles_nothing(tmp_path):
    """A process start of benchmarks/region_bench.py on a persistent cache that an earlier
    start filled compiles no program at all (every one is loaded from the cache; ``--cache-all``
    writes also the programs that compile in under 0.5 s). Asserted from JAX's cache events, not
    from wall time. The cache directory persists between test sessions: a start that wrote
    nothing to it is already such a start; otherwise (cold: one closed-loop compile, about a
    minute on CPU) a second start is the one checked, and it returns the first one's map."""
    env = dict(os.environ, CAM_PUSH_CACHE_DIR=str(cache_dir()) + "_cache_check")
    env.setdefault("JAX_PLATFORMS", "cpu")
    runs = []
    for i in range(2):
        out = tmp_path / f"run{i}.json"
        argv = ["--directions", "2", *TINY_REGION, "--cache-all"]
        cmd = [sys.executable, str(BENCHMARKS / "region_bench.py"), *argv, "--json", str(out)]
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        runs.append(json.loads(out.read_text()))
        if runs[-1]["process_compiles"]["cache_writes"] == 0:
            break
    last = runs[-1]["process_compiles"]
    assert last["compiled"] == 0 and last["cache_writes"] == 0, last
    assert last["cache_hits"] == last["cache_requests"] > 0
    if len(runs) == 2:
        # exact, legitimately: the second process runs the executables the first wrote (it
        # compiled none), the same compiled functions on the same inputs
        np.testing.assert_equal(runs[0]["boundary"], runs[1]["boundary"])


def test_determinism_bench_compares_every_pair_of_processes(tmp_path):
    """benchmarks/determinism_bench.py's comparison: bit-equal margins and differing verdicts
    per pair of child outputs (the children themselves need a GPU to differ)."""
    from benchmarks import determinism_bench

    d = np.array([55.0, 55.0, 305.0])
    i = np.array([20.0, 20.5, 20.0])
    margins = [
        np.array([0.5, 0.25, -0.1]),
        np.array([0.5, 0.25, -0.1]),
        np.array([0.5, -0.2, -0.1]),
    ]
    files = []
    for k, m in enumerate(margins):
        files.append(tmp_path / f"c{k}.npz")
        np.savez(files[-1], margin=m, recovered=m > 0, direction_deg=d, impulse_Ns=i)
    pairs = determinism_bench.compare(files)
    assert [p["processes"] for p in pairs] == [[0, 1], [0, 2], [1, 2]]
    assert [p["bit_equal_margins"] for p in pairs] == [3, 2, 2]
    assert pairs[0]["verdicts_differ"] == [] and pairs[0]["max_margin_difference"] == 0.0
    assert pairs[1]["verdicts_differ"] == [{"direction_deg": 55.0, "impulse_Ns": 20.5}]
    assert pairs[2]["max_margin_difference"] == pytest.approx(0.45)
