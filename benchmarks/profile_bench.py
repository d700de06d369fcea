"""Where a closed-loop tick's time goes, stage by stage (see cam_push/_bench_profile.py)."""

from cam_push._bench_profile import main

if __name__ == "__main__":
    raise SystemExit(main())
