"""Parameter sweeps at scale: ``cam-push sweep CONFIG.yaml --out DIR``.

A sweep runs thousands of closed-loop rollouts (``cam_push.sim.rollout``) over a grid and/or random
samples of push, controller and model parameters, and leaves one table, ``DIR/results.parquet``,
with a row per rollout.

The config schema and its expansion into rows are ``sweep_config``'s (``load_sweep_config``,
``expand``); this module runs the rows and writes the table.

Execution. Rows are grouped by the static settings (``support``, ``cam_enabled``), and each
group of n rollouts is cut into ceil(n / ``batch_size``) chunks of nearly equal size
(``chunks.plan_chunks``); a chunk is one call of a jitted ``vmap`` (one compile per group, at
its largest chunk: a smaller one is padded by repeating its last row, and the log says so).
With several local devices the chunk's batch axis is sharded over them (``jax.sharding``).
``--backend ray`` runs chunks as Ray tasks instead (one GPU each where there are GPUs).

Results. Each finished chunk is written atomically to ``DIR/chunks/chunk_NNNNN.parquet`` with
the provenance of the code that computed it (``cam_push.provenance``) as file metadata; at the
end they are consolidated into ``DIR/results.parquet``. ``DIR/meta.json`` holds the resolved
config, its hash, the provenance (git commit and dirty flag, versions, precision, device),
start/end times and the status (running, complete, interrupted, failed). Running the same
command again skips the chunks already on disk (resume after a crash, ``kill -9`` or Ctrl-C:
nothing lost, nothing duplicated). A different config against an existing DIR is refused, and
so are chunks that other code computed, unless ``--fresh``, which always computes everything
again. The run locks DIR (``outdir.OutputLock``): a second run into it stops at once. Same
config, seed and code, same table.

Columns: the parameters (``impulse_Ns``, ``direction_deg``, ``duration_s``, ``start_s``,
``height_offset_m``, ``support``, ``cam_enabled``, ``alpha_x`` .. ``beta_z``, ``kp``, ``ql``,
``qp``, ``ka``, ``mu``, ``l_max_x`` .. ``l_max_z``, ``mass_scale``, ``friction``,
``push_height_offset_m``); the outcomes (``recovered``, ``margin``, ``status`` (recovered |
fell | diverged | not_settled), ``fall_time_s``, ``cam_peak_{x,y,z}_Nms``,
``hip_torque_peak_Nm``, ``cop_margin_min_m``, ``joint_limit_usage_max``,
``joint_speed_usage_max``, ``opt_joint_usage_max``, ``opt_speed_usage_max``; ``fall_time_s`` is
NaN where the robot did not fall; ``slack_pelvis_height``, ``slack_sole_tilt``,
``slack_sole_slide``, ``slack_body_clearance``, ``slack_final_com``, the recovery criteria's
normalized slacks over the whole horizon (``metrics``; <= 0: violated, so the one that ended a
fallen run is negative), and ``capture_slack``); and ``case`` (row of the expansion),
``chunk``, ``seed``. A rollout that diverged or produced NaN has status ``diverged`` and is
never ``recovered``.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from cam_push.studies import config as cfgmod
from cam_push.studies import outdir
from cam_push.studies.chunks import (
    Chunk,
    ChunkRunner,
    SweepError,
    outcome_frame,
    plan_chunks,
    plant_variation,
    runner_for,
    simulated_rollouts,
)
from cam_push.studies.sweep_config import SweepConfig, config_hash, expand, resolved

__all__ = [
    "Chunk",
    "ChunkRunner",
    "SweepError",
    "boundary",
    "main",
    "outcome_frame",
    "plan_chunks",
    "run_sweep",
    "runner_for",
    "simulated_rollouts",
]


# --------------------------------------------------------------------------------------------
# The run


def _chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"chunk_{index:05d}.parquet"


def _write_json(path: Path, data: dict) -> None:
    from cam_push.studies import files as _files

    _files.write_json(path, data)


def _read_meta(out: Path) -> dict | None:
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return meta if isinstance(meta, dict) else None


def _chunk_files(out: Path) -> list[Path]:
    return sorted((out / "chunks").glob("chunk_*.parquet"))


def _check_chunk_code(out: Path, prov: dict, log: Callable[[str], None]) -> None:
    """Refuse chunk files that other code computed (``provenance.difference``); note chunks
    of another device kind (agreeing to round-off, so they are kept)."""
    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    files = _chunk_files(out)
    foreign, devices = [], set()
    for f in files:
        try:
            old = _files.read_provenance(f)
        except (OSError, ValueError) as e:  # pyarrow's errors are ValueError / OSError
            msg = f"--out: {f} is not a readable chunk ({e}); rerun with --fresh"
            raise SweepError(msg) from None
        diff = provenance.difference(old, prov)
        if diff is not None:
            foreign.append(diff)
        elif old.get("device", {}).get("kind") != prov["device"]["kind"]:
            devices.add(old.get("device", {}).get("label", "?"))
    if foreign:
        raise SweepError(
            f"--out: {out} holds {len(foreign)} of {len(files)} chunks computed by other code "
            f"({foreign[0]}); rerun with --fresh to recompute them with this code, or use "
            "another --out"
        )
    if devices:
        log(
            f"{out}: chunks done on {', '.join(sorted(devices))} are kept beside this run's on "
            f"{prov['device']['label']} (same code; floats agree to round-off)"
        )


def prepare_dir(
    out: Path,
    cfg: SweepConfig,
    fresh: bool,
    log: Callable[[str], None] = print,
    prov: dict | None = None,
) -> dict:
    """Create or reopen ``out`` for ``cfg`` and return the meta data to write (the start time
    kept from the first attempt). ``fresh`` discards every result in ``out``; without it,
    results of another config, or chunks that other code computed (``prov``: this run's
    ``provenance.record()``), are refused with a ``SweepError`` that says how to proceed.
    """
    from cam_push.studies import provenance

    prov = prov if prov is not None else provenance.record()
    h = config_hash(cfg)
    old = _read_meta(out)
    has_results = bool(_chunk_files(out)) or (out / "results.parquet").exists()
    if has_results and fresh:
        shutil.rmtree(out / "chunks", ignore_errors=True)
        (out / "results.parquet").unlink(missing_ok=True)
        old = None
    elif has_results and (old is None or old.get("config_hash") != h):
        what = "a different config" if old is not None else "results of unknown origin"
        raise SweepError(
            f"--out: {out} holds {what} (hash {old.get('config_hash') if old else '?'}, "
            f"this config {h}); use another --out or --fresh to discard them"
        )
    elif has_results:
        _check_chunk_code(out, prov, log)
    if old is not None and old.get("status") == "running":
        log(f"{out}: its last run ended without a word (killed?); resuming from its chunks")
    meta = {
        "config": resolved(cfg),
        "config_hash": h,
        "n_rollouts": cfg.n_rollouts,
        "precision": prov["precision"]["dtype"],
        "git_commit": prov["code"]["commit"],
        "versions": prov["versions"],
        "device": prov["device"]["label"],
        "devices": prov["device"]["count"],
        "provenance": prov,
        "start": (old or {}).get("start") or time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "end": None,
        "status": "running",
    }
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    _write_json(out / "meta.json", meta)
    return meta


class Progress:
    """Rollouts done / total, rollouts per second and ETA: a bar on a terminal, else log lines."""

    def __init__(self, total: int, done: int, log: Callable[[str], None], stream=None):
        self.total, self.done, self.log = total, done, log
        self.stream = stream if stream is not None else sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0, self.new = time.perf_counter(), 0

    def update(self, n: int) -> None:
        self.done += n
        self.new += n
        rate = self.new / max(time.perf_counter() - self.t0, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "?"
        pct = self.done / max(self.total, 1)
        text = f"{self.done}/{self.total} rollouts, {rate:.1f} rollouts/s, ETA {eta_s}"
        if self.tty:
            bar = "#" * int(30 * pct)
            self.stream.write(f"\r[{bar:<30}] {100 * pct:5.1f}% {text}")
            self.stream.flush()
            if self.done >= self.total:
                self.stream.write("\n")
        else:
            self.log(text)


def _write_chunk(out: Path, chunk: Chunk, res: pd.DataFrame, prov: dict) -> None:
    from cam_push.studies import files as _files

    _files.write_parquet(_chunk_path(out, chunk.index), res, provenance=prov)


def _run_local(df, todo, cfg, out, progress, pv, devices, prov):
    runner = runner_for(cfg.horizon_s, pv, devices, cfgmod.joint_share(cfg))
    for chunk in todo:
        outdir.check_interrupted()
        res = runner.run(df, chunk)
        _write_chunk(out, chunk, res, prov)
        progress.update(len(chunk.cases))


def _run_ray(df, todo, cfg, out, progress, pv, address, prov):
    from cam_push.studies import ray_backend as _ray_backend

    for chunk, res, device in _ray_backend.run_chunks(df, todo, cfg, pv, address):
        outdir.check_interrupted()
        # the device of the worker that ran it, not the driver's
        _write_chunk(out, chunk, res, prov | {"device": device})
        progress.update(len(chunk.cases))


def _padding_note(chunks: list[Chunk], devices: int, cpu: bool) -> str:
    """``; N padding rollouts ...`` when the compiled calls of ``chunks`` simulate more
    rollouts than they hold (``plan_chunks``, ``chunks.simulated_rollouts``), else ``""``."""
    n = sum(len(c.cases) for c in chunks)
    sim = sum(simulated_rollouts(c.batch, devices, cpu) for c in chunks)
    if sim == n:
        return ""
    shapes = sorted({c.batch for c in chunks})
    return (
        f"; they simulate {sim} for {n} ({sim - n} padding rollouts, repeats of a row, "
        f"discarded: compiled batch {', '.join(map(str, shapes))}"
        + (f", CPU blocks of {_cpu_block()}" if cpu else "")
        + ")"
    )


def _cpu_block() -> int:
    from cam_push.sim.rollout import CPU_BLOCK

    return CPU_BLOCK


def run_sweep(
    cfg: SweepConfig,
    out: Path,
    log: Callable[[str], None] = print,
    fresh: bool = False,
    backend: str = "local",
    ray_address: str | None = None,
    devices=None,
    stream=None,
) -> pd.DataFrame:
    """Run (or resume) the sweep into ``out``; returns the consolidated table.

    The folder is locked for the run (``outdir.OutputLock``: a second run into it fails at
    once). An interrupted run (Ctrl-C, SIGTERM under ``outdir.signals_raise``) records
    ``status: interrupted`` in ``meta.json`` and re-raises; one that fails records ``failed``.
    Either way the chunks written so far stay, and the same call resumes.

    Args:
        devices: local JAX devices to shard each chunk over (default: all of the default
            backend's).
        stream: where the progress bar goes on a terminal (default stderr).
    """
    import jax

    from cam_push.studies import provenance

    out = Path(out)
    df = expand(cfg)
    n_dev = 1 if backend == "ray" else len(devices or jax.local_devices())
    chunks = plan_chunks(df, cfg.batch_size, n_dev)
    out.mkdir(parents=True, exist_ok=True)
    with outdir.OutputLock(out, "sweep", log=log):
        prov = provenance.record()
        meta = prepare_dir(out, cfg, fresh, log, prov)
        try:
            todo = [c for c in chunks if not _chunk_path(out, c.index).exists()]
            done = sum(len(c.cases) for c in chunks if c not in todo)
            cpu = backend != "ray" and jax.default_backend() == "cpu"
            log(
                f"{cfg.name}: {len(df)} rollouts in {len(chunks)} chunks of <= "
                f"{max(len(c.cases) for c in chunks)} (batch_size {cfg.batch_size}); "
                f"{len(chunks) - len(todo)} chunks already done, {len(todo)} to run ({backend})"
                + _padding_note(todo, n_dev, cpu)
            )
            progress = Progress(len(df), done, log, stream)
            pv = plant_variation(df)
            if todo:
                if backend == "ray":
                    _run_ray(df, todo, cfg, out, progress, pv, ray_address, prov)
                else:
                    _run_local(df, todo, cfg, out, progress, pv, devices, prov)
            outdir.check_interrupted()
            table = consolidate(out, df, chunks, cfg.seed, prov)
        except BaseException as e:
            if outdir.interruption(e) is not None:
                _end(out, meta, "interrupted")
            else:
                _end(out, meta, "failed", error=" ".join(f"{type(e).__name__}: {e}".split()))
            raise
        _end(out, meta, "complete")
        write_figure(out, table, cfg.name)
    return table


def _end(out: Path, meta: dict, status: str, **extra) -> None:
    meta |= {"end": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "status": status, **extra}
    _write_json(out / "meta.json", meta)


def consolidate(
    out: Path, df: pd.DataFrame, chunks: list[Chunk], seed: int, prov: dict | None = None
) -> pd.DataFrame:
    """Join the chunk files with the expansion into ``out/results.parquet`` (ordered by case;
    ``prov``: the provenance its file metadata records)."""
    from cam_push.studies import files as _files

    parts = [pd.read_parquet(_chunk_path(out, c.index)) for c in chunks]
    res = pd.concat(parts, ignore_index=True)
    if len(res) != len(df) or res["case"].duplicated().any():
        raise SweepError(f"{out}/chunks: {len(res)} rows for {len(df)} rollouts (corrupted?)")
    table = df.merge(res, on="case", validate="one_to_one").sort_values("case")
    table["seed"] = np.int64(seed)
    table = table.reset_index(drop=True)
    _files.write_parquet(out / "results.parquet", table, provenance=prov)
    return table


def boundary(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Largest impulse of each group below which every simulated impulse recovered.

    ``max_impulse_Ns`` is NaN if the smallest impulse already fell; ``bracket_Ns`` is the next
    impulse of the grid (the first failure), NaN if every impulse recovered.
    """
    rows = []
    for key, g in df.groupby(by, sort=True, observed=True):
        g = g.sort_values("impulse_Ns")
        imp, rec = g["impulse_Ns"].to_numpy(), g["recovered"].to_numpy()
        fail = np.flatnonzero(~rec)
        first = fail[0] if len(fail) else len(imp)
        key = key if isinstance(key, tuple) else (key,)
        rows.append(
            {
                **dict(zip(by, key, strict=True)),
                "max_impulse_Ns": float(imp[first - 1]) if first > 0 else float("nan"),
                "bracket_Ns": float(imp[first]) if first < len(imp) else float("nan"),
                "recovered_share": float(rec.mean()),
            }
        )
    return pd.DataFrame(rows)


def write_figure(out: Path, table: pd.DataFrame, title: str) -> None:
    """``out/stability.png``: recovered (filled) vs fell (open) pushes in the direction-impulse
    plane, a polar panel per (support, CAM) setting; or recovered share vs impulse if the sweep
    has a single direction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cam_push.studies.files import atomic_write as _atomic_write

    groups = list(table.groupby(["support", "cam_enabled"], sort=True))
    polar = table["direction_deg"].nunique() > 1
    n = len(groups)
    kw = {"projection": "polar"} if polar else {}
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), subplot_kw=kw, squeeze=False)
    for ax, ((support, cam), g) in zip(axes[0], groups, strict=True):
        label = f"{support}, CAM {'on' if cam else 'off'}"
        if polar:
            th = np.deg2rad(g["direction_deg"].to_numpy())
            r = g["impulse_Ns"].to_numpy()
            ok = g["recovered"].to_numpy()
            ax.scatter(th[ok], r[ok], s=9, c="tab:green", label="recovered")
            ax.scatter(th[~ok], r[~ok], s=9, facecolors="none", edgecolors="tab:red", label="fell")
            ax.set_theta_zero_location("N")
            ax.set_title(f"{label}\nimpulse (N s) vs push direction", fontsize=9)
        else:
            share = g.groupby("impulse_Ns")["recovered"].mean()
            ax.plot(share.index, share.to_numpy(), marker="o", ms=3)
            ax.set_xlabel("impulse (N s)")
            ax.set_ylabel("recovered share")
            ax.set_ylim(-0.05, 1.05)
            ax.set_title(label, fontsize=9)
            ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower left", fontsize=7) if polar else None
    fig.suptitle(f"{title}: {len(table)} rollouts", fontsize=10)
    fig.tight_layout()
    _atomic_write(out / "stability.png", lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def main(cfg: SweepConfig, out: Path, args, log: Callable[[str], None]) -> int:
    """``cam-push sweep``: run and report."""
    t0 = time.perf_counter()
    table = run_sweep(
        cfg,
        out,
        log=log,
        fresh=args.fresh,
        backend=args.backend,
        ray_address=args.ray_address,
    )
    dt = time.perf_counter() - t0
    share = float(table["recovered"].mean()) if len(table) else float("nan")
    log(
        f"wrote {out}/results.parquet ({len(table)} rows, {100 * share:.1f} % recovered), "
        f"meta.json, stability.png in {dt:.0f} s"
    )
    return 0
