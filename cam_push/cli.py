"""The ``cam-push`` command line.

Bad input never produces a traceback: it prints one line naming the field and what is allowed,
and exits with status 2 (see ``cam_push.config.ConfigError``).
"""

from __future__ import annotations

import argparse
import json
import sys


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


def _cmd_model(args: argparse.Namespace) -> int:
    """Print the TORO model's facts; with --check, also simulate a 2 s joint-PD hold."""
    import mujoco
    import numpy as np

    from cam_push import toro

    m = toro.load_model()
    d = mujoco.MjData(m)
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
        if args.check:
            q0 = d.qpos[7:].copy()
            lo, hi = m.actuator_ctrlrange.T
            for _ in range(int(2.0 / m.opt.timestep)):
                d.ctrl[:] = np.clip(-800.0 * (d.qpos[7:] - q0) - 20.0 * d.qvel[6:], lo, hi)
                mujoco.mj_step(m, d)
            kf["pd_hold_2s_pelvis_height_m"] = round(float(d.qpos[2]), 4)
        facts["keyframes"][name] = kf
    print(json.dumps(facts, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cam-push", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    pm = sub.add_parser("model", help="print the TORO model's facts")
    pm.add_argument("--check", action="store_true", help="also run a 2 s joint-PD hold")
    pm.set_defaults(func=_cmd_model)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except UsageError as e:
        print(f"cam-push: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
