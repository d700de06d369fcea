"""The package's install: pins for every declared dependency, and a quiet editable install."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    return re.sub(r"[-_.]+", "-", re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0]).lower()


def test_every_declared_dependency_has_an_exact_pin():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = {_name(r) for r in project["dependencies"]}
    for extra, reqs in project["optional-dependencies"].items():
        if extra != "cuda":  # jax[cuda12]'s wheels: pinned where a GPU machine installs them
            declared |= {_name(r) for r in reqs}
    pins = {
        _name(line): line.split("==", 1)[1]
        for line in (ROOT / "constraints.txt").read_text().split()
        if "==" in line
    }
    assert not declared - set(pins), sorted(declared - set(pins))
    assert "jupyterlab" in declared  # notebooks/README.md's `jupyter lab`


def test_the_editable_install_is_a_plain_pth_entry():
    """``package-dir = {"" = "."}``: setuptools then installs ``pip install -e .`` as a ``.pth``
    entry for the project folder, without the warning banner its import-hook strategy prints
    (``Please be careful with folders in your working directory ...``) on every ``make``."""
    st = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert st["package-dir"] == {"": "."}
    assert st["packages"]["find"]["include"] == ["cam_push*"]


def test_the_package_imports_no_development_dependency():
    """The installed package (``cam_push``) works on a plain install: no module of it imports
    a package that only the ``dev`` extra installs (qpsolvers, jaxopt, pytest, ...). The
    benchmarks that use them live in ``benchmarks/``, outside the package."""
    import ast

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    other = {_name(r) for k, reqs in extras.items() if k != "dev" for r in reqs}
    dev_only = (
        {_name(r) for r in extras["dev"]} - other - {_name(r) for r in project["dependencies"]}
    )
    dev_only = {n.replace("-", "_") for n in dev_only}
    assert {"qpsolvers", "jaxopt"} <= dev_only
    for path in sorted((ROOT / "cam_push").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for name in names:
                assert name.split(".")[0] not in dev_only, (path.relative_to(ROOT), name)
    assert not list((ROOT / "cam_push").glob("_bench*.py"))
