"""The command line: bad input is one line with exit status 2 and no files; a good run writes
summary, trajectory and figure."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest
import yaml

from cam_push import cli


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "cam_push.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


# (config text, the field its one-line error names)
BAD_CONFIGS = [
    ("push:\n  impulse_Ns: -3\n", "push.impulse_Ns"),
    ("push:\n  impuls: 3\n", "push.impuls"),
    ("controller:\n  alpha: {x: 1.5}\n", "controller.alpha.x"),
    ("horizon_s: fast\n", "horizon_s"),
    ("support: triple\n", "support"),
    ("controller:\n  cam_enabled: 1\n", "controller.cam_enabled"),
    ("horizon_s: 3\npush: {start_s: 2.9, duration_s: 0.435}\n", "push.start_s"),
    ("push:\n  impulse_Ns: 3\npush:\n  impulse_Ns: 4\n", "push"),
]


@pytest.mark.parametrize(("text", "field"), BAD_CONFIGS)
def test_bad_config_one_line_exit_2_no_files(tmp_path, capsys, text, field):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    out = tmp_path / "out"
    rc = cli.main(["simulate", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and lines[0].startswith("cam-push: error:")
    assert not out.exists()


def test_bad_config_in_a_real_process_is_one_line_exit_2_no_traceback(tmp_path):
    """``python -m cam_push.cli`` as a user runs it: exit status 2, one line on stderr (nothing
    from the imports before it), no traceback, no files."""
    text, field = BAD_CONFIGS[0]
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    out = tmp_path / "out"
    p = _cli("simulate", str(cfg), "--out", str(out))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in p.stderr
    assert not out.exists()


def test_missing_config_file(tmp_path, capsys):
    rc = cli.main(["simulate", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


RUN = "name: t\nhorizon_s: 1.5\npush: {start_s: 0.3, impulse_Ns: 5.0, duration_s: 0.1}\n"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """One ``cam-push simulate`` run (CAM off, 1.5 s): its output folder."""
    tmp = tmp_path_factory.mktemp("simulate")
    cfg = tmp / "run.yaml"
    cfg.write_text(RUN)
    out = tmp / "out"
    assert cli.main(["simulate", str(cfg), "--out", str(out)]) == 0
    return out


def test_simulate_writes_summary_trajectory_figure(simulated):
    out = simulated
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recovered"] is True and summary["status"] == "recovered"
    assert summary["margin"] > 0 and summary["fall_time_s"] is None
    assert summary["config"]["push"]["impulse_Ns"] == 5.0
    df = pd.read_parquet(out / "trajectory.parquet")
    assert len(df) == 1500
    for col in ("t", "com_x", "com_y", "com_z", "cop_x", "cop_y", "pelvis_height"):
        assert col in df
    for part in ("tau_ankle", "tau_hip", "tau_v"):
        assert {f"{part}_{a}" for a in "xyz"} <= set(df.columns)
    assert (out / "run.png").read_bytes()[:4] == b"\x89PNG"


def test_simulate_runs_of_one_static_config_share_one_compiled_rollout(simulated):
    """A second ``simulate.run`` with only the push changed reuses the simulator and rollout of
    the first (no new trace) and returns that push's run, not the cached one's."""
    from cam_push.studies import config, simulate

    cfg = config.load_config(yaml.safe_load(RUN))
    first, df1, _ = simulate.run(cfg)  # the module's `simulated` run built this config's rollout
    hits = simulate._simulator.cache_info().hits
    harder = dataclasses.replace(cfg, push=dataclasses.replace(cfg.push, impulse_Ns=8.0))
    second, df2, _ = simulate.run(harder)
    assert simulate._simulator.cache_info().hits == hits + 1
    assert second["config"]["push"]["impulse_Ns"] == 8.0
    assert second["peak_force_N"] == pytest.approx(8.0 / 5.0 * first["peak_force_N"])
    push_1, push_2 = (np.hypot(d.push_fx, d.push_fy).max() for d in (df1, df2))
    assert push_2 == pytest.approx(8.0 / 5.0 * push_1, rel=1e-6)
    assert second["margin"] < first["margin"]
    # the first config again: the same run as before, bit for bit
    again, df3, _ = simulate.run(cfg)
    assert again["margin"] == first["margin"]
    pd.testing.assert_frame_equal(df3, df1, check_exact=True)


def _strict_json(path):
    """The file's JSON, read as strict readers do (no NaN / Infinity)."""

    def refuse(name):
        raise ValueError(f"{path}: non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_a_command_leaves_the_process_precision_as_it_was(capsys):
    """cli.main traces at full matmul precision for its command only: after it the process's
    setting is what it was (a global setting would change every program traced later)."""
    before = jax.config.jax_default_matmul_precision
    jax.config.update("jax_default_matmul_precision", None)
    try:
        assert cli.main(["model"]) == 0
        assert jax.config.jax_default_matmul_precision is None
    finally:
        jax.config.update("jax_default_matmul_precision", before)
    assert json.loads(capsys.readouterr().out)


def test_simulate_records_provenance(simulated):
    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    summary = _strict_json(simulated / "summary.json")
    rec = summary["provenance"]
    assert provenance.difference(rec, provenance.record()) is None
    code = rec["code"]
    assert code["package_version"] and len(code["source_digest"]) == 16
    assert code["commit"] is None or (len(code["commit"]) == 40 and code["dirty"] in (True, False))
    assert rec["versions"]["jax"] and rec["versions"]["mujoco"]
    assert rec["precision"] == {"dtype": "float64", "matmul": "highest"}
    assert rec["device"]["kind"] and rec["device"]["count"] >= 1
    assert _files.read_provenance(simulated / "trajectory.parquet") == rec


def test_non_finite_numbers_are_null_in_strict_json(simulated, tmp_path):
    """A diverged run's NaN margin is written as null, with the status that says why."""
    from cam_push.studies import simulate

    summary = json.loads((simulated / "summary.json").read_text())
    df = pd.read_parquet(simulated / "trajectory.parquet")
    bad = summary | {"margin": float("nan"), "status": "diverged", "cam_peak_x_Nms": float("inf")}
    simulate.write_outputs(tmp_path, bad, df, summary["support_polygon_m"])
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    back = _strict_json(tmp_path / "summary.json")
    assert back["margin"] is None and back["cam_peak_x_Nms"] is None
    assert back["status"] == "diverged" and back["fall_time_s"] is None


def test_trajectory_columns_carry_units(simulated):
    import pyarrow.parquet as pq

    from cam_push.studies import simulate

    schema = pq.read_schema(simulated / "trajectory.parquet")
    units = {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in schema}
    assert all(units.values()), [k for k, v in units.items() if not v]
    expected = {
        "t": "s",
        "com_x": "m",
        "com_vel_y": "m/s",
        "l_meas_z": "N m s",
        "tau_ankle_x": "N m",
        "push_fx": "N",
        "phase_y": "code",
        "qp_iterations": "count",
        "qpos_2": "m",
        "qpos_3": "1",
        "qpos_7": "rad",
    }
    assert {k: units[k] for k in expected} == expected
    assert simulate.column_unit("com_vel_x") == "m/s"


def test_cam_reference_columns_are_zero_with_cam_off(simulated):
    import numpy as np

    from cam_push.sim import summary as rollout_summary
    from cam_push.studies import simulate

    t = 5
    shapes = {"cop": 2, "qpos": 9, "w_des": 6, "wrench": 12, "tau": 4, "qvel": 8}
    flat = {"t", "pelvis_height", "contact_fz", "f_vz", "qp_status", "qp_iterations"}
    flat |= {"motion_qp_iterations"}
    rec = rollout_summary.Record(
        **{
            f: np.ones(t) if f in flat else np.ones((t, shapes.get(f, 3)))
            for f in rollout_summary.Record._fields
        }
    )
    cam = [f"{c}{a}" for c in simulate.CAM_REFERENCE_COLUMNS for a in "xyz"]
    on, off = simulate.trajectory_frame(rec, True), simulate.trajectory_frame(rec, False)
    assert (on[cam] == 1).all().all() and (off[cam] == 0).all().all()
    rest = [c for c in on.columns if c not in cam]
    pd.testing.assert_frame_equal(on[rest], off[rest])
    df = pd.read_parquet(simulated / "trajectory.parquet")  # the CLI's run, CAM off
    assert (df[cam] == 0).all().all()


@pytest.mark.parametrize("command", ["simulate", "sweep", "region", "tune", "grad"])
def test_an_unusable_out_is_refused_before_any_computation(tmp_path, capsys, command):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("horizon_s: 1.5\n" if command != "tune" else "iterations: 1\n")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out, why in (("/proc/x", "cannot create /proc/x"), (blocker / "sub", "cannot create")):
        assert cli.main([command, str(cfg), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"cam-push: error: --out: {why}"), err
    assert not (tmp_path / "file" / "sub").exists()


def test_an_existing_but_unwritable_out_is_refused(tmp_path, capsys):
    """/sys/kernel: a folder that even root cannot write into."""
    import os
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(dir="/sys/kernel")
    except OSError:
        pass
    else:  # writable (or absent and created?): no test here
        os.close(fd)
        os.unlink(probe)
        pytest.skip("/sys/kernel is writable here")
    if not os.path.isdir("/sys/kernel"):
        pytest.skip("no /sys/kernel here")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("horizon_s: 1.5\n")
    assert cli.main(["simulate", str(cfg), "--out", "/sys/kernel"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cam-push: error: --out: cannot write into /sys/kernel (Permission denied)"]


def test_a_warning_is_one_line_beside_the_error(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("horizon_s: 1.5\ncontroller: {alpha: 0.5}\n")
    assert cli.main(["simulate", str(cfg), "--out", "/proc/x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "cam-push: warning: controller.alpha: has no effect with controller.cam_enabled false "
        "(it acts through the CAM hip strategy)",
        "cam-push: error: --out: cannot create /proc/x (No such file or directory)",
    ]


def test_a_locked_out_is_refused_at_once(tmp_path, capsys, monkeypatch):
    import os

    from cam_push.studies import simulate

    out = tmp_path / "out"
    out.mkdir()
    (out / ".cam-push.lock").write_text(json.dumps({"pid": os.getppid(), "host": os.uname()[1]}))
    monkeypatch.setattr(simulate, "run", lambda cfg: pytest.fail("simulated despite the lock"))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("horizon_s: 1.5\n")
    assert cli.main(["simulate", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"is in use by cam-push (pid {os.getppid()}" in err[0], err


def test_help_describes_every_command_with_an_example(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "The ``cam-push``" not in text and "provenance" in text
    for name, example in cli.EXAMPLES.items():
        assert f"  {example}" in text
        with pytest.raises(SystemExit):
            cli.main([name, "--help"])
        sub = capsys.readouterr().out
        assert f"example:\n  {example}" in sub, name


def test_version(capsys):
    from cam_push import __version__

    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"cam-push {__version__}")


def test_model_check_exits_non_zero_when_it_fails(capsys):
    assert cli.main(["model", "--check"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert (
        facts["check"]["passed"] is True
        and "0.9 x its start height" in (facts["check"]["criterion"])
    )
    # no pelvis rises 50 %: the check must fail
    assert cli.main(["model", "--check", "--min-height-share", "1.5"]) == 1
    out = capsys.readouterr()
    assert json.loads(out.out)["check"]["passed"] is False
    err = out.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cam-push: model check failed: stand: pelvis")


def test_the_warp_notice_is_silenced_and_nothing_else():
    from cam_push import _quiet

    p = subprocess.run(
        [sys.executable, "-c", "import cam_push.sim.rollout; print('imported')"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0 and p.stdout == "imported\n", p.stdout + p.stderr
    assert "warp" not in p.stderr.lower()
    text = "Failed to import warp: No module named 'warp'\nFailed to import mujoco_warp: boom\n"
    assert _quiet.filter_notice(text) == "Failed to import mujoco_warp: boom\n"


@pytest.mark.parametrize("share", ["0", "2", "nan", "high"])
def test_model_check_share_out_of_range_is_one_line_exit_2(capsys, share):
    assert cli.main(["model", "--check", "--min-height-share", share]) == 2
    out = capsys.readouterr()
    assert out.out == ""
    assert out.err.strip() == (
        f"cam-push: error: model --min-height-share: must be a number in (0, 2), got {share}"
    )


def test_a_bad_gpu_determinism_setting_is_one_line_exit_2(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("CAM_PUSH_GPU_DETERMINISTIC", "yes")
    assert cli.main(["simulate", "configs/simulate.yaml", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cam-push: error: CAM_PUSH_GPU_DETERMINISTIC: must be 0 or 1, got 'yes'"]
    assert not (tmp_path / "o").exists()
