"""Changes to the static settings of the controller's two QPs, for the benchmarks that time them.

The wrench QP (``wbc.WbcConfig.qp_settings``, Sec. II-B) and the motion QP
(``motion_opt.MotionOptConfig.qp_settings``, eqs. 13-17) are ``qp.QPSettings``: static, part of
the jit cache key. ``ControllerQP`` names the few fields the benchmarks vary
(``--wrench-linear-solver``, ``--wrench-check-interval``, ``--motion-check-interval``,
``--motion-active-set-iter``, ``--qp-unroll``); None keeps the controller's own value.
``add_arguments`` and ``from_args`` give every closed-loop benchmark (``benchmarks/
rollout_bench.py``, ``region_bench.py``, ``grad_bench.py``, ``profile_bench.py``) the same
options and the same one-line errors.
"""

from __future__ import annotations

import argparse
import dataclasses

from cam_push import qp
from cam_push.control import motion_opt, wbc

# An ADMM chunk longer than the controller's iteration budgets (200 each) would only be cut by
# them: the largest check interval worth asking for.
_MAX_CHECK_INTERVAL = min(
    wbc.WbcConfig().qp_settings.admm.max_iter,
    motion_opt.MotionOptConfig().qp_settings.admm.max_iter,
)


@dataclasses.dataclass(frozen=True)
class ControllerQP:
    """Static QP settings to change (None: the controller's own; hashable).

    Attributes:
      wrench_linear_solver: the wrench QP's ADMM linear solves, one of ``qp.LINEAR_SOLVERS``.
      wrench_check_interval: ADMM iterations of the wrench QP between two termination checks
        (``qp.ADMMSettings.check_interval``), 1..200.
      motion_check_interval: the same for the motion QP's box-QP ADMM, 1..200.
      motion_active_set_iter: active-set steps of the motion QP's box solver before its ADMM
        (``qp.BoxSettings.active_set_iter``), >= 0.
      unroll: both QPs' fixed-count inner loops as straight-line code (True) or as loops
        (False); ``QPSettings.unroll``, whose own default (None) unrolls on a GPU only.
    """

    wrench_linear_solver: str | None = None
    wrench_check_interval: int | None = None
    motion_check_interval: int | None = None
    motion_active_set_iter: int | None = None
    unroll: bool | None = None

    def __post_init__(self):
        if self.wrench_linear_solver not in (None, *qp.LINEAR_SOLVERS):
            raise ValueError(
                f"--wrench-linear-solver: one of {', '.join(qp.LINEAR_SOLVERS)}, not "
                f"{self.wrench_linear_solver!r}"
            )
        for name in ("wrench_check_interval", "motion_check_interval"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and 1 <= v <= _MAX_CHECK_INTERVAL):
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag}: an integer in 1..{_MAX_CHECK_INTERVAL}, not {v!r}")
        v = self.motion_active_set_iter
        if v is not None and not (isinstance(v, int) and v >= 0):
            raise ValueError(f"--motion-active-set-iter: an integer >= 0, not {v!r}")
        if self.unroll not in (None, False, True):
            raise ValueError(f"--qp-unroll: true or false, not {self.unroll!r}")

    def wbc(self, cfg: wbc.WbcConfig) -> wbc.WbcConfig:
        """``cfg`` with the wrench QP's settings changed."""
        s = cfg.qp_settings
        admm = _replace(
            s.admm,
            linear_solver=self.wrench_linear_solver,
            check_interval=self.wrench_check_interval,
        )
        s = _replace(s, admm=admm, unroll=self.unroll)
        return dataclasses.replace(cfg, qp_settings=s)

    def motion(self, cfg: motion_opt.MotionOptConfig) -> motion_opt.MotionOptConfig:
        """``cfg`` with the motion QP's settings changed."""
        s = cfg.qp_settings
        admm = _replace(s.admm, check_interval=self.motion_check_interval)
        box = _replace(s.box, active_set_iter=self.motion_active_set_iter)
        s = _replace(s, admm=admm, box=box, unroll=self.unroll)
        return dataclasses.replace(cfg, qp_settings=s)


def _replace(settings, **changes):
    """``settings`` (a frozen dataclass) with the fields of ``changes`` that are not None."""
    return dataclasses.replace(settings, **{k: v for k, v in changes.items() if v is not None})


def settings(w: wbc.WbcConfig, m: motion_opt.MotionOptConfig) -> dict:
    """The values in effect (the benchmarks' JSON keys)."""
    return {
        "wrench_linear_solver": w.qp_settings.admm.linear_solver,
        "wrench_check_interval": w.qp_settings.admm.check_interval,
        "motion_check_interval": m.qp_settings.admm.check_interval,
        "motion_active_set_iter": m.qp_settings.box.active_set_iter,
        "wrench_unroll": w.qp_settings.unrolled(),
        "motion_unroll": m.qp_settings.unrolled(),
    }


def add_arguments(ap: argparse.ArgumentParser, *, solver_list: bool = False) -> None:
    """The ``ControllerQP`` options; ``solver_list``: ``--wrench-linear-solver`` takes a
    comma-separated list (``bench rollout`` times each)."""
    solvers = " | ".join(qp.LINEAR_SOLVERS)
    ap.add_argument(
        "--wrench-linear-solver",
        default=None,
        help=f"{solvers}{', or a comma-separated list of them' if solver_list else ''}: the "
        f"wrench QP's ADMM linear solves (default: the controller's, {wbc.WRENCH_LINEAR_SOLVER})",
    )
    for name, default in (
        ("wrench", wbc.WbcConfig().qp_settings.admm.check_interval),
        ("motion", motion_opt.MotionOptConfig().qp_settings.admm.check_interval),
    ):
        ap.add_argument(
            f"--{name}-check-interval",
            type=_int_or_text,
            default=None,
            help=f"ADMM iterations of the {name} QP between termination checks "
            f"(default: the controller's, {default})",
        )
    ap.add_argument(
        "--motion-active-set-iter",
        type=_int_or_text,
        default=None,
        help="active-set steps of the motion QP's box solver before its ADMM (default: the "
        f"controller's, {motion_opt.MotionOptConfig().qp_settings.box.active_set_iter})",
    )
    ap.add_argument(
        "--qp-unroll",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="both QPs' fixed-count inner loops (ADMM chunks, Ruiz passes) as straight-line "
        "code, or (--no-qp-unroll) as loops (default: the controller's, unrolled on a GPU only)",
    )


def _int_or_text(text: str):
    # argparse's own type error prints the usage; the range check in ControllerQP gives the
    # project's one-line error for both a non-integer and an out-of-range value.
    try:
        return int(text)
    except ValueError:
        return text


def from_args(args: argparse.Namespace, linear_solver: str | None = None) -> ControllerQP:
    """``ControllerQP`` of parsed ``add_arguments`` options (``ValueError``: a one-line message
    naming the option). ``linear_solver`` replaces ``--wrench-linear-solver`` (one item of a
    list)."""
    return ControllerQP(
        wrench_linear_solver=linear_solver or args.wrench_linear_solver,
        wrench_check_interval=args.wrench_check_interval,
        motion_check_interval=args.motion_check_interval,
        motion_active_set_iter=args.motion_active_set_iter,
        unroll=args.qp_unroll,
    )


# No change: the controller's own settings (the default argument of the benchmarks' builders).
NO_CHANGE = ControllerQP()
