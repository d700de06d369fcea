"""The ``cam-push`` command line (``cam-push --help``).

Bad input never produces a traceback: it prints one line naming the field and what is allowed,
and exits with status 2 (see ``cam_push.studies.config.ConfigError``); no result file is written
then. A command that renders (``--video``, ``cam-push video``) without a usable OpenGL also prints
one line and exits with status 2, after writing the results that need no rendering.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys

from cam_push.studies import outdir


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


# model --check: a keyframe's pelvis must end its 2 s joint-PD hold at least this share of its
# start height (measured: 1.00 in double support, 0.96 on the right foot; a fallen robot's
# pelvis is near the floor); --min-height-share changes it.
MODEL_CHECK_SHARE = 0.9


def _cmd_model(args: argparse.Namespace) -> int:
    """Print the TORO model's facts; with --check, also simulate a 2 s joint-PD hold."""
    import mujoco
    import numpy as np

    from cam_push.robot import toro

    text = str(args.min_height_share).strip()
    try:
        share = float(text)
    except ValueError:
        share = math.nan
    if not (0.0 < share < 2.0):  # NaN fails too
        raise UsageError(f"model --min-height-share: must be a number in (0, 2), got {text}")
    m = toro.load_model()
    d = mujoco.MjData(m)
    failed: list[str] = []
    facts = {
        "mass_kg": float(m.body_subtreemass[0]),
        "nq": int(m.nq),
        "nv": int(m.nv),
        "actuators": int(m.nu),
        "timestep_s": float(m.opt.timestep),
        "keyframes": {},
    }
    for name in toro.KEYFRAMES:
        mujoco.mj_resetDataKeyframe(m, d, m.key(name).id)
        mujoco.mj_forward(m, d)
        kf = {
            "com_m": [round(float(v), 4) for v in d.subtree_com[0]],
            "head_height_m": round(float(d.site(toro.HEAD_SITE).xpos[2]), 4),
            "sole_contacts": int(d.ncon),
        }
        # The joint-PD hold: on both soles the keyframe stands without the balancer; on one sole
        # (stand_right) it does not, as an inverted pendulum on one foot cannot.
        if args.check and name == "stand":
            z0 = float(d.qpos[2])
            q0 = d.qpos[7:].copy()
            lo, hi = m.actuator_ctrlrange.T
            for _ in range(int(2.0 / m.opt.timestep)):
                d.ctrl[:] = np.clip(-800.0 * (d.qpos[7:] - q0) - 20.0 * d.qvel[6:], lo, hi)
                mujoco.mj_step(m, d)
            z = float(d.qpos[2])
            kf["pd_hold_2s_pelvis_height_m"] = round(z, 4)
            if not (np.isfinite(d.qpos).all() and z >= share * z0):
                failed.append(
                    f"{name}: pelvis at {z:.3f} m after the 2 s hold, below {share:g} "
                    f"x its start height {z0:.3f} m"
                )
        facts["keyframes"][name] = kf
    if args.check:
        facts["check"] = {
            "criterion": f"the double-support keyframe's pelvis ends the 2 s joint-PD hold at >= "
            f"{share:g} x its start height",
            "passed": not failed,
        }
    print(json.dumps(facts, indent=2))
    if failed:
        _log(f"model check failed: {'; '.join(failed)}")
        return 1
    return 0


def _prepare(args: argparse.Namespace, loader=None, resumable: bool = False):
    """Shared preamble of the commands that write results: validate the config (if ``loader``),
    then create ``--out`` and check that it can be written, before anything is computed; lock
    it for this run (``outdir.OutputLock``: released when the command ends); enable the
    compile cache. ``resumable``: an interrupted run is resumed by the same command (sweep,
    tune), which the interrupt's message says.

    Returns ``(config or None, output directory)``; bad input, an unusable ``--out`` or a
    folder locked by another run raise ``UsageError``.
    """
    from pathlib import Path

    from cam_push._cache import enable_compilation_cache

    cfg = None
    if loader is not None:
        cfg = _load(loader, args.config, args.overrides)
    out = Path(args.out)
    _claim(args, out)
    args.on_interrupt = (
        "rerun the same command to resume" if resumable else "rerun the command to start again"
    )
    enable_compilation_cache()
    return cfg, out


def _claim(args: argparse.Namespace, out, lock: bool = True) -> None:
    """Create ``out`` and check that it can be written (``outdir.prepare``), then lock it for
    the rest of the command; a folder this created is removed again at the end if the command
    left nothing in it (an error or an interrupt before any result)."""
    top = outdir.first_missing(out)
    try:
        outdir.prepare(out)
        args.stack.callback(outdir.remove_created, out, top)
        if lock:
            args.stack.enter_context(outdir.OutputLock(out, args.command, log=_log))
    except outdir.OutDirError as e:
        raise UsageError(str(e)) from None


def _load(loader, source, overrides=()):
    """``loader(source)`` with the ``--set`` ``overrides`` applied (``config.apply_overrides``):
    a ``ConfigError`` becomes a ``UsageError`` (naming the ``--set`` that gave the bad setting,
    if one did); each ``ConfigWarning`` (a setting without effect) is printed as one line,
    ``cam-push: warning: ...``."""
    import warnings

    from cam_push.studies import config

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", config.ConfigWarning)
        try:
            if overrides:
                source = config.apply_overrides(source, overrides)
            cfg = loader(source)
        except config.ConfigError as e:
            given = config.override_source(e.field, overrides)
            raise UsageError(str(e) + (f" (from --set {given})" if given else "")) from None
    for w in caught:
        if issubclass(w.category, config.ConfigWarning):
            _log(f"warning: {w.message}")
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    return cfg


def _cmd_simulate(args: argparse.Namespace) -> int:
    """Validate the config first (no files on bad input), then simulate and write results; with
    --video also DIR/run.mp4 (after the other files, so they are written even without OpenGL)."""
    from cam_push.studies import config, simulate

    cfg, out = _prepare(args, config.load_config)
    _log(f"simulating {cfg.name}: {cfg.support} support, {cfg.horizon_s:g} s ...")
    summary, df, poly = simulate.run(cfg)
    simulate.write_outputs(out, summary, df, poly)
    _log(
        f"{summary['status']} (margin {summary['margin']:.4f}); wrote {out}/summary.json, "
        "trajectory.parquet, run.png"
    )
    if args.video:
        from cam_push.sim import video

        _check_gl(args)
        _write_video(args, [video.clip_from_outputs(summary, df)], out / "run.mp4")
    return 0


def _check_gl(args: argparse.Namespace) -> None:
    """Raise the OpenGL error that ``_prepare_rendering`` found, if any."""
    if getattr(args, "gl_error", None):
        raise UsageError(args.gl_error)


def _write_video(args: argparse.Namespace, clips, path) -> None:
    """Render ``clips`` side by side into ``path`` and log the rendering speed."""
    from cam_push.sim import video

    labels = " | ".join(c.label for c in clips)
    _log(f"rendering {path} ({labels}; {args.video_settings.fps} fps) ...")
    try:
        st = video.write_video(clips, path, args.video_settings, log=_log)
    except video.RenderError as e:
        raise UsageError(str(e)) from None
    _log(
        f"rendered {st['frames']} frames ({st['duration_s']:g} s at {st['fps']} fps, "
        f"{st['width']}x{st['height']}) in {st['wall_s']:.1f} s: {st['frames_per_s']:.1f} "
        f"frames/s (MUJOCO_GL={st['gl']}); wrote {path} ({path.stat().st_size / 1e6:.2f} MB)"
    )


def _cmd_video(args: argparse.Namespace) -> int:
    """Check every RUN, --label and --out first, then simulate the configs among the RUNs and
    render them all side by side into one MP4."""
    from pathlib import Path

    from cam_push.sim import video
    from cam_push.studies import config

    out = Path(args.out)
    if out.suffix.lower() != ".mp4":
        raise UsageError(f"--out: must be a file name ending in .mp4, got {args.out!r}")
    if out.is_dir():
        raise UsageError(f"--out: {out} is a directory")
    _claim(args, out.parent, lock=False)  # the MP4's folder: writable, before simulating
    labels = args.label or [None] * len(args.runs)
    if len(labels) != len(args.runs):
        raise UsageError(
            f"--label: give one per RUN ({len(args.runs)} RUNs), got {len(args.label)}"
        )
    sources = []
    for run, label in zip(args.runs, labels, strict=True):
        p = Path(run)
        if p.is_dir():
            try:
                sources.append(video.load_clip(p, label))
            except ValueError as e:
                raise UsageError(f"RUN: {e}") from None
        elif p.suffix.lower() in (".yaml", ".yml"):
            try:
                sources.append((_load(config.load_config, p), label))
            except UsageError as e:
                raise UsageError(f"{p}: {e}") from None
        else:
            raise UsageError(
                f"RUN: {run!r} is neither a run directory (cam-push simulate CONFIG --out DIR) "
                "nor a simulate YAML config"
            )
    _check_gl(args)
    clips = []
    for src in sources:
        if isinstance(src, video.Clip):
            clips.append(src)
            continue
        from cam_push._cache import enable_compilation_cache
        from cam_push.studies import simulate

        enable_compilation_cache()
        cfg, label = src
        _log(f"simulating {cfg.name}: {cfg.support} support, {cfg.horizon_s:g} s ...")
        summary, df, _poly = simulate.run(cfg)
        clips.append(video.clip_from_outputs(summary, df, label))
    _write_video(args, clips, out)
    return 0


def _cmd_region(args: argparse.Namespace) -> int:
    """Validate first (no files on bad input), then search and write the boundary table."""
    import time

    from cam_push._device import device_label
    from cam_push.studies import config, provenance, region

    cfg, out = _prepare(args, region.load_region_config)
    start = time.strftime("%Y-%m-%dT%H:%M:%S")
    df = region.run_region(cfg, log=region.log_stderr)
    meta = {
        "config": config.to_dict(cfg),
        "device": device_label(),
        "provenance": provenance.record(),
        "start": start,
        "end": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "status": "complete",
    }
    region.write_region(out, cfg, df, meta)
    _log(f"wrote {out}/boundary.parquet ({len(df)} rows), region.png, meta.json")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    """Run one of the paper's figures (fig3 | exp1 | exp2) and write its PNGs and JSON; with
    --video also <target>.mp4 and <target>_frames.png (after the others)."""
    import time

    from cam_push.sim import video
    from cam_push.studies import reproduce

    _, out = _prepare(args)
    t0 = time.perf_counter()
    settings = args.video_settings if not getattr(args, "gl_error", None) else None
    try:
        reproduce.run(args.target, out, log=_log, video_settings=settings)
    except video.RenderError as e:
        raise UsageError(str(e)) from None
    _log(f"{args.target} done in {time.perf_counter() - t0:.0f} s")
    _check_gl(args)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Validate first (no files on bad input), then run the chunks not yet on disk."""
    from cam_push.studies import sweep, sweep_config

    cfg, out = _prepare(args, sweep_config.load_sweep_config, resumable=True)
    try:
        return int(sweep.main(cfg, out, args, log=_log))
    except sweep.SweepError as e:
        raise UsageError(str(e)) from None


def _cmd_grad(args: argparse.Namespace) -> int:
    from cam_push.studies import gradients

    cfg, out = _prepare(args, gradients.load_grad_config)
    return int(gradients.grad_main(cfg, out, args, log=_log))


def _cmd_tune(args: argparse.Namespace) -> int:
    from cam_push.studies import tune

    cfg, out = _prepare(args, tune.load_tune_config, resumable=True)
    try:
        return int(tune.tune_main(cfg, out, args, log=_log))
    except tune.TuneError as e:
        raise UsageError(str(e)) from None


def _log(msg: str) -> None:
    print(f"cam-push: {msg}", file=sys.stderr, flush=True)


DESCRIPTION = """\
Differentiable batch simulation of humanoid push recovery (the TORO humanoid, the CAM-based
hip strategy of Schuller et al., RA-L 2021) in JAX + MuJoCo MJX.

Each command reads a YAML config (with --set KEY=VALUE changing a setting of it), checks it
and --out before computing anything (bad input: one line naming the field, exit status 2, no
files) and writes its results into --out with the provenance of the code that computed them.
Ctrl-C or SIGTERM stops a run with one line (exit 130 / 143); sweep and tune resume with the
same command."""

# One example per command (the top-level --help lists them; each command's --help shows its).
EXAMPLES = {
    "model": "cam-push model --check",
    "simulate": "cam-push simulate configs/simulate.yaml --out runs/exp1",
    "region": "cam-push region configs/region.yaml --out runs/region",
    "reproduce": "cam-push reproduce fig3 --out runs/reproduction",
    "video": "cam-push video runs/exp1_off runs/exp1_on --label 'CAM off' --label 'CAM on' "
    "--out runs/off_vs_on.mp4",
    "sweep": "cam-push sweep configs/quickstart.yaml --out runs/quickstart",
    "grad": "cam-push grad configs/grad.yaml --out runs/grad --fd",
    "tune": "cam-push tune configs/tune_quick.yaml --out runs/tune",
}


class _Version(argparse.Action):
    """``--version``: the package version and, from a git checkout, the commit (computed only
    when asked: it runs git)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, help="print the version and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from cam_push.studies import provenance

        rec = {"code": provenance.code_version()}
        version = rec["code"]["package_version"]
        where = provenance.short(rec)
        print(f"cam-push {version}" + (f" ({where})" if where.startswith("commit") else ""))
        parser.exit()


def _add_command(sub, name: str, help: str, description: str = "") -> argparse.ArgumentParser:
    text = (description or help[0].upper() + help[1:] + ".") + f"\n\nexample:\n  {EXAMPLES[name]}"
    return sub.add_parser(
        name, help=help, description=text, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def build_parser() -> argparse.ArgumentParser:
    examples = "\n".join(f"  {e}" for e in EXAMPLES.values())
    p = argparse.ArgumentParser(
        prog="cam-push",
        description=DESCRIPTION,
        epilog=f"examples:\n{examples}\n\n'cam-push COMMAND --help' describes a command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action=_Version)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    pm = _add_command(
        sub,
        "model",
        "print the TORO model's facts",
        "Print the TORO model's facts (mass, DoF, keyframes, CoM) as JSON. --check also holds "
        "the double-support keyframe (stand) for 2 s with a joint PD and exits with status 1 if "
        f"the pelvis sinks below {MODEL_CHECK_SHARE:g} of its start height (the model does not "
        "stand); on one sole the model needs the balancer, which a joint PD is not.",
    )
    pm.add_argument(
        "--check",
        action="store_true",
        help=f"also run a 2 s joint-PD hold of stand; exit 1 if the pelvis ends below "
        f"{MODEL_CHECK_SHARE:g} of its start height",
    )
    pm.add_argument(
        "--min-height-share",
        default=str(MODEL_CHECK_SHARE),  # read as text, checked by the command (one line)
        metavar="SHARE",
        help="--check's criterion: the share of its start height, in (0, 2), the pelvis must "
        "keep (default %(default)s)",
    )
    pm.set_defaults(func=_cmd_model)
    ps = _add_command(sub, "simulate", "one closed-loop push-recovery run")
    ps.add_argument("config", help="YAML config (see configs/simulate.yaml)")
    _set_option(ps)
    ps.add_argument("--out", required=True, help="output directory")
    ps.add_argument(
        "--video",
        action="store_true",
        help="also render the run into DIR/run.mp4 (real time, H.264; e.g. "
        "cam-push simulate configs/simulate.yaml --out runs/exp1 --video)",
    )
    _video_options(ps)
    ps.set_defaults(func=_cmd_simulate)
    pr = _add_command(sub, "region", "max recoverable impulse per push direction (batched search)")
    pr.add_argument("config", help="YAML config (see configs/region.yaml)")
    _set_option(pr)
    pr.add_argument("--out", required=True, help="output directory")
    pr.set_defaults(func=_cmd_region)
    pp = _add_command(sub, "reproduce", "the paper's Fig. 3 and experiments #1, #2")
    pp.add_argument("target", choices=("fig3", "exp1", "exp2"), help="which figure")
    pp.add_argument("--out", required=True, help="output directory")
    pp.add_argument(
        "--video",
        action="store_true",
        help="exp1 and exp2: also render the run into DIR/<target>.mp4 and a strip of key frames "
        "into DIR/<target>_frames.png (e.g. cam-push reproduce exp1 --out runs/repro --video)",
    )
    _video_options(pp)
    pp.set_defaults(func=_cmd_reproduce)
    pv = _add_command(
        sub,
        "video",
        "render finished runs side by side into one MP4 (e.g. CAM off vs on)",
        "Render runs side by side, on one clock, into one H.264 MP4.",
    )
    pv.add_argument(
        "runs",
        nargs="+",
        metavar="RUN",
        help="a run directory written by cam-push simulate CONFIG --out DIR (it renders without "
        "simulating again), or a simulate YAML config (simulated first), e.g. runs/cam_off",
    )
    pv.add_argument("--out", required=True, help="the MP4 to write, e.g. runs/off_vs_on.mp4")
    pv.add_argument(
        "--label",
        action="append",
        help="caption of a RUN, once per RUN in their order (default: the run's name and CAM "
        "on/off), e.g. --label 'CAM off' --label 'CAM on'",
    )
    _video_options(pv, with_video=False)
    pv.set_defaults(func=_cmd_video)
    pw = _add_command(sub, "sweep", "batched parameter sweep -> DIR/results.parquet (resumable)")
    pw.add_argument("config", help="YAML config (see configs/quickstart.yaml)")
    _set_option(pw)
    pw.add_argument("--out", required=True, help="output directory")
    pw.add_argument(
        "--fresh",
        action="store_true",
        help="discard DIR's results (of this or another config or code) and compute all again",
    )
    pw.add_argument("--backend", choices=("local", "ray"), default="local", help="where chunks run")
    pw.add_argument("--ray-address", default=None, help="Ray cluster address (default: local)")
    pw.set_defaults(func=_cmd_sweep)
    pg = _add_command(sub, "grad", "forward-mode gradient of the recovery margin")
    pg.add_argument("config", help="YAML config (see configs/grad.yaml)")
    _set_option(pg)
    pg.add_argument("--out", required=True, help="output directory")
    pg.add_argument("--fd", action="store_true", help="also central finite differences")
    pg.set_defaults(func=_cmd_grad)
    pt = _add_command(sub, "tune", "gradient-based tuning of the design parameters")
    pt.add_argument("config", help="YAML config (see configs/tune_paper_ds.yaml)")
    _set_option(pt)
    pt.add_argument(
        "--out", required=True, help="output directory (resumes a run of the same config)"
    )
    pt.add_argument(
        "--fresh", action="store_true", help="start over in a DIR that holds another run"
    )
    pt.set_defaults(func=_cmd_tune)
    return p


def _set_option(p: argparse.ArgumentParser) -> None:
    """--set KEY=VALUE (repeatable): a config setting changed for this run."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="KEY=VALUE",
        help="change one setting of the config for this run: a dotted key and a YAML value, "
        "checked as the file is (repeatable; a key given twice takes the last value), e.g. "
        "--set push.impulse_Ns=20 --set controller.cam_enabled=true",
    )


def _video_options(p: argparse.ArgumentParser, with_video: bool = True) -> None:
    """--fps, --width, --height (read as text and checked by ``_prepare_rendering``)."""
    pre = "with --video: " if with_video else ""
    p.add_argument(
        "--fps",
        default="30",
        help=f"{pre}frames per second of the video, integer in [1, 120] (default 30; the video "
        "plays in real time at any rate), e.g. --fps 60",
    )
    p.add_argument(
        "--width",
        default="640",
        help=f"{pre}px, width of one run's picture, even, in [64, 1920] (default 640), e.g. "
        "--width 320",
    )
    p.add_argument(
        "--height",
        default="480",
        help=f"{pre}px, height of the picture, even, in [48, 1080] (default 480), e.g. "
        "--height 240",
    )


def _prepare_rendering(args: argparse.Namespace) -> None:
    """For a command that renders: check --fps/--width/--height (bad input: UsageError, before
    anything runs) and choose the OpenGL backend before anything imports mujoco. No usable
    OpenGL is not raised here: it is kept in ``args.gl_error`` for the command to raise after
    it has written what needs no rendering."""
    args.video_settings = None
    args.gl_error = None
    if not (getattr(args, "video", False) or args.command == "video"):
        return
    from cam_push.sim import video

    if args.command == "reproduce" and args.target == "fig3":
        raise UsageError("--video: only exp1 and exp2 have a video (allowed targets: exp1, exp2)")
    values = {}
    for name in ("fps", "width", "height"):
        text = str(getattr(args, name)).strip()
        values[name] = int(text) if text.lstrip("+-").isdigit() else text
    try:
        args.video_settings = video.VideoSettings(**values)
    except ValueError as e:
        raise UsageError(f"--{e}") from None
    try:
        video.select_gl()
    except video.RenderError as e:
        args.gl_error = str(e)


def _configure_precision(stack: contextlib.ExitStack) -> None:
    """float64 unless CAM_PUSH_PRECISION=float32 (the GPU speed setting; its accuracy:
    docs/performance.md, "Precision"), deterministic GPU programs unless
    CAM_PUSH_GPU_DETERMINISTIC=0 (``_device.configure_precision_and_determinism``), and
    full-precision matmuls for the command."""
    import jax

    from cam_push._device import configure_precision_and_determinism

    try:
        configure_precision_and_determinism()
    except ValueError as e:
        raise UsageError(str(e)) from None
    # Full float32 matmuls in everything the command traces (the GPU default is TensorFloat-32,
    # too coarse for the dynamics and the QPs; see Simulator.rollout). Scoped to the command:
    # the precision is part of every traced program, so a global setting would change the
    # programs (and their compilation-cache keys) of whatever the process traces after it.
    stack.enter_context(jax.default_matmul_precision("highest"))


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status: 0, 2 on bad input, 128 + the signal
    number (130, 143) when SIGINT or SIGTERM stopped the run (one line, no traceback)."""
    parser = build_parser()
    args = argparse.Namespace()
    with outdir.signals_raise():
        try:
            args = parser.parse_args(argv)
            with contextlib.ExitStack() as stack:
                args.stack = stack
                _configure_precision(stack)
                _prepare_rendering(args)
                rc = int(args.func(args))
                outdir.check_interrupted()  # a signal whose exception was lost on the way
                return rc
        except UsageError as e:
            print(f"cam-push: error: {e}", file=sys.stderr)
            return 2
        except BaseException as e:
            stop = outdir.interruption(e)
            if stop is None or isinstance(e, SystemExit):
                raise
            hint = getattr(args, "on_interrupt", None)
            print(
                f"cam-push: interrupted ({stop.name})" + (f"; {hint}" if hint else ""),
                file=sys.stderr,
            )
            return stop.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
