"""Forward-mode gradient cost vs the primal rollout (see cam_push/_bench_grad.py)."""

from cam_push._bench_grad import main

if __name__ == "__main__":
    raise SystemExit(main())
