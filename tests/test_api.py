"""The package's public names: each one in ``cam_push.__all__`` resolves to the object its
module defines, and ``import cam_push`` stays cheap (no JAX, no MuJoCo)."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import cam_push


def test_all_is_the_lazy_names_and_the_version():
    assert len(cam_push.__all__) == len(set(cam_push.__all__))
    assert set(cam_push.__all__) == set(cam_push._SOURCES) | {"__version__"}


@pytest.mark.parametrize("name", cam_push.__all__)
def test_every_public_name_resolves(name):
    value = getattr(cam_push, name)
    if name == "__version__":
        assert isinstance(value, str) and value
        return
    module = importlib.import_module(cam_push._SOURCES[name])
    assert value is getattr(module, name)
    assert name in dir(cam_push)


def test_star_import_gives_every_public_name():
    scope: dict = {}
    exec("from cam_push import *", scope)
    assert set(cam_push.__all__) <= set(scope)


def test_the_qp_entry_points_are_attributes_of_the_qp_module():
    from cam_push import qp

    for name in ("solve_qp", "solve_qp_batch", "solve_box_qp", "QPSettings"):
        assert getattr(cam_push, name) is getattr(qp, name)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cam_push.nope  # noqa: B018


def test_submodules_still_import_by_name():
    from cam_push.sim import rollout
    from cam_push.studies import config, gradients

    assert rollout.Simulator is cam_push.Simulator
    assert gradients.make_margin_grad is cam_push.make_margin_grad
    assert config.load_config is cam_push.load_config


def test_importing_the_package_imports_neither_jax_nor_mujoco():
    code = (
        "import sys, cam_push; "
        "print(sorted(m for m in ('jax', 'mujoco', 'numpy', 'yaml') if m in sys.modules))"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert p.stdout.strip() == "[]", p.stdout
