"""Collect a ``cam-push tune`` run and its independent region checks into a small curated
directory under ``results/tuning/`` (what docs/tuning.md and notebook 03 cite).

    python sweeps/curate_tuning.py runs/tune_mu_cpu --out results/tuning/paper_ds_mu_cpu \
        --check paper=runs/check_paper --check tuned=runs/check_tuned

copies the run's ``history.parquet``, ``tuned.yaml``, ``convergence.png`` and ``meta.json`` (not
its ``checkpoint.npz``, which only resumes a run), and each ``--check NAME=DIR`` (a ``cam-push
region --out``) as ``region_check_NAME/`` with ``boundary.csv`` (from ``boundary.parquet``),
``meta.json`` and ``region.png``. With two checks it also writes ``region_check.json``, the
comparison of the second against the first (``sweeps/compare_regions.py``: worst direction,
mean, per direction). Bad input: one line, exit 2, and nothing written.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pandas as pd

RUN_FILES = ("history.parquet", "tuned.yaml", "convergence.png", "meta.json")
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


def curate(run: Path, out: Path, checks: list[tuple[str, Path]]) -> list[Path]:
    """Copy the run and its checks into ``out``; returns the files written."""
    missing = [f for f in RUN_FILES if not (run / f).exists()]
    if missing:
        raise CurateError(f"{run}: not a finished cam-push tune --out (no {', '.join(missing)})")
    for name, d in checks:
        if not (d / "boundary.parquet").exists():
            raise CurateError(
                f"--check {name}: {d} has no boundary.parquet (a cam-push region --out)"
            )
    cmp = None
    if len(checks) == 2:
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
    for f in RUN_FILES:
        shutil.copy2(run / f, out / f)
        written.append(out / f)
    for name, d in checks:
        dst = out / f"region_check_{name}"
        dst.mkdir(exist_ok=True)
        pd.read_parquet(d / "boundary.parquet").to_csv(dst / "boundary.csv", index=False)
        written.append(dst / "boundary.csv")
        for f in CHECK_FILES:
            if (d / f).exists():
                shutil.copy2(d / f, dst / f)
                written.append(dst / f)
    if cmp is not None:
        (out / "region_check.json").write_text(json.dumps(cmp, indent=1) + "\n")
        written.append(out / "region_check.json")
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="the cam-push tune --out directory")
    ap.add_argument("--out", required=True, help="the curated directory to write")
    ap.add_argument(
        "--check", action="append", default=[], help="NAME=DIR of a cam-push region --out"
    )
    a = ap.parse_args(argv)
    try:
        files = curate(Path(a.run), Path(a.out), parse_checks(a.check))
    except CurateError as e:
        print(f"curate_tuning: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(files)} files under {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
