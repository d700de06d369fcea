"""Videos of rollouts (cam_push.sim.video): a short rollout rendered to an H.264 MP4 of the
simulated length whose frames change, ``--video`` leaving summary.json byte-identical, the
side-by-side ``cam-push video`` of two runs, one-line errors with exit status 2 (bad input, no
OpenGL).

Rendering runs in child processes (``python -m cam_push.cli``): ``mujoco`` takes its OpenGL
backend when it is imported, and this process imported it before any backend was chosen.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cam_push import cli
from cam_push.sim import video

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")

HORIZON_S = 0.6
FPS = 20
W, H = 320, 240
RUN_YAML = (
    "name: {name}\nhorizon_s: 0.6\npush: {{start_s: 0.2, impulse_Ns: 8.0, duration_s: 0.1}}\n"
    "controller: {{cam_enabled: {cam}}}\n"
)
SIZE = ["--fps", str(FPS), "--width", str(W), "--height", str(H)]


def _cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "cam_push.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )


def _errors(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("cam-push: error:")]


def _read_mp4(path):
    """(metadata, frames (N, H, W, 3) uint8) of an MP4, through imageio-ffmpeg's ffmpeg."""
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen])
    return meta, frames


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same short CAM-off rollout without and with --video, and the CAM-on one with it."""
    root = tmp_path_factory.mktemp("video")
    out = {}
    for key, cam, extra in (
        ("plain", "false", []),
        ("video", "false", ["--video", *SIZE]),
        ("cam", "true", ["--video", *SIZE]),
    ):
        cfg = root / f"{key}.yaml"
        cfg.write_text(RUN_YAML.format(name=f"run_{cam}", cam=cam))
        p = _cli("simulate", str(cfg), "--out", str(root / key), *extra)
        assert p.returncode == 0, p.stderr
        out[key] = root / key
        out[f"{key}_log"] = p.stderr
    return out


# --------------------------------------------------------------------------- pure parts


def test_frame_times_are_real_time():
    t = video.frame_times(3.0, 30)
    assert len(t) == 90 and t[0] == 0.0 and t[-1] == pytest.approx(89 / 30)
    assert len(video.frame_times(0.6, 20)) == 12
    clip = _synthetic_clip(n=600)
    rows = video.frame_rows(clip, np.array([0.0, 0.1, 0.6, 5.0]))
    # row i holds the state at t_i + 1 ms; a time past the end holds the last row
    assert rows.tolist() == [0, 99, 599, 599]


def _synthetic_clip(n=1000, dt=1e-3) -> video.Clip:
    t = np.arange(n) * dt
    force = np.zeros((n, 3))
    on = (t >= 0.3) & (t <= 0.4)
    force[on, 0] = 100.0 * np.sin(np.pi * (t[on] - 0.3) / 0.1)
    phase = np.zeros((n, 3), int)
    phase[(t >= 0.35) & (t < 0.5), 1] = 1
    phase[(t >= 0.5) & (t < 0.6), 1] = 2
    phase[(t >= 0.6) & (t < 0.8), 1] = 3
    return video.Clip(
        label="synthetic",
        t=t,
        qpos=np.zeros((n, 34)),
        push_force=force,
        phase=phase,
        status="recovered",
        verdict=video.verdict_text("recovered", 0.5),
    )


def test_key_frames_before_push_phases_end():
    moments = video.key_frames(_synthetic_clip())
    captions = [c for c, _ in moments]
    assert captions == [
        "before the push",
        "push (peak force)",
        "phase 1 (y)",
        "phase 2 (y)",
        "recovered",
    ]
    times = dict(moments)
    assert times["before the push"] == pytest.approx(0.1, abs=2e-3)
    assert times["push (peak force)"] == pytest.approx(0.351, abs=2e-3)
    assert times["phase 1 (y)"] == pytest.approx(0.425, abs=2e-3)
    assert times["phase 2 (y)"] == pytest.approx(0.55, abs=2e-3)
    assert times["recovered"] == pytest.approx(1.0)
    assert all(isinstance(t, float) for _, t in moments)


def test_verdict_text_and_camera():
    assert video.verdict_text("recovered", 0.79166) == "recovered (margin 0.792)"
    assert video.verdict_text("fell", -0.4, 2.314) == "fell at 2.31 s (margin -0.400)"
    # pushes from opposite sides get the same view
    assert video.camera_azimuth_deg(0.0) == video.camera_azimuth_deg(180.0)
    assert len(video.PHASE_LABELS) == 4


@pytest.mark.parametrize(
    ("kw", "field"),
    [({"fps": 0}, "fps"), ({"width": 321}, "width"), ({"height": 20}, "height")],
)
def test_settings_name_the_field_and_range(kw, field):
    with pytest.raises(ValueError, match=rf"^{field}: must be .*in \[\d+, \d+\], got"):
        video.VideoSettings(**kw)


def test_select_gl_takes_the_first_backend_that_renders(monkeypatch):
    monkeypatch.delitem(sys.modules, "mujoco")  # as before mujoco is imported
    monkeypatch.setenv("MUJOCO_GL", "")  # not set (and restored after the test)
    tried = []

    def probe(backend):
        tried.append(backend)
        return None if backend == "osmesa" else "Cannot initialize a EGL device display."

    monkeypatch.setattr(video, "_probe", probe)
    assert video.select_gl() == "osmesa"
    assert tried == ["egl", "osmesa"] and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.setenv("MUJOCO_GL", "")
    monkeypatch.setattr(video, "_probe", lambda backend: f"{backend} is missing")
    with pytest.raises(video.RenderError) as e:
        video.select_gl()
    msg = str(e.value)
    assert "\n" not in msg and "MUJOCO_GL=egl" in msg and "MUJOCO_GL=osmesa" in msg
    # mujoco, imported next for the simulation, must not load the broken backend
    assert os.environ["MUJOCO_GL"] == "disable"
    # MUJOCO_GL set by the user: that backend alone is tried
    monkeypatch.setattr(video, "_probe", probe)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    tried.clear()
    with pytest.raises(video.RenderError, match="MUJOCO_GL=egl: Cannot initialize"):
        video.select_gl()
    assert tried == ["egl"]


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--fps", "0"], "--fps"),
        (["--fps", "fast"], "--fps"),
        (["--width", "333"], "--width"),
        (["--height", "4000"], "--height"),
    ],
)
def test_bad_video_option_one_line_exit_2_no_files(tmp_path, capsys, args, field):
    cfg = tmp_path / "run.yaml"
    cfg.write_text(RUN_YAML.format(name="t", cam="false"))
    out = tmp_path / "out"
    assert cli.main(["simulate", str(cfg), "--out", str(out), "--video", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"cam-push: error: {field}: must be")
    assert "[" in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_video_of_a_directory_that_is_no_run(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "x.mp4"
    assert cli.main(["video", str(tmp_path / "empty"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a run directory" in err[0] and "summary.json" in err[0]
    assert cli.main(["video", str(tmp_path / "empty"), "--out", str(tmp_path / "x.avi")]) == 2
    assert "--out: must be a file name ending in .mp4" in capsys.readouterr().err
    assert not out.exists()


def test_reproduce_fig3_has_no_video(tmp_path, capsys):
    assert cli.main(["reproduce", "fig3", "--out", str(tmp_path / "o"), "--video"]) == 2
    assert "--video: only exp1 and exp2" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- rendering


def test_simulate_video_is_h264_of_the_simulated_length(runs):
    path = runs["video"] / "run.mp4"
    meta, frames = _read_mp4(path)
    assert meta["codec"] == "h264" and meta["fps"] == FPS
    assert tuple(meta["size"]) == (W, H)
    n = round(HORIZON_S * FPS)
    assert len(frames) == n
    assert abs(meta["duration"] - HORIZON_S) <= 1.0 / FPS
    assert imageio_ffmpeg.count_frames_and_secs(str(path))[0] == n
    # The picture changes, not only the overlay (top rows): the push arrow comes and goes.
    body = frames[:, H // 3 :].astype(int)
    assert np.abs(body - body[0]).max(axis=(1, 2, 3)).max() > 60
    assert "frames/s" in runs["video_log"]


def test_video_leaves_summary_and_trajectory_unchanged(runs):
    plain, rendered = runs["plain"], runs["video"]
    assert (plain / "summary.json").read_bytes() == (rendered / "summary.json").read_bytes()
    pd.testing.assert_frame_equal(
        pd.read_parquet(plain / "trajectory.parquet"),
        pd.read_parquet(rendered / "trajectory.parquet"),
    )
    assert not (plain / "run.mp4").exists()


def test_side_by_side_video_of_two_runs_is_labelled(runs, tmp_path):
    out = tmp_path / "off_vs_on.mp4"
    p = _cli(
        "video",
        str(runs["plain"]),
        str(runs["cam"]),
        "--out",
        str(out),
        "--label",
        "CAM off",
        "--label",
        "CAM on",
        *SIZE,
    )
    assert p.returncode == 0, p.stderr
    assert "simulating" not in p.stderr  # rendered from the run directories
    meta, frames = _read_mp4(out)
    assert meta["codec"] == "h264" and tuple(meta["size"]) == (2 * W, H)
    assert len(frames) == round(HORIZON_S * FPS)
    # Each half carries its own overlay in its top-left corner: white text on a box that
    # darkens the sky (seen bare in the top-right corner).
    for k in range(2):
        corner = frames[0, : H // 12, k * W : k * W + W // 4].astype(int)
        sky = frames[0, : H // 12, (k + 1) * W - W // 8 : (k + 1) * W].astype(int)
        assert corner.mean() < sky.mean() - 50 and corner.max() > 200
    assert "CAM off | CAM on" in p.stderr


def test_no_usable_opengl_one_line_exit_2_results_written(tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text(RUN_YAML.format(name="t", cam="false"))
    out = tmp_path / "out"
    # An EGL device that does not exist: MuJoCo's EGL backend cannot start.
    env = {**os.environ, "MUJOCO_GL": "egl", "MUJOCO_EGL_DEVICE_ID": "99"}
    p = _cli("simulate", str(cfg), "--out", str(out), "--video", *SIZE, env=env)
    assert p.returncode == 2
    errors = _errors(p.stderr)
    assert len(errors) == 1 and "no usable OpenGL" in errors[0] and "MUJOCO_GL=egl" in errors[0]
    assert "Traceback" not in p.stderr
    for name in ("summary.json", "trajectory.parquet", "run.png"):
        assert (out / name).is_file()
    assert not (out / "run.mp4").exists()
