"""The notebooks under notebooks/: committed without outputs, and each runs top to bottom in
quick mode (``CAM_PUSH_QUICK=1``: tiny batches and horizons) without a cell error.

Each notebook runs in its own kernel (nbclient) with the repository's ``notebooks/`` folder as
working directory and ``CAM_PUSH_FIGURES_DIR`` pointing to a temporary folder, so nothing is
written under ``results/``. The kernels share compiled rollouts only through the persistent
compilation cache the notebooks enable (``cam_push._cache``).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 600  # a cold compile of a batched rollout takes about a minute on a CPU
RESULTS = NB_DIR.parent / "results"


def _results_snapshot() -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in RESULTS.rglob("*") if p.is_file()}


def test_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_cam_phases.ipynb", "02_stability_regions.ipynb"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        assert cell.get("outputs", []) == [], f"{path.name}: cell {i} has outputs"
        assert cell.get("execution_count") is None, f"{path.name}: cell {i} has an execution count"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_runs_in_quick_mode(path, tmp_path, monkeypatch):
    # The kernel inherits this process's environment (JAX_PLATFORMS=cpu from conftest).
    monkeypatch.setenv("CAM_PUSH_QUICK", "1")
    monkeypatch.setenv("CAM_PUSH_FIGURES_DIR", str(tmp_path / "figures"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    before = _results_snapshot()
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(NB_DIR)}},
    )
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) on any cell error
    wall = time.perf_counter() - t0
    print(f"{path.name}: {wall:.0f} s in quick mode")
    figures = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert figures, f"{path.name} saved no figure"
    prefix = path.name.split("_")[0] + "_"
    assert all(f.startswith(prefix) for f in figures), figures
    assert _results_snapshot() == before, "the notebook wrote under results/"


def test_run_headless_without_ipython(tmp_path):
    """``notebooks/run_headless.py`` on a machine without IPython (the GPU machine): pyplot and
    ``IPython.display.display`` work through its fallback, and ``--stop-before`` stops there."""
    import json
    import os
    import subprocess
    import sys

    # A package named IPython that cannot be imported: as if it were not installed.
    (tmp_path / "IPython").mkdir()
    (tmp_path / "IPython" / "__init__.py").write_text("raise ImportError('no IPython here')\n")
    cells = [
        ("code", "import matplotlib.pyplot as plt\nfrom IPython.display import display\n"),
        ("code", "fig = plt.figure()\nplt.plot([0, 1])\nfig.savefig('fig.png')\n"),
        ("code", "display('shown')\n"),
        ("markdown", "## 3. not run"),
        ("code", "raise RuntimeError('ran past --stop-before')\n"),
    ]
    nb = {
        "cells": [
            {"cell_type": t, "metadata": {}, "source": s}
            | ({"outputs": [], "execution_count": None} if t == "code" else {})
            for t, s in cells
        ],
        "metadata": {},
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    path = tmp_path / "nb.ipynb"
    path.write_text(json.dumps(nb))
    env = os.environ | {"PYTHONPATH": str(tmp_path)}
    env.pop("MPLBACKEND", None)
    out = subprocess.run(
        [sys.executable, str(NB_DIR / "run_headless.py"), str(path), "--stop-before", "## 3."],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "shown" in out.stdout
    assert "stopped before cell 3" in out.stdout
    assert (tmp_path / "fig.png").stat().st_size > 0


def test_the_documented_commands_are_installed_by_the_dev_extra():
    """notebooks/README.md's `jupyter lab` and `jupyter execute` come with `pip install
    .[dev]` (pyproject's dev extra, pinned in constraints.txt) and run."""
    import re
    import subprocess
    import sys
    import tomllib

    readme = (NB_DIR / "README.md").read_text()
    assert ".venv/bin/jupyter lab notebooks/" in readme
    assert "CAM_PUSH_QUICK=1 .venv/bin/jupyter execute notebooks/" in readme
    assert "nbconvert" not in readme
    root = NB_DIR.parent
    dev = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[<>=\[ ]", d)[0].lower() for d in dev["dev"]}
    assert {"jupyterlab", "nbclient", "ipykernel"} <= names
    pins = {line.split("==")[0].lower() for line in (root / "constraints.txt").read_text().split()}
    assert {"jupyterlab", "nbclient", "ipykernel"} <= pins
    jupyter = Path(sys.executable).with_name("jupyter")
    for args in (["lab", "--version"], ["execute", "--help"]):
        p = subprocess.run([str(jupyter), *args], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, (args, p.stderr[-2000:])


def _title_calls(source: str):
    """The text of every title a cell sets (``set_title``, ``suptitle``, ``title``)."""
    import ast

    for node in ast.walk(ast.parse(source)):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr in ("set_title", "suptitle", "title")
            and node.args
        ):
            yield ast.unparse(node.args[0])


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_figure_titles_name_no_internal_paths_or_runs(path):
    """A title says what a figure shows; the data's folder or run name is printed instead."""
    nb = nbformat.read(path, as_version=4)
    titles = [t for c in nb.cells if c.cell_type == "code" for t in _title_calls(c.source)]
    assert titles
    for t in titles:
        assert not any(bad in t for bad in ("_src", "results/", "_run", "RESULTS")), t
