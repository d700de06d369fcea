"""Videos of finished rollouts: ``cam-push simulate ... --video``, ``cam-push video RUN ...``.

A run's 1 kHz trajectory (``trajectory.parquet``: ``qpos_0 .. qpos_{nq-1}``, the push force
``push_f{x,y,z}``, the CAM reference phases ``phase_{x,y,z}``) and its ``summary.json`` hold all
that a video shows, so a video is made from a finished run directory without simulating again,
and rendering never touches the physics.

* Time: frame ``k`` shows the run at ``t = k / fps`` s, and a run of ``horizon_s`` gives
  ``round(horizon_s * fps)`` frames, so the video plays in real time (its length is the
  simulated time). Row ``i`` of a trajectory holds the state at the end of step ``i``
  (``t_i + dt``) and the push force during it; a frame shows the row whose end is nearest.
* Picture: MuJoCo's own renderer (``mujoco.Renderer``, offscreen) draws the TORO model with a
  visual-only chequered floor (0.5 m squares, translucent: the model's only contacts are the
  soles', so a fallen robot sinks through it), a sky and a directional light (``render_model``;
  the kinematic tree is the physics model's). The camera tracks the robot's centre of mass from
  ``CAMERA_DISTANCE_M`` away, so the whole robot stays in view standing or fallen, and looks
  across the push (``camera_azimuth_deg``). World frame: z up, x forward at the keyframes.
* The push: an arrow (a scene geom) whose tip is the push point and whose direction is the push
  force's, ``ARROW_M_PER_N`` m long per N (at most ``ARROW_MAX_M``), drawn while the force is
  non-zero.
* Overlay: the run's label, the time (s), the CAM reference phase per axis (0 idle,
  1 generation, 2 reduction, 3 posture recovery; ``cam_push.control.cam_reference``), the push force
  while it acts (N) and the run's verdict.
* Encoding: H.264 (libx264, yuv420p) in an MP4, through ``imageio-ffmpeg``'s bundled ffmpeg.

OpenGL: ``mujoco`` reads ``MUJOCO_GL`` once, when it is imported. ``select_gl`` runs before that
import and chooses the backend: ``MUJOCO_GL`` if set, else EGL, else OSMesa, each tried by
rendering a tiny scene in a child process; the command line calls it before anything imports
``mujoco``. Nothing here changes a simulation: the renderer reads recorded ``qpos`` only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "ARROW_M_PER_N",
    "CAMERA_DISTANCE_M",
    "GL_BACKENDS",
    "PHASE_LABELS",
    "Clip",
    "RenderError",
    "RunRenderer",
    "VideoSettings",
    "camera_azimuth_deg",
    "clip_from_outputs",
    "frame_rows",
    "frame_times",
    "key_frames",
    "load_clip",
    "render_model",
    "select_gl",
    "verdict_text",
    "write_frame_strip",
    "write_video",
]

GL_BACKENDS = ("egl", "osmesa")  # tried in this order when MUJOCO_GL is not set
ARROW_M_PER_N = 0.01  # m of arrow per N of push force (65 N -> 0.65 m), up to ARROW_MAX_M
ARROW_MAX_M = 1.2
ARROW_WIDTH_M = 0.04
CAMERA_DISTANCE_M = 3.2  # from the tracked point; TORO's fovy of 45 deg sees 1.3 m above and
# below it, and 1.8 m to either side at 4:3, so the robot is in view standing or lying
CAMERA_ELEVATION_DEG = -12.0
# The model's only contacts are sole-floor pairs, so a fallen robot sinks through the floor and
# hangs from its soles: a translucent floor keeps it in view. The tracked height is the CoM's,
# clipped to LOOKAT_Z_M: down to -0.4 m the camera (0.67 m above it) stays above the floor.
LOOKAT_Z_M = (-0.4, 0.9)
FLOOR_ALPHA = 0.55
# The CAM reference's phases (cam_push.control.cam_reference: IDLE, GENERATION, REDUCTION,
# POSTURE_RECOVERY), as the overlay writes them.
PHASE_LABELS = ("idle", "1 generation", "2 reduction", "3 recovery")
ARROW_RGBA = (0.9, 0.15, 0.1, 1.0)
_PROBE = (
    "import mujoco\n"
    "r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 16, 16)\n"
    "r.render()\n"
)


class RenderError(Exception):
    """Rendering is impossible here (no usable OpenGL) or failed; ``str(e)`` is one line."""


# --------------------------------------------------------------------------- OpenGL backend


def _probe(backend: str, timeout_s: float = 120.0) -> str | None:
    """Render a 16 x 16 empty scene with ``MUJOCO_GL=backend`` in a child process: ``None`` if
    that works, else the child's last line of error (one line)."""
    env = {**os.environ, "MUJOCO_GL": backend}
    try:
        p = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired:
        return f"no answer in {timeout_s:g} s"
    if p.returncode == 0:
        return None
    lines = [ln.strip() for ln in p.stderr.splitlines() if ln.strip()]
    return (lines[-1] if lines else f"exit status {p.returncode}")[:200]


def select_gl() -> str:
    """Choose the OpenGL backend of ``mujoco.Renderer``, set ``MUJOCO_GL`` to it, return it.

    ``MUJOCO_GL`` if set (checked like the others), else the first of ``GL_BACKENDS`` (EGL,
    OSMesa) that renders. Call it before ``mujoco`` is imported: ``mujoco`` takes its backend
    once, at import. If ``mujoco`` is already imported, this returns the backend it took
    (``glfw`` when ``MUJOCO_GL`` was not set) without trying anything.

    Raises:
        RenderError: no backend renders (a one-line message naming each backend's error).
            ``MUJOCO_GL`` is then set to ``disable``: a broken backend can make ``import
            mujoco`` itself fail (OSMesa without its library does), and the simulation, which
            needs no OpenGL, still has to run.
    """
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if "mujoco" in sys.modules:
        return requested or "glfw"
    errors = []
    for backend in (requested,) if requested else GL_BACKENDS:
        err = _probe(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            return backend
        errors.append(f"MUJOCO_GL={backend}: {err}")
    os.environ["MUJOCO_GL"] = "disable"
    raise RenderError(
        "no usable OpenGL for rendering (" + "; ".join(errors) + "); install EGL (libegl1) or "
        "OSMesa (libosmesa6), or set MUJOCO_GL to a backend that works"
    )


# --------------------------------------------------------------------------- what a video shows


@dataclasses.dataclass(frozen=True)
class VideoSettings:
    """Video rate and the size of one run's picture (a side-by-side video is N pictures wide).

    Attributes:
        fps: frames per second of video (= of simulated time), integer in [1, 120].
        width, height: px, even integers in [64, 1920] and [48, 1080] (H.264's 4:2:0 needs
            even sizes).
    """

    fps: int = 30
    width: int = 640
    height: int = 480

    def __post_init__(self):
        for name, lo, hi, even in (
            ("fps", 1, 120, False),
            ("width", 64, 1920, True),
            ("height", 48, 1080, True),
        ):
            v = getattr(self, name)
            ok = isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi
            if not ok or (even and v % 2):
                kind = "an even integer" if even else "an integer"
                raise ValueError(f"{name}: must be {kind} in [{lo}, {hi}], got {v!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """One finished run as a video shows it (numpy arrays, leading axis: 1 ms step).

    Attributes:
        label: the run's name in the video.
        t: (T,) s, start time of each step.
        qpos: (T, nq) MuJoCo ``qpos`` at the end of each step (free joint: position m, unit
            quaternion; hinges: rad).
        push_force: (T, 3) N, world frame, the push force during each step.
        phase: (T, 3) int, CAM reference phase per axis x, y, z (0 idle .. 3 recovery).
        push_height_offset_m: m, world-z offset of the push point from the push site.
        direction_deg: deg, the push direction (0 = +x, from behind); places the camera.
        status: the verdict's word (``recovered``, ``fell``, ``diverged``, ``not_settled``).
        verdict: the verdict as the overlay writes it (``verdict_text``).
        cam_enabled: whether the CAM hip strategy acted (``None``: not known). With it off
            nothing acts on the reference (``cam-push simulate`` records its phases as 0,
            idle); the overlay says so.
    """

    label: str
    t: np.ndarray
    qpos: np.ndarray
    push_force: np.ndarray
    phase: np.ndarray
    push_height_offset_m: float = 0.0
    direction_deg: float = 0.0
    status: str = ""
    verdict: str = ""
    cam_enabled: bool | None = None

    @property
    def dt(self) -> float:
        """s, the step of the trajectory (1 ms)."""
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 1e-3

    @property
    def horizon_s(self) -> float:
        """s, the simulated time the clip covers."""
        return len(self.t) * self.dt


def verdict_text(status: str, margin: float, fall_time_s: float | None = None) -> str:
    """The verdict as the overlay writes it, e.g. ``recovered (margin 0.792)`` or
    ``fell at 2.31 s (margin -0.412)``."""
    word = status.replace("_", " ")
    when = f" at {fall_time_s:.2f} s" if fall_time_s is not None else ""
    return f"{word}{when} (margin {margin:.3f})"


def clip_from_outputs(summary: dict, df, label: str | None = None) -> Clip:
    """A clip from ``cam-push simulate``'s outputs: its summary (``summary.json`` as a dict)
    and its trajectory table (``trajectory.parquet`` as a ``pandas.DataFrame``).

    Raises:
        ValueError: the table lacks a column the video needs (one line).
    """
    qcols = sorted((c for c in df.columns if c.startswith("qpos_")), key=lambda c: int(c[5:]))
    need = ["t", "push_fx", "push_fy", "push_fz", "phase_x", "phase_y", "phase_z"]
    missing = [c for c in need if c not in df.columns] + ([] if qcols else ["qpos_*"])
    if missing:
        raise ValueError(
            f"trajectory lacks the columns {', '.join(missing)} (run cam-push simulate again to "
            "write them)"
        )
    cfg = summary.get("config", {})
    push_cfg = cfg.get("push", {})
    cam = cfg.get("controller", {}).get("cam_enabled")
    name = summary.get("name", "run")
    if label is None:
        label = name if cam is None else f"{name}: CAM {'on' if cam else 'off'}"
    return Clip(
        label=label,
        t=df["t"].to_numpy(float),
        qpos=df[qcols].to_numpy(float),
        push_force=df[["push_fx", "push_fy", "push_fz"]].to_numpy(float),
        phase=df[["phase_x", "phase_y", "phase_z"]].to_numpy(int),
        push_height_offset_m=float(push_cfg.get("height_offset_m", 0.0))
        + float(cfg.get("model", {}).get("push_height_offset_m", 0.0)),
        direction_deg=float(push_cfg.get("direction_deg", 0.0)),
        status=str(summary.get("status", "")),
        verdict=verdict_text(
            str(summary.get("status", "")),
            math.nan if summary.get("margin") is None else float(summary["margin"]),
            summary.get("fall_time_s"),
        ),
        cam_enabled=None if cam is None else bool(cam),
    )


def load_clip(run_dir: str | os.PathLike, label: str | None = None) -> Clip:
    """The clip of a run directory written by ``cam-push simulate CONFIG --out DIR``.

    Raises:
        ValueError: ``run_dir`` is not such a directory, or its trajectory lacks a column the
            video needs (one line).
    """
    import pandas as pd

    d = Path(run_dir)
    for name in ("summary.json", "trajectory.parquet"):
        if not (d / name).is_file():
            raise ValueError(
                f"{d}: not a run directory (no {name}; cam-push simulate CONFIG --out DIR "
                "writes one)"
            )
    summary = json.loads((d / "summary.json").read_text())
    try:
        return clip_from_outputs(summary, pd.read_parquet(d / "trajectory.parquet"), label)
    except ValueError as e:
        raise ValueError(f"{d}: {e}") from None


def frame_times(horizon_s: float, fps: int) -> np.ndarray:
    """(N,) s, the times of a real-time video's frames: ``k / fps``, N = round(horizon * fps)."""
    return np.arange(max(1, round(horizon_s * fps))) / fps


def frame_rows(clip: Clip, times: np.ndarray) -> np.ndarray:
    """(N,) int, the trajectory row each time shows: the step whose end (``t_i + dt``) is
    nearest, clipped to the clip (a shorter run holds its last frame)."""
    rows = np.rint(np.asarray(times) / clip.dt).astype(int) - 1
    return np.clip(rows, 0, len(clip.t) - 1)


def camera_azimuth_deg(direction_deg: float) -> float:
    """deg, MuJoCo camera azimuth that looks across a push of ``direction_deg``.

    The camera looks 100 deg from the push direction: nearly from the side, 10 deg towards the
    robot's front, so the arrow and the motion it causes lie nearly in the picture plane and
    both arms and legs show. Pushes from opposite sides get the same view (for a push from
    behind, the robot's right side, facing right).
    """
    return 100.0 + float(direction_deg) % 180.0


def key_frames(clip: Clip) -> list[tuple[str, float]]:
    """``[(caption, t_s), ...]``: the moments of a frame strip.

    Before the push (0.2 s before it starts), during it (at the peak force), the middle of the
    first phase 1 and of the first phase 2 on the axis with the most CAM activity (left out if
    that phase never runs) and the end of the run, captioned with its verdict.
    """
    dt = clip.dt
    t_end = float(clip.t[-1]) + dt
    mag = np.linalg.norm(clip.push_force, axis=1)
    out: list[tuple[str, float]] = []
    if np.any(mag > 0):
        on = np.flatnonzero(mag > 0)
        out.append(("before the push", max(0.0, float(clip.t[on[0]]) - 0.2)))
        out.append(("push (peak force)", float(clip.t[int(np.argmax(mag))]) + dt))
    else:
        out.append(("start", 0.0))
    axis = int(np.argmax(np.sum(clip.phase != 0, axis=0)))
    ph = clip.phase[:, axis]
    for p in (1, 2):
        rows = np.flatnonzero(ph == p)
        if rows.size:
            # the first run of consecutive rows in phase p
            run = rows[: int(np.argmax(np.diff(np.r_[rows, rows[-1] + 2]) > 1)) + 1]
            mid = 0.5 * float(clip.t[run[0]] + clip.t[run[-1]]) + dt
            out.append((f"phase {p} ({'xyz'[axis]})", mid))
    out.append((clip.status.replace("_", " ") or "end", t_end))
    return out


# --------------------------------------------------------------------------- rendering


def render_model(width: int, height: int):
    """The TORO ``MjModel`` for pictures: the physics model's bodies, joints and geoms (so any
    recorded ``qpos`` places it identically) plus a chequered, translucent floor
    (``FLOOR_ALPHA``), a sky, a directional light, and an offscreen buffer of at least
    ``width`` x ``height`` px."""
    import mujoco

    from cam_push.robot import toro

    spec = mujoco.MjSpec.from_file(toro.model_xml_path())
    spec.add_texture(
        name="floor_check",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.86, 0.87, 0.89],
        rgb2=[0.70, 0.73, 0.77],
        width=256,
        height=256,
    )
    spec.add_material(name="floor_check", textures=["", "floor_check"], texrepeat=[1, 1])
    mat = spec.material("floor_check")
    mat.texuniform = True
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.70, 0.88],
        rgb2=[0.96, 0.97, 1.0],
        width=64,
        height=64,
    )
    floor = spec.geom("floor")
    floor.material = "floor_check"
    floor.rgba = [1.0, 1.0, 1.0, FLOOR_ALPHA]
    light = spec.worldbody.add_light()
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.dir = [0.3, 0.4, -1.0]
    light.diffuse = [0.5, 0.5, 0.5]
    light.castshadow = False
    g = spec.visual.global_
    g.offwidth = max(int(g.offwidth), width)
    g.offheight = max(int(g.offheight), height)
    return spec.compile()


def _font(size_px: int):
    """DejaVu Sans (shipped with matplotlib) at ``size_px``, as a PIL font."""
    import matplotlib
    from PIL import ImageFont

    path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    return ImageFont.truetype(str(path), size_px)


class RunRenderer:
    """MuJoCo's offscreen renderer of the TORO model, one run's frame at a time.

    Use as a context manager (it holds an OpenGL context). ``frame`` returns an
    ``(height, width, 3)`` uint8 RGB picture.
    """

    def __init__(self, width: int, height: int):
        import mujoco

        from cam_push.robot import toro

        self.width, self.height = width, height
        self.model = render_model(width, height)
        self.data = mujoco.MjData(self.model)
        self.base_body = self.model.body(toro.BASE_BODY).id
        self.push_site = self.model.site(toro.PUSH_SITE).id
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:  # every backend reports its own error type
            gl = os.environ.get("MUJOCO_GL", "") or "glfw (MUJOCO_GL not set)"
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            raise RenderError(
                f"no usable OpenGL for rendering (MUJOCO_GL={gl}: {msg}); set MUJOCO_GL=egl or "
                "osmesa before mujoco is imported"
            ) from None
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = CAMERA_DISTANCE_M
        self.camera.elevation = CAMERA_ELEVATION_DEG
        self.font = _font(max(9, round(height / 30)))
        self.font_big = _font(max(10, round(height / 24)))

    def __enter__(self) -> RunRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.renderer.close()

    def _pose(self, qpos: np.ndarray) -> None:
        import mujoco

        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)  # bodies and geoms
        mujoco.mj_comPos(self.model, self.data)  # subtree_com, the tracked point
        mujoco.mj_camlight(self.model, self.data)  # lights

    def _arrow(self, force: np.ndarray, height_offset_m: float) -> None:
        """Add the push arrow to the scene: tip at the push point, along ``force`` (3,) N."""
        import mujoco

        mag = float(np.linalg.norm(force))
        scene = self.renderer.scene
        if mag <= 0.0 or scene.ngeom >= scene.maxgeom:
            return
        tip = self.data.site_xpos[self.push_site] + np.array([0.0, 0.0, height_offset_m])
        tail = tip - force / mag * min(ARROW_M_PER_N * mag, ARROW_MAX_M)
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            geom,
            mujoco.mjtGeom.mjGEOM_ARROW,
            np.zeros(3),
            np.zeros(3),
            np.eye(3).ravel(),
            np.array(ARROW_RGBA, dtype=np.float32),
        )
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_ARROW, ARROW_WIDTH_M, tail, tip)
        geom.emission = 0.5  # bright whatever the light
        scene.ngeom += 1

    def frame(self, clip: Clip, row: int, time_s: float, overlay: bool = True) -> np.ndarray:
        """The picture of ``clip`` at trajectory row ``row``, captioned as time ``time_s`` (s)."""
        import mujoco

        self._pose(clip.qpos[row])
        com = self.data.subtree_com[self.base_body]
        self.camera.lookat[:] = [com[0], com[1], np.clip(com[2], *LOOKAT_Z_M)]
        self.camera.azimuth = camera_azimuth_deg(clip.direction_deg)
        self.renderer.update_scene(self.data, self.camera)
        # Shadows would cost 3x the frame time of llvmpipe (9.5 vs 30 frames/s at 640 x 480).
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._arrow(clip.push_force[row], clip.push_height_offset_m)
        img = self.renderer.render()
        if overlay:
            img = self._overlay(img, clip, row, time_s)
        return img

    def _overlay(self, img: np.ndarray, clip: Clip, row: int, time_s: float) -> np.ndarray:
        """Draw the label, time, phases, push force and verdict into the top-left corner."""
        from PIL import Image, ImageDraw

        im = Image.fromarray(img)
        draw = ImageDraw.Draw(im, "RGBA")
        pad = max(3, self.height // 80)
        white = (255, 255, 255)
        phases = "   ".join(
            f"{a} {PHASE_LABELS[int(p)]}" for a, p in zip("xyz", clip.phase[row], strict=True)
        )
        if clip.cam_enabled is False:
            phases += "  (CAM off: unused)"
        lines = [
            (clip.label, self.font_big, white),
            (f"t = {time_s:5.2f} s", self.font, white),
            (f"phase  {phases}", self.font, white),
        ]
        force = float(np.linalg.norm(clip.push_force[row]))
        if force > 0:
            lines.append((f"push {force:.0f} N", self.font, (255, 170, 160)))
        good = clip.status == "recovered"
        lines.append((clip.verdict, self.font, (150, 240, 150) if good else (255, 150, 150)))
        y, right, placed = pad, 0, []
        for text, font, color in lines:
            _, top, r, bottom = draw.textbbox((pad, y), text, font=font)
            placed.append(((pad, y), text, font, color))
            right = max(right, r)
            y += bottom - top + pad
        draw.rectangle((0, 0, min(self.width, right + pad), y), fill=(0, 0, 0, 140))
        for xy, text, font, color in placed:
            draw.text(xy, text, font=font, fill=color)
        return np.asarray(im)


# --------------------------------------------------------------------------- files


def _atomic_path(path: Path, write: Callable[[str], None], suffix: str) -> None:
    """Run ``write(tmp)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_video(
    clips: Sequence[Clip],
    path: str | os.PathLike,
    settings: VideoSettings = VideoSettings(),
    log: Callable[[str], None] | None = None,
) -> dict:
    """Render ``clips`` side by side (left to right, one synchronized clock) into an H.264 MP4.

    The video lasts the longest clip's simulated time; a shorter clip holds its last frame.
    Written atomically. Returns what was done: ``frames``, ``duration_s`` (= frames / fps),
    ``width`` and ``height`` (px, the whole picture), ``wall_s`` (rendering and encoding) and
    ``frames_per_s`` (frames of video per wall second, every panel of a frame counted once).

    Raises:
        RenderError: no usable OpenGL.
    """
    import imageio_ffmpeg

    if not clips:
        raise ValueError("no run to render")
    path = Path(path)
    times = frame_times(max(c.horizon_s for c in clips), settings.fps)
    rows = [frame_rows(c, times) for c in clips]
    size = (settings.width * len(clips), settings.height)
    t0 = time.perf_counter()

    def write(tmp: str) -> None:
        with RunRenderer(settings.width, settings.height) as r:
            writer = imageio_ffmpeg.write_frames(
                tmp,
                size,
                fps=settings.fps,
                codec="libx264",
                pix_fmt_in="rgb24",
                pix_fmt_out="yuv420p",
                quality=None,
                macro_block_size=2,
                ffmpeg_log_level="error",
                output_params=[
                    *("-crf", "23", "-preset", "medium", "-movflags", "+faststart"),
                    *("-f", "mp4"),  # the temporary file's name does not end in .mp4
                ],
            )
            with warnings.catch_warnings():
                # JAX warns at any fork; ffmpeg's is a fork + exec that runs no Python code.
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                writer.send(None)  # starts ffmpeg
            try:
                for k, tk in enumerate(times):
                    panels = [r.frame(c, int(rc[k]), tk) for c, rc in zip(clips, rows, strict=True)]
                    writer.send(np.ascontiguousarray(np.concatenate(panels, axis=1)))
                    if log and k and k % (10 * settings.fps) == 0:
                        log(f"rendered {k}/{len(times)} frames")
            finally:
                writer.close()

    _atomic_path(path, write, ".mp4")
    wall = time.perf_counter() - t0
    return {
        "frames": len(times),
        "duration_s": len(times) / settings.fps,
        "fps": settings.fps,
        "width": size[0],
        "height": size[1],
        "wall_s": wall,
        "frames_per_s": len(times) / wall,
        "gl": os.environ.get("MUJOCO_GL", ""),
    }


def write_frame_strip(
    clip: Clip,
    path: str | os.PathLike,
    width: int = 320,
    height: int = 400,
    moments: Sequence[tuple[str, float]] | None = None,
) -> list[tuple[str, float]]:
    """A PNG of key frames side by side (``key_frames`` unless ``moments`` is given), each
    captioned with its moment and time. Returns the moments drawn.

    Raises:
        RenderError: no usable OpenGL.
    """
    from PIL import Image, ImageDraw

    moments = list(key_frames(clip) if moments is None else moments)
    rows = frame_rows(clip, np.array([t for _, t in moments]))
    with RunRenderer(width, height) as r:
        pictures = [
            r.frame(clip, int(row), t, overlay=False)
            for row, (_, t) in zip(rows, moments, strict=True)
        ]
        font = r.font_big
    band = round(height * 0.09)
    title = round(height * 0.08)
    strip = Image.new("RGB", (width * len(moments), height + band + title), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    draw.text((6, title // 5), f"{clip.label}: {clip.verdict}", font=font, fill=(0, 0, 0))
    for k, (pic, (caption, t)) in enumerate(zip(pictures, moments, strict=True)):
        strip.paste(Image.fromarray(pic), (k * width, title))
        draw.text(
            (k * width + 6, title + height + band // 5),
            f"{caption}, t = {t:.2f} s",
            font=font,
            fill=(0, 0, 0),
        )
    _atomic_path(Path(path), lambda p: strip.save(p, format="PNG"), ".png")
    return moments
