"""Sweeps: grid expansion, validation, chunked execution, resume, sharding and the Ray backend.

Every run here uses the same tiny rollout shape (``SMALL``: 0.4 s, chunks of 2, CAM off), so the
closed loop compiles once for the whole file (and not at all with a warm persistent cache).
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import load_script
from tolerances import FALL_TIME_ATOL, UPRIGHT_ATOL, UPRIGHT_RTOL, VERDICT_MARGIN

from cam_push import cli
from cam_push.sim import metrics
from cam_push.studies import config, sweep, sweep_config
from cam_push.studies.config import ConfigError

SMALL = {
    "name": "small",
    "horizon_s": 0.4,
    "batch_size": 2,
    "push": {
        "start_s": 0.1,
        "duration_s": 0.1,
        "impulse_Ns": [4.0, 60.0],
        "direction_deg": {"min": 0.0, "max": 180.0, "num": 2},
    },
}


def assert_same_table(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Two runs of one sweep by two compiled programs (other device counts, another process):
    identical parameters, verdicts, statuses and chunks; the simulated floats as
    tests/tolerances.py bounds them.

    Bitwise equality across device counts is not what XLA promises: how a CPU or GPU kernel
    splits its work depends on the batch per device and the thread count, which changes the
    rounding (measured: margins differ by ~1e-14 between 1 and 2 host devices). The rows the
    robot stays up in (no fall time; here also the unsettled 60 N s ones, every fall slack
    >= 0.7) compare their floats to the UPRIGHT bounds; a fallen row's floats have no bound
    but its fall time, to a tick. The verdicts are compared where the margins are far from 0.
    """
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    floats = [
        c for c in a.columns if a[c].dtype.kind == "f" and c not in sweep_config.PARAM_COLUMNS
    ]
    exact = [c for c in a.columns if c not in floats]
    pd.testing.assert_frame_equal(a[exact], b[exact], check_exact=True)
    assert (a.margin.abs() > VERDICT_MARGIN).all(), a.margin.tolist()
    up = ~np.isfinite(a.fall_time_s.to_numpy())
    pd.testing.assert_frame_equal(
        a.loc[up, floats],
        b.loc[up, floats],
        check_exact=False,
        rtol=UPRIGHT_RTOL,
        atol=UPRIGHT_ATOL,
    )
    np.testing.assert_allclose(b.fall_time_s[~up], a.fall_time_s[~up], rtol=0, atol=FALL_TIME_ATOL)


def _cfg(**over) -> sweep_config.SweepConfig:
    data = json.loads(json.dumps(SMALL))
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] |= v
        else:
            data[k] = v
    return sweep_config.load_sweep_config(data)


# --------------------------------------------------------------------------------------------
# Expansion and validation (no simulation)


def test_grid_is_the_cartesian_product_in_order():
    cfg = sweep_config.load_sweep_config(
        {
            "support": ["double", "single_right"],
            "push": {"impulse_Ns": {"min": 10, "max": 30, "num": 3}, "direction_deg": [0, 90]},
            "controller": {"cam_enabled": [False, True], "alpha": {"y": [0.5, 0.9]}, "kp": 2.0},
        }
    )
    df = sweep_config.expand(cfg)
    assert cfg.n_rollouts == len(df) == 2 * 3 * 2 * 2 * 2
    assert list(df.columns[1:]) == list(sweep_config.PARAM_COLUMNS)
    # Every combination exactly once.
    key = ["support", "impulse_Ns", "direction_deg", "cam_enabled", "alpha_y"]
    assert not df.duplicated(key).any()
    assert sorted(df.impulse_Ns.unique()) == [10.0, 20.0, 30.0]
    # The first leaf (support) varies slowest, the last grid leaf (alpha.y) fastest.
    assert (df.support.iloc[: len(df) // 2] == "double").all()
    assert df.alpha_y.iloc[:4].tolist() == [0.5, 0.9, 0.5, 0.9]
    # Fixed and default values fill the other columns; alpha x/z keep the paper's 0.9.
    assert (df.kp == 2.0).all() and (df.alpha_x == 0.9).all() and (df.beta_z == 0.4).all()
    assert df.case.tolist() == list(range(len(df)))


@pytest.mark.filterwarnings("ignore::cam_push.studies.config.ConfigWarning")  # CAM off: no effect
def test_joint_per_axis_leaf_sets_all_axes():
    df = sweep_config.expand(sweep_config.load_sweep_config({"controller": {"beta": [0.2, 0.6]}}))
    assert len(df) == 2
    for a in "xyz":
        assert df[f"beta_{a}"].tolist() == [0.2, 0.6]
        assert df[f"l_max_{a}"].tolist() == [0.0, 0.0]  # default: no storage bound
    df = sweep_config.expand(
        sweep_config.load_sweep_config({"controller": {"l_max": {"y": [0, 8]}}})
    )
    assert df.l_max_y.tolist() == [0.0, 8.0] and (df.l_max_x == 0.0).all()


def test_random_leaves_are_seeded_in_range_and_times_the_grid():
    data = {
        "samples": 50,
        "seed": 3,
        "push": {"direction_deg": [0, 180]},
        "model": {"mass_scale": {"normal": [1.0, 0.6]}, "friction": {"uniform": [0.4, 0.9]}},
    }
    a = sweep_config.expand(sweep_config.load_sweep_config(data))
    b = sweep_config.expand(sweep_config.load_sweep_config(data))
    c = sweep_config.expand(sweep_config.load_sweep_config(data | {"seed": 4}))
    assert len(a) == 100
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a.mass_scale, c.mass_scale)
    # Truncated normal: sd 0.6 puts many raw draws outside [0.5, 2]; none survive.
    assert a.mass_scale.between(0.5, 2.0).all() and a.mass_scale.std() > 0.2
    assert a.friction.between(0.4, 0.9).all()
    # The same draws for each grid point (each draw sets all random leaves together).
    np.testing.assert_array_equal(a.mass_scale[:50], a.mass_scale[50:])


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"push": {"impulse_Ns": -1}}, "push.impulse_Ns"),
        ({"push": {"impulse_Ns": [1, "x"]}}, "push.impulse_Ns[1]"),
        ({"push": {"impulse_Ns": {"min": 0, "max": 10}}}, "push.impulse_Ns.num"),
        ({"push": {"impulse_Ns": {"min": 10, "max": 0, "num": 3}}}, "push.impulse_Ns"),
        ({"push": {"impulse_Ns": {"uniform": [1]}}, "samples": 2}, "push.impulse_Ns.uniform"),
        ({"push": {"impuls": 3}}, "push.impuls"),
        ({"controller": {"alpha": {"x": 1.5}}}, "controller.alpha.x"),
        ({"controller": {"alpha": {"w": 0.5}}}, "controller.alpha.w"),
        ({"controller": {"alpha": {"normal": [0.5, 0.1]}}}, "samples"),
        ({"controller": {"cam_enabled": [True, 1]}}, "controller.cam_enabled[1]"),
        ({"controller": {"kp": 0}}, "controller.kp"),
        ({"model": {"mass_scale": 3}}, "model.mass_scale"),
        (
            {"model": {"friction": {"normal": [1.0, -0.1]}}, "samples": 2},
            "model.friction.normal[1]",
        ),
        ({"support": ["double", "left"]}, "support[1]"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"samples": 4}, "samples"),
        ({"horizon_s": 1.0, "push": {"start_s": 0.95}}, "push.start_s"),
        ({"sweeps": 1}, "sweeps"),
    ],
)
def test_bad_configs_name_the_field(data, field):
    with pytest.raises(ConfigError) as e:
        sweep_config.load_sweep_config(data)
    assert e.value.field == field
    assert "\n" not in str(e.value)


def test_cli_bad_config_exit_2_one_line_no_files(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("push:\n  direction_deg: {min: 0, max: 90}\n")
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "push.direction_deg.num" in err[0]
    assert not out.exists()


def test_boundary_of_an_impulse_grid():
    df = pd.DataFrame(
        {
            "direction_deg": [0, 0, 0, 0, 90, 90, 90, 90],
            "impulse_Ns": [10, 20, 30, 40, 10, 20, 30, 40],
            # direction 0: an isolated recovery above the first failure does not count
            "recovered": [True, True, False, True, True, True, True, True],
        }
    )
    b = sweep.boundary(df, ["direction_deg"]).set_index("direction_deg")
    assert b.loc[0, "max_impulse_Ns"] == 20 and b.loc[0, "bracket_Ns"] == 30
    assert b.loc[90, "max_impulse_Ns"] == 40 and np.isnan(b.loc[90, "bracket_Ns"])


def test_progress_bar_on_a_terminal_and_lines_otherwise():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, lines = Tty(), []
    p = sweep.Progress(10, 2, lines.append, tty)
    p.update(4)
    p.update(4)
    text = tty.getvalue()
    assert "\r[" in text and "10/10 rollouts" in text and "rollouts/s" in text and "ETA" in text
    assert not lines
    p = sweep.Progress(10, 0, lines.append, io.StringIO())
    p.update(5)
    assert lines == [lines[0]] and lines[0].startswith("5/10 rollouts")


# --------------------------------------------------------------------------------------------
# Running


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> pd.DataFrame:
    """An uninterrupted run of SMALL (2 chunks of 2 rollouts)."""
    out = tmp_path_factory.mktemp("ref")
    return sweep.run_sweep(_cfg(), out, log=lambda m: None)


def test_results_table_columns_and_physics(reference):
    t = reference
    assert len(t) == 4 and t.case.tolist() == [0, 1, 2, 3]
    for col in (
        *sweep_config.PARAM_COLUMNS,
        "recovered",
        "margin",
        "status",
        "fall_time_s",
        "chunk",
    ):
        assert col in t.columns
    for col in ("cam_peak_x_Nms", "hip_torque_peak_Nm", "cop_margin_min_m", "seed"):
        assert col in t.columns
    assert t.chunk.tolist() == [0, 0, 1, 1]
    # 4 N s is recovered; 60 N s is not (0.2 s after the push the robot is still falling, or
    # already down); the verdict agrees with the margin's sign.
    small = t[t.impulse_Ns == 4.0]
    big = t[t.impulse_Ns == 60.0]
    assert small.recovered.all() and (small.status == "recovered").all()
    assert not big.recovered.any() and big.status.isin(["fell", "not_settled"]).all()
    assert ((t.margin > 0) == t.recovered).all()
    # A push from behind (0 deg) leans the robot forwards: the CoP moves towards the toes.
    assert (t.cop_margin_min_m < 0.1).all() and t.joint_limit_usage_max.between(0, 2).all()
    assert (t.opt_joint_usage_max <= t.joint_limit_usage_max).all()
    assert t.opt_speed_usage_max.between(0, 2).all()
    # The criteria's slacks say why: all positive where recovered, one <= 0 where fallen.
    slacks = t[[f"slack_{k}" for k in metrics.SLACK_NAMES]]
    assert (slacks[t.recovered] > 0).all().all()
    assert (slacks[t.status == "fell"].min(axis=1) <= 0).all()
    # 4 N s keeps the capture point inside the support area (0 < s_cap <= 1); 60 N s does not.
    assert small.capture_slack.between(0, 1, inclusive="right").all()
    assert (big.capture_slack < 0).all()


def test_curate_names_the_criterion_that_ended_each_run(reference, tmp_path):
    """sweeps/curate.py: per rollout the limiting criterion, per setting the failures by it."""
    src = tmp_path / "run"
    src.mkdir()
    reference.to_parquet(src / "results.parquet")
    (src / "meta.json").write_text(json.dumps({"config": {"name": "small"}, "config_hash": "h"}))
    load_script("curate").curate(src, tmp_path / "cur")
    rows = pd.read_csv(tmp_path / "cur" / "criteria.csv")
    assert len(rows) == len(reference) and set(rows.limiting) <= set(metrics.SLACK_NAMES)
    fell = rows[rows.status == "fell"]
    assert (fell[[f"slack_{k}" for k in metrics.SLACK_NAMES]].min(axis=1) <= 0).all()
    fail = pd.read_csv(tmp_path / "cur" / "failures.csv")
    keys = [c for c in fail.columns if c in sweep_config.PARAM_COLUMNS]
    assert fail.recovered_share.between(0, 1).all() and len(fail) == reference.groupby(keys).ngroups
    per_criterion = fail[[f"fell_{k}" for k in metrics.SLACK_NAMES]].sum(axis=1)
    assert per_criterion.sum() == (reference.status == "fell").sum()
    assert (fail.first_failure_Ns == 60.0).all() and (fail.max_recovered_Ns == 4.0).all()


def test_resume_after_a_crash_and_identical_results(tmp_path, reference, monkeypatch):
    out = tmp_path / "run"
    real = sweep.ChunkRunner.run
    calls = []

    def crash_on_second(self, df, chunk):
        calls.append(chunk.index)
        if len(calls) == 2:
            raise KeyboardInterrupt  # stands for kill -9 between chunks
        return real(self, df, chunk)

    monkeypatch.setattr(sweep.ChunkRunner, "run", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(_cfg(), out, log=lambda m: None)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_00000.parquet"]
    assert not (out / "results.parquet").exists()
    assert json.loads((out / "meta.json").read_text())["status"] == "interrupted"
    assert not (out / ".cam-push.lock").exists()
    monkeypatch.setattr(sweep.ChunkRunner, "run", real)
    logs = []
    table = sweep.run_sweep(_cfg(), out, log=logs.append)
    assert "1 chunks already done, 1 to run" in logs[0] and "padding" not in logs[0]
    pd.testing.assert_frame_equal(table, reference)
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), reference)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["config_hash"] == sweep_config.config_hash(_cfg())
    assert meta["n_rollouts"] == 4 and meta["versions"]["jax"] and meta["end"]
    assert (out / "stability.png").stat().st_size > 1000


def test_changed_config_is_refused_unless_fresh(tmp_path, reference, capsys):
    out = tmp_path / "run"
    sweep.run_sweep(_cfg(), out, log=lambda m: None)
    other = tmp_path / "other.yaml"
    data = json.loads(json.dumps(SMALL))
    data["push"]["impulse_Ns"] = [4.0, 50.0]
    import yaml

    other.write_text(yaml.safe_dump(data))
    assert cli.main(["sweep", str(other), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "different config" in err[0] and "--fresh" in err[0]
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), reference)
    assert cli.main(["sweep", str(other), "--out", str(out), "--fresh"]) == 0
    t = pd.read_parquet(out / "results.parquet")
    assert sorted(t.impulse_Ns.unique()) == [4.0, 50.0]


_SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from cam_push.studies import sweep, sweep_config
    from cam_push._cache import enable_compilation_cache
    enable_compilation_cache()
    assert len(jax.devices()) == 2, jax.devices()
    data = json.loads(sys.argv[1])
    cfg = sweep_config.load_sweep_config(data)
    a = sweep.run_sweep(cfg, sys.argv[2] + "/one", log=lambda m: None, devices=jax.devices()[:1])
    b = sweep.run_sweep(cfg, sys.argv[2] + "/two", log=lambda m: None)
    a.to_parquet(sys.argv[2] + "/one.parquet")
    b.to_parquet(sys.argv[2] + "/two.parquet")
    """
)


def test_sharded_over_two_host_devices_matches_unsharded(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run(
        [sys.executable, "-c", _SHARD_SCRIPT, json.dumps(SMALL), str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    one = pd.read_parquet(tmp_path / "one.parquet")
    two = pd.read_parquet(tmp_path / "two.parquet")
    assert len(two) == 4
    assert_same_table(one, two)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starts its daemons
def test_ray_backend_matches_default_backend(tmp_path, reference):
    out = tmp_path / "ray"
    table = sweep.run_sweep(_cfg(), out, log=lambda m: None, backend="ray")
    assert_same_table(table, reference)
    assert json.loads((out / "meta.json").read_text())["status"] == "complete"


# paper_ss: paper_ds's single-support variant (configs/README.md)
PAPER_SS = ["support=single_right", "push.impulse_Ns.min=5.0", "push.impulse_Ns.max=39.5"]


@pytest.mark.parametrize(
    ("name", "sets"),
    [
        ("quickstart", []),
        ("paper_ds", []),
        ("paper_ds", PAPER_SS),
        ("alpha_beta_grid", []),
        ("robustness", []),
    ],
)
def test_shipped_sweep_configs_validate(name, sets):
    root = Path(__file__).resolve().parent.parent
    path = config.apply_overrides(root / "configs" / f"{name}.yaml", sets)
    cfg = sweep_config.load_sweep_config(path)
    df = sweep_config.expand(cfg)
    assert len(df) == cfg.n_rollouts >= 24
    assert not df.duplicated([c for c in df.columns if c != "case"]).any()


# --------------------------------------------------------------------------------------------
# Provenance, chunk sizes, locks and interrupts (the SMALL shape: cached compiles)


def _write_cfg(tmp_path, **over) -> Path:
    import yaml

    data = json.loads(json.dumps(SMALL))
    data.update(over)
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _other_code(monkeypatch, commit="f" * 40):
    """Make this process look like another code version (a new commit)."""
    from cam_push.studies import provenance

    real = provenance.code_version
    monkeypatch.setattr(provenance, "code_version", lambda: real() | {"commit": commit})


def _count_chunk_runs(monkeypatch) -> list:
    calls = []
    real = sweep.ChunkRunner.run

    def run(self, df, chunk):
        calls.append(chunk.index)
        return real(self, df, chunk)

    monkeypatch.setattr(sweep.ChunkRunner, "run", run)
    return calls


def test_chunks_record_provenance_and_other_code_is_refused(tmp_path, monkeypatch, capsys):
    """A rerun after a code change (here: another commit) never labels old rows as new: it is
    refused with one line that says how to proceed; --fresh recomputes every chunk."""
    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    cfg, out = _write_cfg(tmp_path), tmp_path / "run"
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    here = provenance.record()
    for f in [*sorted((out / "chunks").iterdir()), out / "results.parquet"]:
        rec = _files.read_provenance(f)
        assert provenance.difference(rec, here) is None
        assert rec["code"]["source_digest"] == here["code"]["source_digest"]
        assert rec["device"]["kind"] and rec["precision"]["dtype"] == "float64"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["provenance"]["code"] == here["code"] and meta["status"] == "complete"
    before = pd.read_parquet(out / "results.parquet")
    capsys.readouterr()

    _other_code(monkeypatch)
    calls = _count_chunk_runs(monkeypatch)
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 of 2 chunks computed by other code" in err[0], err
    assert "commit" in err[0] and "--fresh" in err[0] and not calls
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), before)
    assert cli.main(["sweep", str(cfg), "--out", str(out), "--fresh"]) == 0
    assert sorted(calls) == [0, 1]
    rec = _files.read_provenance(out / "chunks" / "chunk_00000.parquet")
    assert rec["code"]["commit"] == "f" * 40
    # --fresh recomputes even when nothing changed
    calls.clear()
    assert cli.main(["sweep", str(cfg), "--out", str(out), "--fresh"]) == 0
    assert sorted(calls) == [0, 1]
    # chunks without any provenance (written by older code) are refused too
    chunk = out / "chunks" / "chunk_00001.parquet"
    pd.read_parquet(chunk).to_parquet(chunk, index=False)
    capsys.readouterr()
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 2
    assert "1 of 2 chunks computed by other code (unknown code" in capsys.readouterr().err


def test_chunks_are_sized_to_the_work():
    def plan(n, batch_size, multiple=1):
        df = pd.DataFrame({"case": np.arange(n), "support": "double", "cam_enabled": False})
        return sweep.plan_chunks(df, batch_size, multiple)

    (c,) = plan(2, 96)
    assert len(c.cases) == 2 and c.batch == 2  # not padded to 96
    assert [(len(c.cases), c.batch) for c in plan(100, 96)] == [(50, 50), (50, 50)]
    assert [(len(c.cases), c.batch) for c in plan(101, 96)] == [(51, 51), (50, 51)]
    four = plan(101, 96, multiple=4)  # sharded over 4 devices: a multiple of 4
    assert [c.batch for c in four] == [52, 52]
    assert [c.cases.tolist() for c in four] == [c.cases.tolist() for c in plan(101, 96)]
    assert sweep.simulated_rollouts(50, 1, cpu=True) == 64  # CPU blocks of 16
    assert sweep.simulated_rollouts(30, 2, cpu=True) == 30 and sweep.simulated_rollouts(50) == 50


def test_the_log_states_the_padding(tmp_path):
    logs = []
    two = _cfg(batch_size=96, push={"direction_deg": 0.0})  # 2 rollouts
    sweep.run_sweep(two, tmp_path / "two", log=logs.append)
    assert "2 rollouts in 1 chunks of <= 2 (batch_size 96)" in logs[0]
    assert "padding" not in logs[0]
    logs.clear()
    three = _cfg(push={"direction_deg": 0.0, "impulse_Ns": [4.0, 30.0, 60.0]})  # batch_size 2
    t = sweep.run_sweep(three, tmp_path / "three", log=logs.append)
    assert "3 rollouts in 2 chunks of <= 2" in logs[0]
    assert "they simulate 4 for 3 (1 padding rollouts" in logs[0], logs[0]
    assert len(t) == 3 and t.case.tolist() == [0, 1, 2]


def test_a_missing_fall_time_is_nan(reference):
    fell = reference.status == "fell"
    assert reference.loc[~fell, "fall_time_s"].isna().all()
    assert np.isfinite(reference.loc[fell, "fall_time_s"]).all()
    assert not np.isinf(reference.fall_time_s).any()


def test_a_second_run_into_a_locked_folder_exits_at_once(tmp_path, capsys, monkeypatch):
    """Another live run holds the folder: exit 2, one line, nothing computed; --fresh does not
    discard what that run is writing."""
    cfg, out = _write_cfg(tmp_path), tmp_path / "run"
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    before = sorted(p.name for p in (out / "chunks").iterdir())
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = out / ".cam-push.lock"
        lock.write_text(json.dumps({"pid": other.pid, "host": os.uname().nodename}))
        calls = _count_chunk_runs(monkeypatch)
        capsys.readouterr()
        for extra in ([], ["--fresh"]):
            assert cli.main(["sweep", str(cfg), "--out", str(out), *extra]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"in use by cam-push (pid {other.pid}" in err[0], err
        assert not calls and sorted(p.name for p in (out / "chunks").iterdir()) == before
        assert lock.exists()  # still the other run's
    finally:
        other.kill()
        other.wait()
    # That run is gone (kill -9 leaves its lock): the next run takes the folder over.
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    assert "is gone; taking over" in capsys.readouterr().err
    assert not (out / ".cam-push.lock").exists()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_sweep_exits_cleanly_and_resumes(tmp_path, capsys, monkeypatch, signum):
    """SIGINT / SIGTERM between chunks: one line, exit 130 / 143, meta status interrupted, the
    lock released; the same command resumes."""
    cfg, out = _write_cfg(tmp_path), tmp_path / "run"
    real = sweep.ChunkRunner.run

    def signal_on_second(self, df, chunk):
        if chunk.index == 1:
            os.kill(os.getpid(), signum)  # the CLI's handler raises here
        return real(self, df, chunk)

    monkeypatch.setattr(sweep.ChunkRunner, "run", signal_on_second)
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 128 + signum
    err = capsys.readouterr().err.strip().splitlines()
    name = signal.Signals(signum).name
    assert err[-1] == f"cam-push: interrupted ({name}); rerun the same command to resume", err
    assert "Traceback" not in "\n".join(err)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "interrupted" and meta["end"]
    assert [p.name for p in (out / "chunks").iterdir()] == ["chunk_00000.parquet"]
    assert not (out / ".cam-push.lock").exists()
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers
    monkeypatch.setattr(sweep.ChunkRunner, "run", real)
    assert cli.main(["sweep", str(cfg), "--out", str(out)]) == 0
    assert "1 chunks already done, 1 to run" in capsys.readouterr().err


def test_ctrl_c_in_a_real_process_leaves_no_traceback(tmp_path):
    """A real SIGINT to ``cam-push sweep`` (while it compiles): exit 130, one line, no
    traceback, meta status interrupted, resumable."""
    cfg, out = _write_cfg(tmp_path), tmp_path / "run"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.Popen(
        [sys.executable, "-m", "cam_push.cli", "sweep", str(cfg), "--out", str(out)],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.monotonic() + 120
    while not (out / "meta.json").exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)  # into the tracing and compiling of the first chunk
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(
        "cam-push: interrupted (SIGINT)"
    )
    assert json.loads((out / "meta.json").read_text())["status"] == "interrupted"
    assert not (out / ".cam-push.lock").exists()
