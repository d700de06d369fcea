"""A region config for a tuned design: a template region config with its ``controller:``
replaced by the one of ``cam-push tune``'s ``tuned.yaml``.

    python sweeps/tuned_region.py results/tuning/paper_ds/tuned.yaml \
        configs/region_tune_check.yaml --out runs/tune_check_tuned.yaml
    cam-push region runs/tune_check_tuned.yaml --out runs/tune_check_tuned

``--set KEY=VALUE`` changes a setting of the template first, as ``cam-push region --set`` does
(``--set batch_size=36``: the CPU-sized check). The result is validated with
``region.load_region_config`` before it is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from cam_push.studies import config, region

KEYS = ("alpha", "beta", "mu", "kp", "ql", "qp", "ka")


def tuned_region(tuned: dict, template: dict) -> dict:
    """``template`` with ``controller`` = the tuned design (CAM on) and ``name`` + ``_tuned``."""
    ctrl = tuned.get("controller")
    if not isinstance(ctrl, dict):
        raise config.ConfigError("controller", "tuned.yaml has no controller: mapping")
    out = dict(template)
    out["name"] = f"{template.get('name', 'region')}_tuned"
    out["controller"] = {"cam_enabled": True} | {k: ctrl[k] for k in KEYS if k in ctrl}
    region.load_region_config(out)  # raises ConfigError naming the field
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tuned", help="tuned.yaml written by cam-push tune")
    ap.add_argument("template", help="a region config (configs/region_tune_check.yaml)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="KEY=VALUE",
        help="change one setting of the template, as cam-push region --set does (repeatable)",
    )
    ap.add_argument("--out", required=True, help="the region config to write")
    a = ap.parse_args(argv)
    try:
        doc = tuned_region(
            config.read_mapping(Path(a.tuned)),
            config.apply_overrides(Path(a.template), a.overrides),
        )
    except config.ConfigError as e:
        given = config.override_source(e.field, a.overrides)
        print(
            f"tuned_region: error: {e}" + (f" (from --set {given})" if given else ""),
            file=sys.stderr,
        )
        return 2
    sets = "".join(f" --set {o}" for o in a.overrides)
    Path(a.out).write_text(
        f"# from {a.tuned} and {a.template}{sets} (sweeps/tuned_region.py)\n"
        + yaml.safe_dump(doc, sort_keys=False)
    )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
