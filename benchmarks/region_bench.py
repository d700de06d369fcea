"""Time to a stability map (see cam_push/_bench_region.py)."""

from cam_push._bench_region import main

if __name__ == "__main__":
    raise SystemExit(main())
