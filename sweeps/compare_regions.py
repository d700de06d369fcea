"""Compare two ``cam-push region`` maps of the same pushes: the independent check of a tuned
design (docs/tuning.md) against the paper's.

    python sweeps/compare_regions.py runs/tune_check_paper runs/tune_check_tuned \
        --names paper,tuned --json results/tuning/paper_ds_mu_cpu/region_check.json

Each argument is a region output directory (``boundary.parquet`` or ``boundary.csv``, and
``meta.json`` for the searched range). Prints, for each map, the worst direction and its max
recoverable impulse I* (N s), the mean I* over the directions and the cases that ended outside
the searched range; then the change of the worst-direction I* (the #7 acceptance: >= +10 %)
and the largest gains and losses per direction. ``--json`` writes the same as JSON.

The maps are of one (support, CAM) pair each, as the tuning checks are; with several, the
worst direction and the mean are taken over all of their rows. A case that already falls at
the range's ``min`` (``status: below_range``, I* NaN in the table)
counts as I* = ``min``; one that recovers at ``max`` (``above_range``) as ``max``: both are
bounds, and the printout says how many there are.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import pandas as pd

from cam_push.studies import files as _files

KEYS = ("support", "cam_enabled", "direction_deg")


class CompareError(ValueError):
    """Bad input: one line for the user (exit 2)."""


def load_map(path: Path) -> pd.DataFrame:
    """The boundary table of region output ``path``, I* of out-of-range cases set to the bound
    they reached (``min`` or ``max`` of the searched impulses, from ``meta.json``)."""
    if (path / "boundary.parquet").exists():
        t = pd.read_parquet(path / "boundary.parquet")
    elif (path / "boundary.csv").exists():
        t = pd.read_csv(path / "boundary.csv")
    else:
        raise CompareError(f"{path}: no boundary.parquet or boundary.csv (a cam-push region --out)")
    missing = [c for c in (*KEYS, "max_impulse_Ns", "upper_bracket_Ns", "status") if c not in t]
    if missing:
        raise CompareError(f"{path}: the boundary table lacks {', '.join(missing)}")
    lo, hi = 0.0, math.inf
    meta = path / "meta.json"
    if meta.exists():
        rng = json.loads(meta.read_text()).get("config", {}).get("push", {}).get("impulse_Ns")
        if isinstance(rng, list | tuple) and len(rng) == 2:
            lo, hi = float(rng[0]), float(rng[1])
    t = t.copy()
    t["istar_Ns"] = t["max_impulse_Ns"]
    t.loc[t["status"] == "below_range", "istar_Ns"] = lo
    t.loc[t["status"] == "above_range", "istar_Ns"] = hi
    return t


def summary(t: pd.DataFrame) -> dict:
    """Worst direction, its I*, the mean I* and the out-of-range counts of one map."""
    k = int(t["istar_Ns"].to_numpy().argmin())
    return {
        "worst_direction_deg": float(t["direction_deg"].iloc[k]),
        "worst_istar_Ns": float(t["istar_Ns"].iloc[k]),
        "mean_istar_Ns": float(t["istar_Ns"].mean()),
        "directions": len(t),
        "below_range": int((t["status"] == "below_range").sum()),
        "above_range": int((t["status"] == "above_range").sum()),
    }


def compare(base: pd.DataFrame, other: pd.DataFrame, names=("base", "other")) -> dict:
    """Both summaries, the worst-direction change (N s and %) and the per-direction changes.

    The maps must cover the same cases (support, CAM, direction), or the comparison is not of
    the same pushes.
    """
    a = base.set_index(list(KEYS))["istar_Ns"]
    b = other.set_index(list(KEYS))["istar_Ns"]
    if set(a.index) != set(b.index):
        raise CompareError("the two maps cover different (support, cam_enabled, direction) cases")
    sa, sb = summary(base), summary(other)
    d = (b - a.reindex(b.index)).rename("change_Ns")
    per = d.reset_index().sort_values("change_Ns")
    return {
        names[0]: sa,
        names[1]: sb,
        "worst_change_Ns": sb["worst_istar_Ns"] - sa["worst_istar_Ns"],
        "worst_change_pct": 100.0 * (sb["worst_istar_Ns"] / sa["worst_istar_Ns"] - 1.0)
        if sa["worst_istar_Ns"] > 0
        else float("nan"),
        "mean_change_Ns": sb["mean_istar_Ns"] - sa["mean_istar_Ns"],
        "per_direction": [
            {"direction_deg": float(r.direction_deg), "change_Ns": float(r.change_Ns)}
            for r in per.itertuples()
        ],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base", help="region output directory of the reference design")
    ap.add_argument("other", help="region output directory of the design to compare")
    ap.add_argument("--names", default="base,other", help="two labels, comma-separated")
    ap.add_argument("--json", help="write the comparison here as JSON")
    a = ap.parse_args(argv)
    names = tuple(a.names.split(","))
    try:
        if len(names) != 2 or not all(names) or names[0] == names[1]:
            raise CompareError(f"--names: two different labels, got {a.names!r}")
        res = compare(load_map(Path(a.base)), load_map(Path(a.other)), names)
    except CompareError as e:
        print(f"compare_regions: error: {e}", file=sys.stderr)
        return 2
    for n in names:
        s = res[n]
        print(
            f"{n}: worst {s['worst_istar_Ns']:.2f} N s at {s['worst_direction_deg']:g} deg, "
            f"mean {s['mean_istar_Ns']:.2f} N s over {s['directions']} directions "
            f"({s['below_range']} below, {s['above_range']} above the range)"
        )
    print(
        f"worst direction: {res['worst_change_Ns']:+.2f} N s ({res['worst_change_pct']:+.1f} %), "
        f"mean {res['mean_change_Ns']:+.2f} N s"
    )
    per = res["per_direction"]
    losses = [p for p in per if p["change_Ns"] < 0][:3]
    gains = [p for p in per if p["change_Ns"] > 0][-3:][::-1]
    for label, ps in (("largest losses", losses), ("largest gains", gains)):
        items = ", ".join(f"{p['direction_deg']:g} deg {p['change_Ns']:+.2f}" for p in ps)
        print(f"{label}: {items or 'none'}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(_files.dumps(res, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
