"""The command line: bad input is one line with exit status 2 and no files; a good run writes
summary, trajectory and figure."""

from __future__ import annotations

import json
import subprocess
import sys

import pandas as pd
import pytest

from cam_push import cli


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "cam_push.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("push:\n  impulse_Ns: -3\n", "push.impulse_Ns"),
        ("push:\n  impuls: 3\n", "push.impuls"),
        ("controller:\n  alpha: {x: 1.5}\n", "controller.alpha.x"),
        ("horizon_s: fast\n", "horizon_s"),
        ("support: triple\n", "support"),
        ("controller:\n  cam_enabled: 1\n", "controller.cam_enabled"),
    ],
)
def test_bad_config_one_line_exit_2_no_files(tmp_path, text, field):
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


def test_simulate_writes_summary_trajectory_figure(tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text(
        "name: t\nhorizon_s: 1.5\npush: {start_s: 0.3, impulse_Ns: 5.0, duration_s: 0.1}\n"
    )
    out = tmp_path / "out"
    assert cli.main(["simulate", str(cfg), "--out", str(out)]) == 0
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
