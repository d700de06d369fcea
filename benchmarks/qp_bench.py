"""QP solver benchmark: ``python benchmarks/qp_bench.py --batch 1,256 --json out.json``.

Same as ``cam-push bench qp``; the logic lives in :mod:`cam_push._bench_qp`.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from cam_push._bench_qp import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
