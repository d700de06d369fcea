"""Collect a ``cam-push tune`` run and its independent region checks into a small curated
directory under ``results/tuning/`` (what docs/tuning.md and notebook 03 cite).

    python sweeps/curate_tuning.py runs/tune_mu_cpu --out results/tuning/paper_ds_mu_cpu \
        --check paper=runs/check_paper --check tuned=runs/check_tuned

copies the run's ``history.parquet``, ``tuned.yaml``, ``convergence.png`` and ``meta.json`` (not
its ``checkpoint.npz``, which only resumes a run), and each ``--check NAME=DIR`` (a ``cam-push
region --out``) as ``region_check_NAME/`` with ``boundary.csv`` (from ``boundary.parquet``),
``meta.json`` and ``region.png``. With two checks or more it also writes ``region_check.json``,
the comparison of the second against the first (``sweeps/compare_regions.py``: worst direction,
mean, per direction); further checks (e.g. a repeat of the first, or the first in float64) are
copied beside them. Bad input: one line, exit 2, and nothing written.

``--unfinished`` takes a run stopped before its end (a deadline or the device's command limit:
``history.parquet`` and ``tuned.yaml`` are rewritten after every iteration, ``convergence.png``
only at the end, and ``meta.json`` at the end or with ``"status": "interrupted"`` when a signal
stops the run). It copies those two, draws ``convergence.png`` from the history and writes a
``meta.json`` with ``"finished": false``, the iterations and cost done, and the run's own
config and provenance where its ``meta.json`` has them.

``--device NAME`` names the card in the copied ``meta.json`` files that give only the device id
(``cuda:0``, as outputs written before the device's kind was recorded do).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pandas as pd

from cam_push.studies import files as _files

RUN_FILES = ("history.parquet", "tuned.yaml", "convergence.png", "meta.json")
# what a run stopped before its end has (cam_push.studies.tune.tune_main rewrites them every
# iteration)
UNFINISHED_FILES = ("history.parquet", "tuned.yaml")
CHECK_FILES = ("meta.json", "region.png")


def _compare_regions():
    # a sibling script, not a package module: load it by path
    path = Path(__file__).with_name("compare_regions.py")
    spec = importlib.util.spec_from_file_location("compare_regions", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class CurateError(ValueError):
    """Bad input: one line for the user (exit 2)."""


def parse_checks(items: list[str]) -> list[tuple[str, Path]]:
    out = []
    for it in items:
        name, sep, d = it.partition("=")
        if not sep or not name or not d or not name.isidentifier():
            raise CurateError(f"--check: NAME=DIR with NAME a word (e.g. paper=runs/x), got {it!r}")
        if name in [n for n, _ in out]:
            raise CurateError(f"--check: the name {name!r} is given twice")
        out.append((name, Path(d)))
    return out


def _name_device(meta: dict, device: str | None) -> dict:
    # "cuda:0" says which kind of device, not which card; add the card where it is missing
    if device and "(" not in str(meta.get("device", "")):
        meta = {**meta, "device": f"{meta['device']} ({device})" if "device" in meta else device}
    return meta


def _copy_meta(src: Path, dst: Path, named: dict[Path, dict]) -> None:
    # a meta given the card's name (read and checked before writing) or the file as it is
    if src in named:
        dst.write_text(_files.dumps(named[src], indent=2) + "\n")
    else:
        shutil.copy2(src, dst)


def _run_meta(run: Path) -> dict | None:
    """The run's own meta.json, None without one; one that is not a JSON object reads as
    ``{}`` (a finished run's, whatever it holds)."""
    path = run / "meta.json"
    if not path.exists():
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _finished(meta: dict | None) -> bool:
    """A run finished unless it has no meta.json or one whose status says it stopped early
    (``cam-push tune`` writes ``"interrupted"`` on a signal, ``"failed"`` on an error)."""
    return meta is not None and meta.get("status", "complete") == "complete"


def _unfinished_meta(run: Path, hist: pd.DataFrame, device: str | None) -> dict:
    last = hist.iloc[-1]
    own = _run_meta(run) or {}
    meta = {
        **{
            k: own[k]
            for k in ("config", "device", "dtype", "provenance", "start", "end", "status")
            if k in own
        },
        "finished": False,
        "note": "stopped before its end; history.parquet and tuned.yaml are those of the "
        "last completed iteration",
        "source": str(run),
        "iterations_done": len(hist),
        "last_iteration": int(last["iteration"]),
        "method": str(last["method"]) if "method" in hist else None,
        "rollouts": int(last["rollouts"]),
        "tangents": int(last["tangents"]),
        "cost": float(last["cost"]),
        "seconds": float(last["seconds"]),
    }
    return _name_device(meta, device)


def curate(
    run: Path,
    out: Path,
    checks: list[tuple[str, Path]],
    *,
    unfinished: bool = False,
    device: str | None = None,
) -> list[Path]:
    """Copy the run and its checks into ``out``; returns the files written."""
    if unfinished:
        if _finished(_run_meta(run)):
            raise CurateError(f"--unfinished: {run} is a finished run (its meta.json says so)")
        missing = [f for f in UNFINISHED_FILES if not (run / f).exists()]
        if missing:
            raise CurateError(f"{run}: not a cam-push tune --out (no {', '.join(missing)})")
        try:
            hist = pd.read_parquet(run / "history.parquet")
        except (OSError, ValueError) as e:
            raise CurateError(f"{run}/history.parquet: not readable ({e})") from None
        need = {"iteration", "objective", "grad_norm", "rollouts", "tangents", "cost", "seconds"}
        if hist.empty or not need <= set(hist.columns):
            raise CurateError(f"{run}/history.parquet: no iterations of a cam-push tune history")
    else:
        missing = [f for f in RUN_FILES if not (run / f).exists()]
        if missing:
            raise CurateError(
                f"{run}: not a finished cam-push tune --out (no {', '.join(missing)}; "
                "--unfinished takes a run stopped before its end)"
            )
    for name, d in checks:
        if not (d / "boundary.parquet").exists():
            raise CurateError(
                f"--check {name}: {d} has no boundary.parquet (a cam-push region --out)"
            )
    named: dict[Path, dict] = {}  # the metas --device rewrites: each read once, here
    if device is not None:
        metas = [] if unfinished else [run / "meta.json"]
        metas += [d / "meta.json" for _, d in checks if (d / "meta.json").exists()]
        for m in metas:
            try:
                named[m] = _name_device(json.loads(m.read_text()), device)
            except (OSError, ValueError) as e:
                raise CurateError(f"--device: {m} is not a readable meta.json ({e})") from None
    cmp = None
    if len(checks) >= 2:
        mod = _compare_regions()
        try:
            cmp = mod.compare(
                mod.load_map(checks[0][1]),
                mod.load_map(checks[1][1]),
                (checks[0][0], checks[1][0]),
            )
        except mod.CompareError as e:
            raise CurateError(str(e)) from None
    # everything is checked: only now write
    written = []
    out.mkdir(parents=True, exist_ok=True)
    if unfinished:
        from cam_push.studies import tune  # jax and matplotlib only for this branch

        for f in UNFINISHED_FILES:
            shutil.copy2(run / f, out / f)
            written.append(out / f)
        meta = _unfinished_meta(run, hist, device)
        title = f"{run.name}: {meta['method']} (stopped after iteration {meta['last_iteration']})"
        tune.plot_convergence(hist, str(out / "convergence.png"), title)
        (out / "meta.json").write_text(_files.dumps(meta, indent=2) + "\n")
        written += [out / "convergence.png", out / "meta.json"]
    else:
        for f in RUN_FILES:
            if f == "meta.json":
                _copy_meta(run / f, out / f, named)
            else:
                shutil.copy2(run / f, out / f)
            written.append(out / f)
    for name, d in checks:
        dst = out / f"region_check_{name}"
        dst.mkdir(exist_ok=True)
        pd.read_parquet(d / "boundary.parquet").to_csv(dst / "boundary.csv", index=False)
        written.append(dst / "boundary.csv")
        for f in CHECK_FILES:
            if (d / f).exists():
                if f == "meta.json":
                    _copy_meta(d / f, dst / f, named)
                else:
                    shutil.copy2(d / f, dst / f)
                written.append(dst / f)
    if cmp is not None:
        (out / "region_check.json").write_text(_files.dumps(cmp, indent=1) + "\n")
        written.append(out / "region_check.json")
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="the cam-push tune --out directory")
    ap.add_argument("--out", required=True, help="the curated directory to write")
    ap.add_argument(
        "--check", action="append", default=[], help="NAME=DIR of a cam-push region --out"
    )
    ap.add_argument(
        "--unfinished",
        action="store_true",
        help="the run stopped before its end (no convergence.png, meta.json yet)",
    )
    ap.add_argument(
        "--device", help="the card, for meta.json files that name only cuda:0 (e.g. 'NVIDIA H200')"
    )
    a = ap.parse_args(argv)
    try:
        if a.device is not None and not a.device.strip():
            raise CurateError("--device: a card name such as 'NVIDIA H200', got an empty string")
        files = curate(
            Path(a.run),
            Path(a.out),
            parse_checks(a.check),
            unfinished=a.unfinished,
            device=a.device,
        )
    except CurateError as e:
        print(f"curate_tuning: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(files)} files under {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
