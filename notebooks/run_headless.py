"""Run a notebook's code cells as one Python script, where Jupyter is not installed (the GPU
machine has JAX, numpy, pandas and matplotlib, but no kernel).

    python notebooks/run_headless.py NOTEBOOK.ipynb [--stop-before TEXT]

The code cells run in order in one namespace, with the working directory at the notebook's
folder (as a kernel started there), matplotlib's non-interactive backend, and, when IPython is
missing, ``IPython.display.display`` as a plain ``print`` (and ``Video`` as its file's path).
``--stop-before TEXT`` stops at the first markdown cell that starts with TEXT (e.g. ``"## 3."``:
sections 1-2 only). Figures are saved by the notebook's own ``save`` (see its
``CAM_PUSH_FIGURES_DIR``); outputs are printed. The test suite executes the notebooks with a real
kernel (tests/test_notebooks.py); this is for the full-size runs on a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import types
from pathlib import Path


def _install_display_fallback() -> None:
    try:
        import IPython.display  # noqa: F401
    except ImportError:
        ipy = types.ModuleType("IPython")
        disp = types.ModuleType("IPython.display")
        disp.display = lambda *objs, **_: [print(o) for o in objs]
        disp.Video = lambda data=None, **_: f"<video {data}>"
        ipy.display = disp
        # matplotlib probes sys.modules["IPython"] when one is there: get_ipython() for a REPL
        # display hook (None: no shell) and version_info (>= 8.24: it leaves the backend alone).
        # Without them pyplot failed on the GPU machine.
        ipy.get_ipython = lambda: None
        ipy.version_info = (8, 24, 0, "final", 0)
        sys.modules["IPython"], sys.modules["IPython.display"] = ipy, disp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebook", type=Path)
    ap.add_argument("--stop-before", default=None, help="stop at the markdown cell starting so")
    a = ap.parse_args(argv)
    nb = json.loads(a.notebook.read_text())
    os.environ.setdefault("MPLBACKEND", "Agg")
    _install_display_fallback()
    os.chdir(a.notebook.resolve().parent)
    ns: dict = {"__name__": "__main__"}
    t0 = time.perf_counter()
    for k, cell in enumerate(nb["cells"]):
        text = "".join(cell["source"])
        if cell["cell_type"] == "markdown":
            if a.stop_before and text.lstrip().startswith(a.stop_before):
                print(f"[run_headless] stopped before cell {k}: {text.splitlines()[0]}")
                break
            continue
        if cell["cell_type"] != "code":
            continue
        print(f"[run_headless] cell {k} ({time.perf_counter() - t0:.0f} s)", flush=True)
        exec(compile(text, f"{a.notebook.name}[cell {k}]", "exec"), ns)  # noqa: S102
    print(f"[run_headless] done in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
