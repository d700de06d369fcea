"""The closed-loop benchmarks' changes to the controller's QP settings
(``benchmarks/controller_qp.py``)."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from benchmarks import controller_qp
from benchmarks.controller_qp import ControllerQP
from cam_push.control import motion_opt, wbc


def test_no_change_keeps_the_controllers_settings():
    for support in ("double", "single_right"):
        w, m = wbc.WbcConfig(support=support), motion_opt.MotionOptConfig(support=support)
        assert controller_qp.NO_CHANGE.wbc(w) == w
        assert controller_qp.NO_CHANGE.motion(m) == m


def test_each_field_reaches_its_qp_and_nothing_else():
    c = ControllerQP(
        wrench_linear_solver="cholesky",
        wrench_check_interval=5,
        motion_check_interval=7,
        motion_active_set_iter=3,
        unroll=True,
    )
    w0, m0 = wbc.WbcConfig(support="single_right"), motion_opt.MotionOptConfig("single_right")
    w, m = c.wbc(w0), c.motion(m0)
    ws, ms = w0.qp_settings, m0.qp_settings
    assert w.qp_settings == dataclasses.replace(
        ws,
        admm=dataclasses.replace(ws.admm, linear_solver="cholesky", check_interval=5),
        unroll=True,
    )
    assert m.qp_settings == dataclasses.replace(
        ms,
        admm=dataclasses.replace(ms.admm, check_interval=7),
        box=dataclasses.replace(ms.box, active_set_iter=3),
        unroll=True,
    )
    assert (w.support, m.support) == ("single_right", "single_right")
    assert dataclasses.replace(w, qp_settings=w0.qp_settings) == w0
    assert dataclasses.replace(m, qp_settings=m0.qp_settings) == m0
    assert controller_qp.settings(w, m) == {
        "wrench_linear_solver": "cholesky",
        "wrench_check_interval": 5,
        "motion_check_interval": 7,
        "motion_active_set_iter": 3,
        "wrench_unroll": True,
        "motion_unroll": True,
    }


@pytest.mark.parametrize(
    ("field", "value", "flag", "allowed"),
    [
        ("wrench_linear_solver", "lu", "--wrench-linear-solver", "inverse, inverse_refined"),
        ("wrench_check_interval", 0, "--wrench-check-interval", "1..200"),
        ("motion_check_interval", 201, "--motion-check-interval", "1..200"),
        ("motion_check_interval", "ten", "--motion-check-interval", "1..200"),
        ("motion_active_set_iter", -1, "--motion-active-set-iter", ">= 0"),
        ("unroll", "yes", "--qp-unroll", "true or false"),
    ],
)
def test_bad_values_name_the_option_and_its_range(field, value, flag, allowed):
    with pytest.raises(ValueError) as e:
        ControllerQP(**{field: value})
    msg = str(e.value)
    assert msg.startswith(flag + ":") and allowed in msg and "\n" not in msg


def test_arguments_parse_to_the_changes():
    ap = argparse.ArgumentParser()
    controller_qp.add_arguments(ap, solver_list=True)
    args = ap.parse_args(["--wrench-check-interval", "5", "--motion-active-set-iter", "2"])
    assert controller_qp.from_args(args) == ControllerQP(
        wrench_check_interval=5, motion_active_set_iter=2
    )
    assert controller_qp.from_args(ap.parse_args(["--qp-unroll"])) == ControllerQP(unroll=True)
    no = controller_qp.from_args(ap.parse_args(["--no-qp-unroll"]))
    assert no == ControllerQP(unroll=False)
    assert not no.wbc(wbc.WbcConfig()).qp_settings.unrolled()
    # one item of a --wrench-linear-solver list replaces the option's text
    args = ap.parse_args(["--wrench-linear-solver", "inverse,cholesky"])
    assert controller_qp.from_args(args, "cholesky").wrench_linear_solver == "cholesky"
    with pytest.raises(ValueError, match=r"--wrench-check-interval: an integer in 1\.\.200"):
        controller_qp.from_args(ap.parse_args(["--wrench-check-interval", "x"]))
