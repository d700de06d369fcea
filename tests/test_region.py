"""`cam-push region`: config validation, the batched bisection on a small grid, and the
multisection search (same boundary as the bisection, fewer rounds)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from helpers import load_script
from tolerances import UPRIGHT_ATOL, UPRIGHT_RTOL, VERDICT_MARGIN

from cam_push import cli, qp
from cam_push.control import wbc
from cam_push.studies import config, region

SMALL = {
    "name": "t",
    "horizon_s": 2.5,
    "resolution_Ns": 4.0,
    "batch_size": 2,
    "push": {"start_s": 0.5, "impulse_Ns": {"min": 0.0, "max": 64.0}, "direction_deg": [0, 180]},
    "controller": {"cam_enabled": False},
}


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"push": {"impulse_Ns": {"min": 5, "max": 1}}}, "push.impulse_Ns"),
        ({"push": {"impulse_Ns": {"min": 0, "mx": 1}}}, "push.impulse_Ns.mx"),
        ({"push": {"direction_deg": []}}, "push.direction_deg"),
        ({"support": ["double", "triple"]}, "support[1]"),
        ({"controller": {"alpha": [0.5, 1.5]}}, "controller.alpha[1]"),
        ({"controller": {"cam_enabled": [True, 0]}}, "controller.cam_enabled[1]"),
        ({"push": {"start_s": 5.0}}, "push.start_s"),
        ({"resolution_Ns": 0}, "resolution_Ns"),
        ({"search": "ternary"}, "search"),
        ({"controller": {"kp": 0}}, "controller.kp"),
        ({"controller": {"ka": [1.0, 2.0]}}, "controller.ka"),
        ({"share_prefix": 1}, "share_prefix"),
    ],
)
def test_bad_region_config_names_the_field(bad, field):
    with pytest.raises(config.ConfigError) as e:
        region.load_region_config(bad)
    msg = str(e.value)
    assert msg.startswith(field + ":") and "\n" not in msg


def test_grid_axes_parse():
    cfg = region.load_region_config(
        {"support": ["double", "single_right"], "controller": {"alpha": [0.7, {"y": 0.8}]}}
    )
    assert cfg.support == ("double", "single_right")
    assert cfg.controller.alpha == ((0.7, 0.7, 0.7), (0.9, 0.8, 0.9))
    assert cfg.push.direction_deg == (0.0,)


def test_bad_config_exit_2_no_files(tmp_path, capsys):
    p = tmp_path / "r.yaml"
    p.write_text("push:\n  impulse_Ns: {min: 3, max: 1}\n")
    assert cli.main(["region", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "push.impulse_Ns" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def small_region(tmp_path_factory):
    out = tmp_path_factory.mktemp("region")
    cfg_path = out / "cfg.yaml"
    import yaml

    cfg_path.write_text(yaml.safe_dump(SMALL))
    assert cli.main(["region", str(cfg_path), "--out", str(out / "res")]) == 0
    return out / "res"


def test_region_brackets_the_boundary(small_region):
    df = pd.read_parquet(small_region / "boundary.parquet")
    assert len(df) == 2 and set(df.direction_deg) == {0.0, 180.0}
    for col in (
        "direction_deg",
        "cam_enabled",
        "support",
        "alpha_x",
        "alpha_y",
        "beta_x",
        "beta_y",
        "max_impulse_Ns",
    ):
        assert col in df
    assert (df.status == "ok").all()
    # bracket width is the resolution; the plain balancer's forward limit is ~25 N s (0.1 s
    # pushes; docs/balancer.md), and the sole is symmetric about the ankle only roughly
    assert np.all(df.upper_bracket_Ns - df.max_impulse_Ns <= 4.0 + 1e-9)
    fwd = df[df.direction_deg == 0].max_impulse_Ns.item()
    assert 16.0 <= fwd <= 28.0
    meta = json.loads((small_region / "meta.json").read_text())
    assert meta["config"]["push"]["direction_deg"] == [0.0, 180.0]
    assert (small_region / "region.png").read_bytes()[:4] == b"\x89PNG"


# ---------------------------------------------------------------------------------------------
# Multisection vs bisection
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "batch", "method", "expected"),
    [
        # the GPU map: 72 directions, 0..64 N s at 0.5 N s. 56 impulses per case would fit a
        # batch of 4096; 12 reach the same 2 rounds (64/11/13 = 0.45 N s), 11 would need 3.
        (72, 4096, "multisection", region.SearchPlan("multisection", 12, 2, 864)),
        # one round needs every 0.5 N s step from 0 to 64: 129 impulses per case
        (72, 72 * 129, "multisection", region.SearchPlan("multisection", 129, 1, 72 * 129)),
        # a batch smaller than two impulses per case: the bisection (2 + log2(128) rounds)
        (72, 100, "multisection", region.SearchPlan("bisection", 1, 9, 72)),
        (72, 4096, "bisection", region.SearchPlan("bisection", 1, 9, 72)),
    ],
)
def test_search_plan(n, batch, method, expected):
    assert region.plan_search(n, (0.0, 64.0), 0.5, batch, method) == expected


@pytest.fixture(scope="module")
def runner_03():
    """Closed loop (double support, CAM off) with a 0.3 s horizon; compiles on first use."""
    return region.make_runner("double", 0.3, False)


class _FakeResult:
    """What ``search_cases`` reads of a batched ``RolloutResult``: ``metrics.recovered``."""

    def __init__(self, recovered):
        self.metrics = type("M", (), {"recovered": recovered})()


def _cfg(search: str, lo: float, hi: float, resolution: float, batch: int, dirs) -> object:
    return region.load_region_config(
        {
            "search": search,
            "horizon_s": 0.3,
            "resolution_Ns": resolution,
            "batch_size": batch,
            "push": {"start_s": 0.1, "impulse_Ns": {"min": lo, "max": hi}, "direction_deg": dirs},
        }
    )


def _check_same_boundary(bis, mul, resolution, truth=None):
    """Same statuses; brackets of recovered cases overlap and are at most ``resolution`` wide
    (a monotone boundary lies in both), and contain ``truth`` (N s) where it is known."""
    np.testing.assert_array_equal(bis.ok_min, mul.ok_min)
    np.testing.assert_array_equal(bis.ok_max, mul.ok_max)
    ok = bis.ok_min & ~bis.ok_max
    for r in (bis, mul):
        assert np.all(r.hi[ok] - r.lo[ok] <= resolution * (1 + 1e-9))
        if truth is not None:
            assert np.all((r.lo[ok] < truth[ok]) & (truth[ok] <= r.hi[ok]))
    assert np.all(np.maximum(bis.lo, mul.lo)[ok] < np.minimum(bis.hi, mul.hi)[ok])


def _check_brackets_within_one(a, b):
    """Two searches of the same cases by two compiled programs of the closed loop: the same
    statuses at the range's ends (far from the boundary), and each recovered case's brackets
    of the same width and equal or adjacent (one verdict flipped on round-off at the
    boundary moves the search to the neighbouring bracket)."""
    for k in ("ok_min", "ok_max"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    ok = a.ok_min & ~a.ok_max
    width_a, width_b = a.hi[ok] - a.lo[ok], b.hi[ok] - b.lo[ok]
    np.testing.assert_allclose(width_a, width_b, rtol=1e-12)
    same = (a.lo[ok] == b.lo[ok]) & (a.hi[ok] == b.hi[ok])
    adjacent = (a.hi[ok] == b.lo[ok]) | (a.lo[ok] == b.hi[ok])
    assert np.all(same | adjacent), (a.lo, a.hi, b.lo, b.hi)


@pytest.mark.parametrize(("points", "resolution"), [(None, 0.5), (2, 0.5), (5, 0.7), (3, 100.0)])
def test_multisection_matches_bisection_synthetic(runner_03, points, resolution):
    """A synthetic monotone boundary per direction (recovered iff impulse < threshold), some
    thresholds outside the range: every search brackets it within the resolution."""
    rng = np.random.default_rng(0)
    dirs = [float(d) for d in range(0, 360, 9)]  # 40 cases
    thresh = dict(zip(dirs, rng.uniform(-5.0, 70.0, len(dirs)), strict=True))

    def fake_run(p):
        d = np.asarray(p.push.direction_deg)
        return _FakeResult(np.asarray(p.push.impulse_Ns) < np.array([thresh[x] for x in d]))

    fake = region.Runner(runner_03.sim, fake_run)
    truth = np.array([thresh[d] for d in dirs])
    res = {}
    for method in ("bisection", "multisection"):
        cfg = _cfg(method, 0.0, 64.0, resolution, 200, dirs)
        res[method] = region.search_cases(
            cfg,
            "double",
            False,
            [((0.9,) * 3, (0.4,) * 3, d) for d in dirs],
            lambda _: None,
            fake,
            points=points if method == "multisection" else None,
        )
    bis, mul = res["bisection"], res["multisection"]
    assert mul.plan.method == "multisection" and mul.plan.rounds < bis.plan.rounds
    assert bis.calls == bis.plan.rounds  # 40 cases fit one batch: one call per round
    assert not (bis.ok_min & ~bis.ok_max).all() and (bis.ok_min & ~bis.ok_max).any()
    _check_same_boundary(bis, mul, resolution, truth)


def test_multisection_matches_bisection_simulated(runner_03):
    """The closed loop (0.3 s horizon, push 0.1-0.2 s, 8 directions): both searches give the
    same statuses and overlapping brackets of 5 N s. Batch 8 for both (one compiled shape)."""
    dirs = [float(d) for d in range(0, 360, 45)]
    cases = [((0.9,) * 3, (0.4,) * 3, d) for d in dirs]
    bis = region.search_cases(
        _cfg("bisection", 0.0, 60.0, 5.0, 8, dirs), "double", False, cases, print, runner_03
    )
    mul = region.search_cases(
        _cfg("multisection", 0.0, 60.0, 5.0, 8, dirs),
        "double",
        False,
        cases,
        print,
        runner_03,
        points=4,
    )
    assert (bis.plan.rounds, bis.plan.batch) == (6, 8)  # 2 + ceil(log2(60 / 5))
    assert (mul.plan.rounds, mul.plan.batch) == (2, 8) and mul.calls <= 8  # 60/3/5 = 4 N s
    ok = bis.ok_min & ~bis.ok_max
    assert ok.sum() >= 4, (bis.lo, bis.hi)  # the boundary lies inside the range mostly
    _check_same_boundary(bis, mul, 5.0)


def test_quiet_steps_end_before_the_push_acts(runner_03):
    """``rollout.quiet_steps``: every tick before it has exactly zero push force, and the push
    acts within two ticks after it; clipped to [0, horizon]."""
    from cam_push.sim import push, rollout

    sim = runner_03.sim
    dt = float(sim.mx.opt.timestep)
    base = rollout.default_params(sim).push
    for start in (0.1, 0.1234, 0.05):
        k = rollout.quiet_steps(sim, start)
        p = base._replace(start_s=jnp.asarray(start), impulse_Ns=jnp.asarray(20.0))
        f = np.array([np.asarray(push.push_force(p, j * dt)) for j in range(k + 3)])
        assert np.all(f[:k] == 0.0) and np.any(f[k:] != 0.0), (start, k)
    assert rollout.quiet_steps(sim, 0.0) == 0
    assert rollout.quiet_steps(sim, 10.0) == sim.n_steps


@pytest.fixture(scope="module")
def prefix_runner_03():
    """``runner_03``'s closed loop with the ticks before a 0.1 s push shared (the threshold
    lowered, so that this short horizon uses it)."""
    r = region.make_runner("double", 0.3, False, push_start_s=0.1, min_prefix_steps=50)
    assert r.prefix_steps == 99
    return r


def test_prefix_designs():
    """One prefix row per distinct (alpha, beta), in order of appearance; every case maps to
    its own design's row, whatever its direction."""
    a, b, c = (0.9,) * 3, (0.4,) * 3, (0.5, 0.6, 0.7)
    cases = [(a, b, 0.0), (c, b, 0.0), (a, b, 90.0), (a, c, 0.0), (c, b, 180.0), (a, b, 270.0)]
    first, design_of = region.prefix_designs(cases)
    np.testing.assert_array_equal(first, [0, 1, 3])
    np.testing.assert_array_equal(design_of, [0, 1, 0, 2, 1, 0])
    for i, j in enumerate(design_of):
        assert cases[first[j]][:2] == cases[i][:2]
    first, design_of = region.prefix_designs([(a, b, float(d)) for d in range(0, 360, 5)])
    assert first.tolist() == [0] and design_of.tolist() == [0] * 72


def test_shared_prefix_continues_the_same_rollout(runner_03, prefix_runner_03):
    """``Simulator.rollout_from(p, prefix(q))`` with ``q`` one row per design (any impulse and
    direction), gathered to ``p``'s cases, equals ``rollout(p)`` (float64, batch 8: pushes of
    0-60 N s in 4 directions for each of 2 designs), and the search with a shared prefix (one
    call of 2 rows) brackets the same boundary as without (same statuses and brackets)."""
    dirs = [0.0, 90.0, 180.0, 270.0]
    cases = [(alpha, (0.4,) * 3, d) for alpha in ((0.9,) * 3, (0.6,) * 3) for d in dirs]
    cfg = _cfg("bisection", 0.0, 60.0, 5.0, 8, dirs)
    sim = runner_03.sim
    impulses = np.array([0.0, 5.0, 10.0, 15.0, 45.0, 50.0, 55.0, 60.0])
    p = region._params_batch(sim, cfg, cases, impulses)
    first, design_of = region.prefix_designs(cases)
    assert (first.tolist(), design_of.tolist()) == ([0, 4], [0, 0, 0, 0, 1, 1, 1, 1])
    # the designs' rows at other impulses and directions than the cases they serve
    q = region._params_batch(sim, cfg, [cases[i] for i in first[::-1]], np.array([30.0, 7.0]))
    r = prefix_runner_03
    full = runner_03.run(p)
    cont = r.run_from(p, region._take_rows(r.prefix(q), jnp.asarray(1 - design_of)))
    assert 0 < int(np.sum(full.metrics.recovered)) < 8  # both outcomes among the pushes
    # Not bitwise: the split scan is another XLA program, and the round-off of its fusions
    # (~1e-15) grows while the robot falls (measured: margins 7.5e-4 apart at 50 N s, the
    # same fall); the pushes it rides out keep every output at round-off (tests/tolerances.py).
    # The verdicts and statuses agree where the margins are far from 0 (measured: >= 0.35;
    # the falls at 0.27 and 0.29 s, 10 ticks and more before the horizon's end).
    assert np.all(np.abs(full.metrics.margin) > VERDICT_MARGIN), full.metrics.margin
    np.testing.assert_array_equal(np.asarray(cont.metrics.recovered), full.metrics.recovered)
    np.testing.assert_array_equal(np.asarray(cont.metrics.status), full.metrics.status)
    gentle = impulses <= 15.0
    for a, b in zip(jax.tree.leaves(cont), jax.tree.leaves(full), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a[gentle], b[gentle], rtol=UPRIGHT_RTOL, atol=UPRIGHT_ATOL)
    with_prefix = region.search_cases(cfg, "double", False, cases, print, r)
    without = region.search_cases(cfg, "double", False, cases, print, runner_03)
    got = (with_prefix.prefix_steps, with_prefix.prefix_calls, with_prefix.prefix_batch)
    assert got == (99, 1, 2)  # one call of a row per design
    assert (without.prefix_steps, without.prefix_calls) == (0, 0)
    # The searches' verdicts are the two programs' too, at impulses near the boundary (margins
    # of 0.01 at the brackets' ends, measured): a verdict within round-off of 0 would flip and
    # move the final bracket by one, to the adjacent one, so brackets may be one apart.
    _check_brackets_within_one(with_prefix, without)


def test_shared_prefix_must_end_before_the_configs_push(prefix_runner_03):
    """A runner whose prefix runs past the config's push start is refused (building only)."""
    cfg = _cfg("bisection", 0.0, 60.0, 5.0, 8, [0.0])
    early = dataclasses.replace(cfg, push=dataclasses.replace(cfg.push, start_s=0.05))
    with pytest.raises(ValueError, match="shares 99 ticks"):
        region.search_cases(
            early, "double", False, [((0.9,) * 3, (0.4,) * 3, 0.0)], print, prefix_runner_03
        )


def test_gain_scalings_reach_the_motion_optimization(runner_03):
    """kp/ql/qp/ka (what tuned.yaml holds) scale motion_opt's defaults on every row."""
    from cam_push.control import motion_opt

    cfg = region.load_region_config(
        {"controller": {"kp": 2.0, "ql": 0.5, "qp": 3.0, "ka": 1.5, "mu": 0.7, "l_max": {"y": 8}}}
    )
    sim = runner_03.sim
    cases = [((0.9, 0.9, 0.9), (0.4, 0.4, 0.4), 0.0), ((0.8, 0.7, 0.6), (0.3, 0.2, 0.1), 90.0)]
    p = region._params_batch(sim, cfg, cases, np.array([10.0, 20.0]))
    base = motion_opt.default_params(sim.layout, sim.total_mass.dtype)
    for row in range(2):
        np.testing.assert_allclose(p.motion.kp[row], 2.0 * base.kp)
        np.testing.assert_allclose(p.motion.ql[row], 0.5 * base.ql)
        np.testing.assert_allclose(p.motion.qp[row], 3.0 * base.qp)
        np.testing.assert_allclose(p.motion.ka[row], 1.5 * base.ka)
    np.testing.assert_allclose(p.balancer.mu, [0.7, 0.7])
    np.testing.assert_allclose(p.cam.alpha[1], [0.8, 0.7, 0.6])
    # the storage bound on y only; 0 (no bound) becomes inf, which leaves the paper's generator
    np.testing.assert_array_equal(p.cam.l_max, [[np.inf, 8.0, np.inf]] * 2)
    # `cam-push simulate` configs take the same key
    from cam_push.studies import config as cfgmod
    from cam_push.studies import simulate

    one = simulate.rollout_params(sim, cfgmod.load_config({"controller": {"l_max": {"x": 5}}}))
    np.testing.assert_array_equal(one.cam.l_max, [5.0, np.inf, np.inf])
    np.testing.assert_allclose(p.push.impulse_Ns, [10.0, 20.0])


ROOT = Path(__file__).resolve().parents[1]


def test_tuned_region_config_carries_the_tuned_design(tmp_path):
    """sweeps/tuned_region.py: tuned.yaml's controller replaces the template's, validated."""
    from cam_push.studies import tune

    template = str(ROOT / "configs/region_tune_check.yaml")

    cfg = tune.load_tune_config(str(ROOT / "configs/tune_quick.yaml"))
    theta = np.array([0.8, 0.7, 0.85, 0.3, 0.35, 0.45, 1.3, 0.6, 2.0, 1.1, 0.5])
    (tmp_path / "tuned.yaml").write_text(tune.tuned_yaml(cfg, theta))
    out = tmp_path / "r.yaml"
    mod = load_script("tuned_region")
    assert mod.main([str(tmp_path / "tuned.yaml"), template, "--out", str(out)]) == 0
    r = region.load_region_config(str(out))
    paper = region.load_region_config(template)
    assert r.controller.alpha == ((0.8, 0.7, 0.85),) and r.controller.beta == ((0.3, 0.35, 0.45),)
    assert (r.controller.kp, r.controller.ql, r.controller.qp, r.controller.ka) == (
        1.3,
        0.6,
        2.0,
        1.1,
    )
    assert r.controller.cam_enabled == (True,)
    assert r.push == paper.push and r.horizon_s == paper.horizon_s and r.name.endswith("_tuned")
    # --set changes the template first (the CPU-sized check), and the header records it
    sets = ["--set", "batch_size=36", "--set", "name=tune_check_paper_cpu"]
    assert mod.main([str(tmp_path / "tuned.yaml"), template, *sets, "--out", str(out)]) == 0
    cpu = region.load_region_config(str(out))
    assert (cpu.batch_size, cpu.name) == (36, "tune_check_paper_cpu_tuned")
    assert cpu.controller == r.controller and cpu.push == r.push
    assert "--set batch_size=36 --set name=tune_check_paper_cpu" in out.read_text().splitlines()[0]
    bad_set = ["--set", "batch_size=0", "--out", str(tmp_path / "c.yaml")]
    assert mod.main([str(tmp_path / "tuned.yaml"), template, *bad_set]) == 2
    assert not (tmp_path / "c.yaml").exists()
    # a tuned.yaml without a controller: one line naming it, exit 2, nothing written
    (tmp_path / "bad.yaml").write_text("name: x\n")
    assert (
        mod.main(
            [
                str(tmp_path / "bad.yaml"),
                template,
                "--out",
                str(tmp_path / "b.yaml"),
            ]
        )
        == 2
    )
    assert not (tmp_path / "b.yaml").exists()


def test_storage_bound_is_a_grid_axis_of_the_hip_strategy(monkeypatch):
    """``controller.l_max`` may be a list: CAM-on pairs are searched once per bound, CAM off
    once and unbounded; every row carries its bound (0: none, the paper's generator)."""
    cfg = region.load_region_config(
        {
            "push": {"direction_deg": [0, 180]},
            "controller": {"cam_enabled": [False, True], "l_max": [0, 8, {"y": 6}]},
        }
    )
    assert cfg.controller.l_max == ((0.0,) * 3, (8.0,) * 3, (0.0, 6.0, 0.0))
    seen = []

    def fake_search(one, support, cam, cases, log):
        (lm,) = one.controller.l_max  # one bound per search
        seen.append((cam, lm))
        lo = np.full(len(cases), 20.0 + lm[1])
        ok = np.ones(len(cases), bool)
        return region.SearchResult(lo, lo + 0.5, ok, ~ok, None, 0, 0, 0.0)

    monkeypatch.setattr(region, "search_cases", fake_search)
    df = region.run_region(cfg, log=lambda _: None)
    assert seen == [
        (False, (0.0,) * 3),
        (True, (0.0,) * 3),
        (True, (8.0,) * 3),
        (True, (0.0, 6.0, 0.0)),
    ]
    assert len(df) == 2 * len(seen)
    on = df[df.cam_enabled]
    np.testing.assert_array_equal(on.l_max_y, [0, 0, 8, 8, 6, 6])
    np.testing.assert_array_equal(on.l_max_x, [0, 0, 8, 8, 0, 0])
    np.testing.assert_array_equal(on.max_impulse_Ns, 20.0 + on.l_max_y)
    assert (df[~df.cam_enabled].l_max_y == 0).all()


def test_joint_limit_shares_reach_every_rollout_config():
    """The static ``joint_rate_fraction`` / ``joint_range_fraction`` of simulate, region and
    sweep configs end up in the simulator's ``MotionOptConfig`` (building simulators only,
    nothing compiles)."""
    from cam_push.control import motion_opt
    from cam_push.studies import config as cfgmod
    from cam_push.studies import simulate, sweep, sweep_config

    share = motion_opt.JointLimitShare(rate=0.85, range=0.97)
    keys = {"joint_rate_fraction": 0.85, "joint_range_fraction": 0.97}
    sim_cfg = cfgmod.load_config(keys)
    assert simulate.rollout_config(sim_cfg).motion.joint_share == share
    default = simulate.rollout_config(cfgmod.load_config({})).motion.joint_share
    assert default == motion_opt.JointLimitShare(1.0, 1.0)
    rc = region.load_region_config(keys)
    runner = region.make_runner("double", 0.3, True, cfgmod.joint_share(rc))
    assert runner.sim.cfg.motion.joint_share == share
    sc = sweep_config.load_sweep_config(keys)
    chunk_runner = sweep.runner_for(0.3, False, None, cfgmod.joint_share(sc))
    sim, _, _ = chunk_runner._get("double", True)
    assert sim.cfg.motion.joint_share == share


def test_make_runner_qp_settings_keep_the_support():
    """``make_runner``'s ``wbc_qp`` and ``motion_qp`` (for benchmarks/region_bench.py) become
    the two QPs' settings and keep the support's ``WbcConfig`` and ``MotionOptConfig``; None
    keeps the controller's own (building only)."""
    wrench = qp.QPSettings(admm=qp.ADMMSettings(linear_solver="cholesky", check_interval=5))
    motion = qp.QPSettings(admm=qp.ADMMSettings(check_interval=10))
    for support in ("double", "single_right"):
        default = region.make_runner(support, 0.3, False).sim.cfg
        assert default.wbc == wbc.WbcConfig(support=support)
        assert default.wbc.qp_settings.admm.linear_solver == wbc.WRENCH_LINEAR_SOLVER
        cfg = region.make_runner(support, 0.3, False, wbc_qp=wrench, motion_qp=motion).sim.cfg
        w, m = cfg.wbc, cfg.motion
        assert w.support == default.wbc.support == support
        assert m.support == default.motion.support == support
        assert (w.qp_settings, m.qp_settings) == (wrench, motion)
        # nothing else of the controller's configs changes
        assert dataclasses.replace(w, qp_settings=default.wbc.qp_settings) == default.wbc
        assert dataclasses.replace(m, qp_settings=default.motion.qp_settings) == default.motion


def test_region_plot_is_polar_with_three_directions_and_bars_below(tmp_path, monkeypatch):
    """A polar curve needs three directions at least; fewer (a sagittal pair, an alpha-beta
    grid) are drawn as bars, one per setting and direction, each labelled with its I*."""
    import matplotlib.pyplot as plt

    def table(dirs, alphas):
        rows = [
            dict(support="double", cam_enabled=True, alpha_y=a, beta_y=0.4, l_max_y=0.0)
            | dict(direction_deg=d, max_impulse_Ns=20.0 + a + d / 100)
            for a in alphas
            for d in dirs
        ]
        return pd.DataFrame(rows)

    saved = []
    monkeypatch.setattr(plt, "close", lambda fig: saved.append(fig))
    region.plot_region(table([0.0, 90.0, 180.0, 270.0], [0.9]), str(tmp_path / "p.png"), "p")
    region.plot_region(table([0.0, 180.0], [0.7, 0.9]), str(tmp_path / "b.png"), "b")
    polar, bars = (fig.axes[0] for fig in saved)
    assert polar.name == "polar" and bars.name == "rectilinear"
    labels = sorted(t.get_text() for t in bars.texts)
    assert labels == ["20.7", "20.9", "22.5", "22.7"]  # 2 settings x 2 directions
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"


def test_compare_regions_reports_the_worst_direction_change(tmp_path, capsys):
    """sweeps/compare_regions.py: worst direction and its I*, out-of-range cases counted at the
    bound they reached, and bad input as one line with exit 2."""
    import json

    mod = load_script("compare_regions")

    def write(name, istar, status):
        d = tmp_path / name
        d.mkdir()
        rows = [
            {
                "support": "double",
                "cam_enabled": True,
                "direction_deg": 10.0 * k,
                "max_impulse_Ns": i,
                "upper_bracket_Ns": i + 0.25,
                "status": s,
            }
            for k, (i, s) in enumerate(zip(istar, status, strict=True))
        ]
        pd.DataFrame(rows).to_csv(d / "boundary.csv", index=False)
        (d / "meta.json").write_text(json.dumps({"config": {"push": {"impulse_Ns": [4.0, 64.0]}}}))
        return d

    a = write("a", [18.0, 30.0, 25.0], ["ok", "ok", "ok"])
    b = write("b", [21.0, float("nan"), 26.0], ["ok", "above_range", "ok"])
    out = tmp_path / "cmp.json"
    assert mod.main([str(a), str(b), "--names", "paper,tuned", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "worst direction: +3.00 N s (+16.7 %)" in printed
    assert "largest losses: none" in printed and "largest gains: 10 deg +34.00" in printed
    res = json.loads(out.read_text())
    assert res["paper"]["worst_direction_deg"] == 0.0 and res["paper"]["worst_istar_Ns"] == 18.0
    assert res["tuned"]["worst_istar_Ns"] == 21.0 and res["tuned"]["above_range"] == 1
    assert res["worst_change_pct"] == pytest.approx(100.0 * (21.0 / 18.0 - 1.0))
    assert res["tuned"]["mean_istar_Ns"] == pytest.approx((21.0 + 64.0 + 26.0) / 3)
    # below_range counts as the range's min, and becomes the worst direction
    c = write("c", [float("nan"), 30.0, 25.0], ["below_range", "ok", "ok"])
    assert mod.summary(mod.load_map(c))["worst_istar_Ns"] == 4.0
    # different directions, a missing table, bad labels: one line, exit 2
    d = write("d", [18.0, 30.0], ["ok", "ok"])
    capsys.readouterr()
    for argv in (
        [str(a), str(d)],
        [str(a), str(tmp_path / "none")],
        [str(a), str(b), "--names", "x"],
    ):
        assert mod.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("compare_regions: error: ") and err.count("\n") == 1


def test_curate_tuning_collects_the_run_and_its_checks(tmp_path, capsys):
    """sweeps/curate_tuning.py: the run's small files (not the checkpoint), each check as
    region_check_NAME/ with boundary.csv, the comparison of two checks; bad input writes
    nothing."""
    import json

    mod = load_script("curate_tuning")
    run = tmp_path / "run"
    run.mkdir()
    for f in ("history.parquet", "tuned.yaml", "convergence.png", "meta.json", "checkpoint.npz"):
        (run / f).write_text(f)
    checks = {}
    for name, istar in (("paper", [18.0, 30.0]), ("tuned", [20.5, 29.0])):
        d = tmp_path / name
        d.mkdir()
        rows = [
            {
                "support": "double",
                "cam_enabled": True,
                "direction_deg": 5.0 + 10.0 * k,
                "max_impulse_Ns": i,
                "upper_bracket_Ns": i + 0.25,
                "status": "ok",
            }
            for k, i in enumerate(istar)
        ]
        pd.DataFrame(rows).to_parquet(d / "boundary.parquet")
        (d / "meta.json").write_text(json.dumps({"config": {"push": {"impulse_Ns": [0, 64]}}}))
        checks[name] = d
    out = tmp_path / "out"
    argv = [str(run), "--out", str(out)]
    argv += ["--check", f"paper={checks['paper']}", "--check", f"tuned={checks['tuned']}"]
    assert mod.main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "convergence.png",
        "history.parquet",
        "meta.json",
        "region_check.json",
        "region_check_paper",
        "region_check_tuned",
        "tuned.yaml",
    ]
    b = pd.read_csv(out / "region_check_tuned" / "boundary.csv")
    assert b.max_impulse_Ns.tolist() == [20.5, 29.0]
    cmp = json.loads((out / "region_check.json").read_text())
    assert cmp["worst_change_Ns"] == pytest.approx(2.5)
    assert cmp["tuned"]["worst_direction_deg"] == 5.0
    # a third check is copied beside them; the comparison stays the second against the first
    out3 = tmp_path / "out3"
    argv3 = [str(run), "--out", str(out3), *argv[3:], "--check", f"again={checks['paper']}"]
    assert mod.main(argv3) == 0
    assert (out3 / "region_check_again" / "boundary.csv").exists()
    assert json.loads((out3 / "region_check.json").read_text()) == cmp
    # bad input: one line, exit 2, nothing written
    capsys.readouterr()
    bad = tmp_path / "bad_out"
    for argv in (
        [str(tmp_path / "paper"), "--out", str(bad)],  # not a tune run
        [str(run), "--out", str(bad), "--check", "paper"],  # no DIR
        [str(run), "--out", str(bad), "--check", f"x={tmp_path / 'none'}"],
        [str(run), "--out", str(bad), "--check", f"a={checks['paper']}", "--check", f"a={run}"],
    ):
        assert mod.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("curate_tuning: error: ") and err.count("\n") == 1
        assert not bad.exists()


def _tune_history(n):
    # the columns cam_push.studies.tune.tune_main writes after every iteration
    return pd.DataFrame(
        {
            "iteration": range(n),
            "objective": np.linspace(-0.5, 0.8, n),
            "method": "random",
            "alpha_y": np.linspace(0.9, 0.95, n),
            "grad_norm": np.nan,
            "rollouts": 1584 * np.arange(1, n + 1),
            "tangents": 0,
            "cost": 1584.0 * np.arange(1, n + 1),
            "seconds": 60.0 * np.arange(1, n + 1),
        }
    )


def test_curate_tuning_unfinished_run_and_device_name(tmp_path, capsys):
    """--unfinished: a run stopped by its deadline (history.parquet and tuned.yaml only) gets a
    convergence plot drawn from its history and a meta.json that says it did not finish;
    --device names the card where a meta.json gives only cuda:0; bad input writes nothing."""
    mod = load_script("curate_tuning")
    run = tmp_path / "run"
    run.mkdir()
    _tune_history(6).to_parquet(run / "history.parquet")
    (run / "tuned.yaml").write_text("name: x\n")
    (run / "checkpoint.npz").write_text("not copied")
    chk = tmp_path / "chk"
    chk.mkdir()
    pd.DataFrame([{"direction_deg": 5.0, "max_impulse_Ns": 20.0, "status": "ok"}]).to_parquet(
        chk / "boundary.parquet"
    )
    (chk / "meta.json").write_text(json.dumps({"device": "cuda:0", "start": "t"}))
    out = tmp_path / "out"
    argv = [str(run), "--out", str(out), "--unfinished", "--device", "NVIDIA H200"]
    assert mod.main([*argv, "--check", f"random={chk}"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "convergence.png",
        "history.parquet",
        "meta.json",
        "region_check_random",
        "tuned.yaml",
    ]
    assert (out / "convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["finished"] is False
    assert (meta["iterations_done"], meta["last_iteration"]) == (6, 5)
    assert (meta["cost"], meta["rollouts"], meta["method"]) == (9504.0, 9504, "random")
    assert meta["device"] == "NVIDIA H200"
    cmeta = json.loads((out / "region_check_random" / "meta.json").read_text())
    assert cmeta == {"device": "cuda:0 (NVIDIA H200)", "start": "t"}
    # a meta that already names its card is left as it is
    (chk / "meta.json").write_text(json.dumps({"device": "cuda:0 (NVIDIA H100 80GB HBM3)"}))
    assert mod.main([*argv, "--check", f"random={chk}"]) == 0
    cmeta = json.loads((out / "region_check_random" / "meta.json").read_text())
    assert cmeta["device"] == "cuda:0 (NVIDIA H100 80GB HBM3)"
    # a run a signal stopped: its meta.json says "interrupted", and its config and provenance
    # go into the curated one
    prov = {"code": {"commit": "abc", "dirty": False}}
    own = {"config": {"name": "x"}, "provenance": prov, "status": "interrupted"}
    (run / "meta.json").write_text(json.dumps(own))
    assert mod.main([*argv, "--check", f"random={chk}"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["finished"] is False and meta["status"] == "interrupted"
    assert (meta["provenance"], meta["config"]) == (prov, {"name": "x"})
    (run / "meta.json").unlink()
    capsys.readouterr()
    # bad input: one line, exit 2, nothing written
    finished = tmp_path / "finished"
    finished.mkdir()
    for f in ("history.parquet", "tuned.yaml", "convergence.png", "meta.json"):
        (finished / f).write_text(f)
    empty = tmp_path / "empty"
    empty.mkdir()
    _tune_history(0).to_parquet(empty / "history.parquet")
    (empty / "tuned.yaml").write_text("name: x\n")
    badmeta = tmp_path / "badmeta"
    badmeta.mkdir()
    (badmeta / "boundary.parquet").write_bytes((chk / "boundary.parquet").read_bytes())
    (badmeta / "meta.json").write_text("{not json")
    bad = tmp_path / "bad_out"
    for argv in (
        [str(finished), "--out", str(bad), "--unfinished"],  # it did finish
        [str(empty), "--out", str(bad), "--unfinished"],  # no iteration
        [str(tmp_path / "chk"), "--out", str(bad), "--unfinished"],  # not a tune run
        [str(run), "--out", str(bad)],  # unfinished without --unfinished
        [str(run), "--out", str(bad), "--unfinished", "--device", " "],
        [str(run), "--out", str(bad), "--unfinished", "--device", "X", "--check", f"a={badmeta}"],
    ):
        assert mod.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("curate_tuning: error: ") and err.count("\n") == 1, err
        assert not bad.exists()


def test_device_label_names_the_device_kind():
    """Every output's meta.json names the device with its kind (on a GPU the card: a bare
    cuda:0 would not say which one measured it)."""
    from cam_push._device import device_label

    d = jax.devices()[0]
    label = device_label()
    assert label.startswith(str(d))
    assert d.device_kind in label


def test_region_meta_records_provenance_as_strict_json(tmp_path, monkeypatch):
    """meta.json and boundary.parquet record the provenance, as a sweep's files do; a NaN
    (a case below the range) is null in the JSON (the search itself is stubbed)."""
    import json

    import pandas as pd

    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    df = pd.DataFrame(
        {"support": ["double"] * 2, "cam_enabled": [False] * 2, "direction_deg": [0.0, 180.0]}
        | {"max_impulse_Ns": [float("nan"), 20.0], "status": ["below_range", "ok"]}
        | {"alpha_y": [0.9] * 2, "beta_y": [0.4] * 2, "upper_bracket_Ns": [4.0, 24.0]}
    )
    monkeypatch.setattr(region, "run_region", lambda cfg, log: df)
    p = tmp_path / "r.yaml"
    p.write_text("push: {direction_deg: [0, 180]}\n")
    out = tmp_path / "out"
    assert cli.main(["region", str(p), "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text(), parse_constant=pytest.fail)
    assert meta["status"] == "complete"
    assert provenance.difference(meta["provenance"], provenance.record()) is None
    assert _files.read_provenance(out / "boundary.parquet") == meta["provenance"]
