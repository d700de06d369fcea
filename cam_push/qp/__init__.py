"""Batched, differentiable dense QP solvers for the controller's QPs (docs/qp.md).

Problem (OSQP form)::

    minimize    1/2 x'Px + q'x
    subject to  l <= Ax <= u          (equalities: l = u; one-sided rows: -inf / +inf)

:func:`solve_qp` solves one problem (every argument can be :func:`jax.vmap`-ed; pure and
jit-able), :func:`solve_qp_batch` a batch with its slow problems compacted, and
:func:`solve_box_qp` problems with ``lb <= x <= ub`` only, with a cheaper method. Settings:
:class:`QPSettings` (static: one settings type per method and stage, :class:`ADMMSettings`,
:class:`IPMSettings`, :class:`PolishSettings`, :class:`BoxSettings`; :class:`BatchSettings` for
the batch's stages) and :class:`Tolerances` (traced where passed as an argument).

Modules, by role: :mod:`~cam_push.qp.types` (containers), :mod:`~cam_push.qp.scaling`,
:mod:`~cam_push.qp.linalg`, :mod:`~cam_push.qp.control` (vmap-aware control flow),
:mod:`~cam_push.qp.admm`, :mod:`~cam_push.qp.ipm`, :mod:`~cam_push.qp.polish`,
:mod:`~cam_push.qp.implicit` (derivatives), :mod:`~cam_push.qp.solve` (:func:`solve_qp`),
:mod:`~cam_push.qp.batch` (:func:`solve_qp_batch`), :mod:`~cam_push.qp.box`
(:func:`solve_box_qp`), :mod:`~cam_push.qp.problems` (random test problems).
"""

from cam_push.qp import (
    admm,
    batch,
    box,
    control,
    implicit,
    ipm,
    linalg,
    polish,
    problems,
    scaling,
    solve,
    types,
)
from cam_push.qp.batch import solve_qp_batch
from cam_push.qp.box import solve_box_qp
from cam_push.qp.solve import solve_qp
from cam_push.qp.types import (
    DUAL_INFEASIBLE,
    IPM_FORMS,
    LINEAR_SOLVERS,
    MAX_ITER_REACHED,
    METHODS,
    PRIMAL_INFEASIBLE,
    SCHUR_ROWS,
    SKIPPED,
    SOLVED,
    ADMMSettings,
    BatchSettings,
    BoxSettings,
    IPMSettings,
    PolishSettings,
    QPSettings,
    QPSolution,
    QPState,
    Tolerances,
)

__all__ = [
    "DUAL_INFEASIBLE",
    "IPM_FORMS",
    "LINEAR_SOLVERS",
    "MAX_ITER_REACHED",
    "METHODS",
    "PRIMAL_INFEASIBLE",
    "SCHUR_ROWS",
    "SKIPPED",
    "SOLVED",
    "ADMMSettings",
    "BatchSettings",
    "BoxSettings",
    "IPMSettings",
    "PolishSettings",
    "QPSettings",
    "QPSolution",
    "QPState",
    "Tolerances",
    "admm",
    "batch",
    "box",
    "control",
    "implicit",
    "ipm",
    "linalg",
    "polish",
    "problems",
    "scaling",
    "solve",
    "solve_box_qp",
    "solve_qp",
    "solve_qp_batch",
    "types",
]
