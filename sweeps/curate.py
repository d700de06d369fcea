"""Turn a sweep's bulky table into the small curated outputs under ``results/``.

    python sweeps/curate.py runs/paper_ds --out results/sweeps/paper_ds

reads ``DIR/results.parquet`` and ``DIR/meta.json`` (written by ``cam-push sweep``) and writes:

* ``boundary.csv``: per setting (every swept parameter except the impulse), the largest impulse
  below which every impulse of the grid recovered (``cam_push.studies.sweep.boundary``);
* ``recovered_share.csv``: the recovered share per impulse and setting of the static keys
  (support, CAM) and the model keys;
* ``polar.png``: the boundary vs push direction, one line per setting (if directions vary);
* with the criteria's slack columns (``cam-push sweep``'s ``slack_*``): ``criteria.csv``, per
  rollout the setting, impulse, status, the criterion with the smallest slack (``limiting``:
  for a fallen run, the one that ended it, unless another was violated later) and the slacks;
  ``failures.csv``, per setting the first failure on the impulse grid, the largest recovered
  impulse, the recovered share and the fallen runs per limiting criterion;
* ``meta.json``: the source run's config hash, rollouts, device, versions, start/end times.

The sweep table itself (``results.parquet``) stays out of git.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from cam_push.sim.metrics import SLACK_NAMES
from cam_push.studies import files as _files
from cam_push.studies import sweep, sweep_config


def swept(table: pd.DataFrame) -> list[str]:
    """Parameter columns that take more than one value in ``table`` (a table written before a
    column existed simply lacks it)."""
    return [c for c in sweep_config.PARAM_COLUMNS if c in table and table[c].nunique() > 1]


def curate(src: Path, out: Path) -> dict:
    table = pd.read_parquet(src / "results.parquet")
    meta = json.loads((src / "meta.json").read_text())
    keys = [c for c in swept(table) if c != "impulse_Ns"]
    out.mkdir(parents=True, exist_ok=True)
    bnd = sweep.boundary(table, keys) if keys else sweep.boundary(table.assign(all=0), ["all"])
    bnd.to_csv(out / "boundary.csv", index=False, float_format="%.4g")
    static = [c for c in ("support", "cam_enabled") if c in keys]
    share = table.groupby([*static, "impulse_Ns"], observed=True)["recovered"].mean()
    share.rename("recovered_share").reset_index().to_csv(
        out / "recovered_share.csv", index=False, float_format="%.4g"
    )
    if all(f"slack_{k}" in table for k in SLACK_NAMES):
        write_criteria(table, keys, out)
    if "direction_deg" in keys:
        plot_polar(bnd, [k for k in keys if k != "direction_deg"], out / "polar.png", meta)
    status = table["status"].astype(str).value_counts().to_dict()
    small = {
        "source": str(src),
        "name": meta["config"]["name"],
        "config_hash": meta["config_hash"],
        "n_rollouts": len(table),
        "status_counts": {k: int(v) for k, v in status.items()},
        "precision": meta.get("precision"),
        "device": meta.get("device"),
        "versions": meta.get("versions"),
        "git_commit": meta.get("git_commit"),
        # commit, dirty flag and the package's source digest (provenance.record)
        "code": meta.get("provenance", {}).get("code"),
        "start": meta.get("start"),
        "end": meta.get("end"),
        "config": meta["config"],
    }
    (out / "meta.json").write_text(_files.dumps(small, indent=2) + "\n")
    return small


def write_criteria(table: pd.DataFrame, keys: list[str], out: Path) -> None:
    """``criteria.csv`` and ``failures.csv`` (module docstring) from the slack columns."""
    cols = [f"slack_{k}" for k in SLACK_NAMES]
    limiting = table[cols].idxmin(axis=1).str.removeprefix("slack_")
    rows = table[[*keys, "impulse_Ns", "status"]].assign(
        limiting=limiting.where(table[cols].notna().all(axis=1), "diverged")
    )
    rows = pd.concat([rows, table[cols]], axis=1).sort_values([*keys, "impulse_Ns"])
    rows.to_csv(out / "criteria.csv", index=False, float_format="%.4g")
    data = rows.assign(recovered=table["recovered"], status=rows["status"].astype(str))
    summary = []
    for key, g in data.groupby(keys, observed=True) if keys else [((), data)]:
        key = key if isinstance(key, tuple) else (key,)
        failed = g[~g.recovered]
        entry = dict(zip(keys, key, strict=True))
        entry["first_failure_Ns"] = failed.impulse_Ns.min()  # NaN where none failed
        entry["max_recovered_Ns"] = g.impulse_Ns[g.recovered].max()  # NaN where none recovered
        entry["recovered_share"] = g.recovered.mean()
        fell = failed[failed.status == "fell"]
        for k in SLACK_NAMES:
            entry[f"fell_{k}"] = int((fell.limiting == k).sum())
        for k in ("diverged", "not_settled"):
            entry[k] = int((failed.status == k).sum())
        summary.append(entry)
    pd.DataFrame(summary).to_csv(out / "failures.csv", index=False, float_format="%.4g")


def plot_polar(bnd: pd.DataFrame, keys: list[str], path: Path, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.5, 6.5))
    ax = fig.add_subplot(projection="polar")
    groups = bnd.groupby(keys, observed=True) if keys else [((), bnd)]
    for key, g in groups:
        g = g.sort_values("direction_deg")
        th = np.deg2rad(g.direction_deg.to_numpy())
        r = g.max_impulse_Ns.to_numpy()
        th, r = np.r_[th, th[:1] + 2 * np.pi], np.r_[r, r[:1]]  # close the circle
        key = key if isinstance(key, tuple) else (key,)
        label = ", ".join(f"{k} {v}" for k, v in zip(keys, key, strict=True)) or "all"
        ax.plot(th, r, marker="o", ms=2.5, label=label)
    ax.set_theta_zero_location("N")  # 0 deg: push from behind (+x), at the top
    ax.set_title(
        f"{meta['config']['name']}: max recoverable impulse (N s) vs push direction\n"
        f"{meta.get('device', '?')}, {meta.get('precision', '?')}",
        fontsize=9,
    )
    ax.legend(loc="lower left", bbox_to_anchor=(-0.15, -0.2), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a finished `cam-push sweep` output directory")
    p.add_argument("--out", type=Path, required=True, help="curated output directory")
    args = p.parse_args(argv)
    info = curate(args.run, args.out)
    print(f"curated {info['n_rollouts']} rollouts of {info['name']} into {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
