"""Bare MJX vs closed-loop throughput (see cam_push/_bench_rollout.py)."""

from cam_push._bench_rollout import main

if __name__ == "__main__":
    raise SystemExit(main())
