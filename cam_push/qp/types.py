"""Containers of the QP solvers: status codes, the solution, the tolerances and the settings.

Problem (OSQP form)::

    minimize    1/2 x'Px + q'x
    subject to  l <= Ax <= u          (equalities: l = u; one-sided rows: -inf / +inf)

with ``P: (n, n)`` symmetric positive semidefinite, ``q: (n,)``, ``A: (m, n)``, ``l, u: (m,)``.

Settings are split by what they configure: :class:`Tolerances` (the termination and
infeasibility tests; a pytree of floats, so they can be traced), and frozen, hashable
dataclasses for everything that shapes the compiled program: :class:`ADMMSettings`,
:class:`IPMSettings`, :class:`PolishSettings`, :class:`BoxSettings` (one per method and stage),
gathered in :class:`QPSettings`, and :class:`BatchSettings` for :func:`solve_qp_batch`'s stages.
Iteration counts and modes are static (a change recompiles); so are the methods' float
parameters (``rho``, ``sigma``, ``alpha``, ``delta``, ...), which set each iteration's
arithmetic.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

# Status codes (int32 in QPSolution.status).
SOLVED = 0  #: primal and dual residuals within tolerance
MAX_ITER_REACHED = 1  #: iteration budget spent; x is the last (finite) iterate
PRIMAL_INFEASIBLE = 2  #: OSQP certificate: no x satisfies l <= Ax <= u
DUAL_INFEASIBLE = 3  #: OSQP certificate: objective unbounded below on the feasible set
SKIPPED = 4  #: not solved (``active=False``): x, y, z are the warm start's, residuals its own
RUNNING = -1  #: internal: a problem still iterating

# Full float32 precision in every matmul: on GPUs the default (TF32 / bf16 passes) has ~1e-3
# relative error, which stalls ADMM's residuals above any useful tolerance.
PRECISION = "highest"

# Bounds beyond this magnitude are treated as infinite (OSQP uses 1e30; 1e20 stays finite after
# scaling in float32 too).
INF = 1e20

#: ``ADMMSettings.linear_solver`` values.
LINEAR_SOLVERS = ("inverse", "inverse_refined", "cholesky")
#: ``QPSettings.method`` values.
METHODS = ("admm", "ipm")
#: Forms of the interior-point Newton system (``IPMSettings.form``, ``BatchSettings.ipm_form``).
IPM_FORMS = ("dual", "primal")
#: Rows of the Schur-complement polish solve (``BatchSettings.schur_rows``).
SCHUR_ROWS = ("all", "gathered")


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _count(name: str, value, lo: int) -> None:
    _check(
        isinstance(value, int) and value >= lo, f"{name} must be an integer >= {lo}, got {value!r}"
    )


def _count_or_none(name: str, value, lo: int) -> None:
    _check(
        value is None or (isinstance(value, int) and value >= lo),
        f"{name} must be None or an integer >= {lo}, got {value!r}",
    )


def _choice(name: str, value, allowed: tuple) -> None:
    _check(value in allowed, f"{name} must be one of {allowed}, got {value!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tolerances:
    """Termination and infeasibility tolerances (a pytree of scalars).

    Held by :class:`QPSettings` (``tolerances``), where they are constants of the compiled
    program; passed as the solvers' ``tolerances`` argument instead, they are traced, so a
    change under ``jit`` does not recompile. The solvers cast them to the problem's dtype
    (:meth:`cast`).

    Attributes:
      eps_abs, eps_rel: OSQP termination tolerances on the unscaled residuals
        ``|Ax - z|_inf <= eps_abs + eps_rel max(|Ax|, |z|)`` and
        ``|Px + q + A'y|_inf <= eps_abs + eps_rel max(|Px|, |A'y|, |q|)`` (the interior-point
        method also asks for a complementarity within ``eps_abs``).
      eps_pinf, eps_dinf: tolerances of the primal / dual infeasibility certificates.
      f32_floor: float32 cannot reach tighter residuals reliably: for float32 problems
        ``eps_abs`` and ``eps_rel`` are raised to at least this value.
    """

    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    eps_pinf: float = 1e-5
    eps_dinf: float = 1e-5
    f32_floor: float = 1e-4

    def cast(self, dtype) -> Tolerances:
        """The tolerances as arrays of ``dtype``, with the float32 floor applied."""
        a = {f.name: jnp.asarray(getattr(self, f.name), dtype) for f in dataclasses.fields(self)}
        if jnp.dtype(dtype) == jnp.float32:
            a["eps_abs"] = jnp.maximum(a["eps_abs"], a["f32_floor"])
            a["eps_rel"] = jnp.maximum(a["eps_rel"], a["f32_floor"])
        return Tolerances(**a)


@dataclasses.dataclass(frozen=True)
class ADMMSettings:
    """The OSQP-style ADMM (:mod:`cam_push.qp.admm`; the box QP's ADMM uses the same fields
    except ``rho_eq_scale``, ``adaptive_rho_interval`` and ``linear_solver``).

    Attributes:
      max_iter: iteration budget.
      check_interval: iterations per chunk between two termination checks.
      rho: initial step size (scaled problem); ``rho_eq_scale`` multiplies it on equality rows.
      rho_min, rho_max: clip range of rho (``rho_min`` is also used on free rows).
      adaptive_rho: adapt rho by OSQP's rule (general QP: at the iterations
        ``adaptive_rho_interval`` rounded up to whole chunks, and its multiples, where the
        reduced KKT matrix is re-factored; box QP: at every check).
      adaptive_rho_tolerance: rho changes only where the rule changes it by more than this
        factor.
      sigma: proximal regularization of x.
      alpha: over-relaxation parameter in (0, 2).
      linear_solver: how each iteration solves with the reduced KKT matrix
        ``K = P + sigma I + A' diag(rho) A``: ``"inverse"`` (its explicit inverse, one matvec),
        ``"inverse_refined"`` (the inverse plus one step of iterative refinement against K:
        three matvecs) or ``"cholesky"`` (two triangular solves). An explicit inverse is not
        backward stable: in float32 its residual ``|b - K x|`` is about ``cond(K) eps |b|``,
        which on an ill-conditioned K stalls the ADMM above its tolerance; one refinement step
        multiplies that residual by about ``cond(K) eps`` again (docs/qp.md).
    """

    max_iter: int = 4000
    check_interval: int = 25
    rho: float = 0.1
    rho_eq_scale: float = 1e3
    rho_min: float = 1e-6
    rho_max: float = 1e6
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 50
    adaptive_rho_tolerance: float = 5.0
    sigma: float = 1e-6
    alpha: float = 1.6
    linear_solver: str = "inverse"

    def __post_init__(self):
        _count("max_iter", self.max_iter, 1)
        _count("check_interval", self.check_interval, 1)
        _count("adaptive_rho_interval", self.adaptive_rho_interval, 1)
        _check(0.0 < self.alpha < 2.0, f"alpha must be in (0, 2), got {self.alpha}")
        _choice("linear_solver", self.linear_solver, LINEAR_SOLVERS)


@dataclasses.dataclass(frozen=True)
class IPMSettings:
    """The primal-dual interior-point method (:mod:`cam_push.qp.ipm`, ``QPSettings.method =
    "ipm"``).

    Attributes:
      max_iter: iteration budget.
      polish_after: the first phase: each problem iterates until it converges or for this many
        iterations, then the polish; only the problems the polish did not solve resume, up to
        ``max_iter`` iterations in all, and are polished again (under ``vmap`` the polish finds
        the exact solution from an unconverged iterate on nearly every problem, so the slow
        tail of a batch is cut). ``None`` (or a value >= ``max_iter``): one phase.
      refine_iter, predictor_refine_iter: iterative-refinement steps of each step's corrector
        solve (the step taken) and predictor solve (the affine-scaling direction, which sets
        the step length and the centring). The solves go through explicit inverses, accurate
        to about ``cond * eps``, which float32 needs to recover.
      form: how each step solves its Newton system: ``"dual"`` (the m x m system
        ``(A P^-1 A' + D) dy = ...``, ``A P^-1 A'`` formed once) or ``"primal"`` (the n x n
        system ``(P + A' D^-1 A) dx = ...``, formed every step: the smaller inverse where
        m > n; ``D^-1`` is capped at ``primal_cap_f32`` in float32, the refinements solve
        the true system).
      step_fraction: fraction of the distance to the boundary a step may go.
      near_factor: an unconverged iterate whose residuals and complementarity are within this
        factor of the tolerances starts the ADMM fallback (``IPMState.near``).
      primal_cap_f32: the primal form's cap on ``D^-1`` in float32 (scaled units; float64 is
        uncapped): uncapped, equality rows (``D^-1 = 1e6``) and nearly active rows make the
        n x n matrix so ill-conditioned that its float32 inverse is no preconditioner for the
        refinement.
      gj_block: pivots eliminated per pass of the unrolled Gauss-Jordan inverses (the steps'
        and the Schur polish's, :func:`cam_push.qp.linalg.spd_inverse`; loops take one).
    """

    max_iter: int = 40
    polish_after: int | None = 10
    refine_iter: int = 2
    predictor_refine_iter: int = 2
    form: str = "dual"
    step_fraction: float = 0.995
    near_factor: float = 100.0
    primal_cap_f32: float = 1e4
    gj_block: int = 2

    def __post_init__(self):
        _count("max_iter", self.max_iter, 1)
        _count_or_none("polish_after", self.polish_after, 1)
        _count("refine_iter", self.refine_iter, 0)
        _count("predictor_refine_iter", self.predictor_refine_iter, 0)
        _choice("form", self.form, IPM_FORMS)
        _check(0.0 < self.step_fraction < 1.0, "step_fraction must be in (0, 1)")
        _count("gj_block", self.gj_block, 1)

    def primal_cap(self, dtype) -> float:
        """The primal form's cap on ``D^-1`` for ``dtype`` (float64: none)."""
        return self.primal_cap_f32 if jnp.dtype(dtype) == jnp.float32 else float("inf")

    @property
    def first_phase(self) -> int:
        """Iterations of the first phase (``polish_after``, at most ``max_iter``)."""
        first = self.max_iter if self.polish_after is None else self.polish_after
        return min(first, self.max_iter)


@dataclasses.dataclass(frozen=True)
class PolishSettings:
    """The polish (:mod:`cam_push.qp.polish`): the KKT system solved at the active set the
    method's last iterate points to.

    Attributes:
      enabled: polish at all.
      refine_iter: iterative-refinement steps of each (regularized) LU solve.
      active_set_iter: single-row corrections of the guessed set after the first solve (0:
        OSQP's single guess). Each drops one active row whose dual has the wrong sign or else
        adds one row the solution violates (chosen by ratio tests from the iterate) and
        solves again; a corrected solution is used only where it satisfies the KKT
        conditions. With a loose ADMM tolerance (1e-3, 1e-4) the guess is often a row or two
        off, and 4-8 corrections recover the exact solution.
      delta: regularization of the active-set KKT system (:meth:`delta_for`: at least 1e-6 in
        float32).
    """

    enabled: bool = True
    refine_iter: int = 3
    active_set_iter: int = 0
    delta: float = 1e-9

    def __post_init__(self):
        _count("refine_iter", self.refine_iter, 0)
        _count("active_set_iter", self.active_set_iter, 0)

    def delta_for(self, dtype) -> float:
        """KKT regularization for ``dtype`` (float32 needs more to stay well conditioned)."""
        if jnp.dtype(dtype) == jnp.float32:
            return max(self.delta, 1e-6)
        return self.delta


@dataclasses.dataclass(frozen=True)
class BoxSettings:
    """:func:`solve_box_qp`'s own stage (:mod:`cam_push.qp.box`).

    Attributes:
      active_set_iter: primal-dual active-set (semismooth Newton) steps before the ADMM, from
        the warm start's active set (0: the ADMM alone). Each fixes the set's variables at
        their bounds, solves for the free ones and re-guesses the set from the primal
        violations and dual signs; a problem whose iterate satisfies the KKT conditions is
        solved exactly and runs no ADMM iteration (under ``vmap`` the ADMM then runs only for
        the others, from their last iterate).
    """

    active_set_iter: int = 0

    def __post_init__(self):
        _count("active_set_iter", self.active_set_iter, 0)


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """Settings of :func:`solve_qp` and :func:`solve_box_qp` (hashable; static under jit).

    Attributes:
      method: ``"admm"`` (warm-startable, the controller's) or ``"ipm"``: the interior-point
        method, then the polish from its iterate; the problems it does not solve (infeasible
        or unbounded ones among them) continue with the ADMM, which flags them with its
        certificates. Unused by :func:`solve_box_qp`.
      tolerances: :class:`Tolerances` used where the solver gets no ``tolerances`` argument.
      admm, ipm, polish, box: the stages' settings.
      scaling_iter: Ruiz equilibration passes (0 disables scaling; the box QP scales by the
        diagonal of P unless 0).
      dtype: ``None`` keeps the promoted input dtype; ``"float32"`` / ``"float64"`` casts.
      unroll: unroll the fixed-count inner loops (the ``check_interval`` iterations of an ADMM
        chunk, the Ruiz passes, the Gauss-Jordan pivots) into straight-line code: True,
        False, or None for True where JAX's default backend is a GPU (:meth:`unrolled`). The
        results are the same up to the compiler's order of float operations; on a GPU a loop
        launches its small kernels one iteration at a time and splits the CUDA graphs around
        it, on a CPU the unrolled program is slower (docs/performance.md).
    """

    method: str = "admm"
    tolerances: Tolerances = dataclasses.field(default_factory=Tolerances)
    admm: ADMMSettings = dataclasses.field(default_factory=ADMMSettings)
    ipm: IPMSettings = dataclasses.field(default_factory=IPMSettings)
    polish: PolishSettings = dataclasses.field(default_factory=PolishSettings)
    box: BoxSettings = dataclasses.field(default_factory=BoxSettings)
    scaling_iter: int = 10
    dtype: str | None = None
    unroll: bool | None = None

    def __post_init__(self):
        _choice("method", self.method, METHODS)
        _count("scaling_iter", self.scaling_iter, 0)
        _check(
            self.unroll in (None, False, True),
            f"unroll must be True, False or None, got {self.unroll!r}",
        )
        for name, cls in (
            ("tolerances", Tolerances),
            ("admm", ADMMSettings),
            ("ipm", IPMSettings),
            ("polish", PolishSettings),
            ("box", BoxSettings),
        ):
            value = getattr(self, name)
            _check(isinstance(value, cls), f"{name} must be a {cls.__name__}, got {value!r}")

    def unrolled(self) -> bool:
        """Whether the inner loops are unrolled: ``unroll``, or where it is None, whether JAX's
        default backend (the one a plain ``jit`` compiles for) is a GPU."""
        if self.unroll is None:
            return jax.default_backend() in ("gpu", "cuda", "rocm")
        return self.unroll


@dataclasses.dataclass(frozen=True)
class BatchSettings:
    """:func:`solve_qp_batch`'s stages (:mod:`cam_push.qp.batch`); the tail's settings are the
    call's :class:`QPSettings`.

    First pass (the whole batch, no ADMM stage for method "ipm"):

    Attributes:
      ipm_steps: method "ipm": interior-point steps (at most ``QPSettings.ipm.max_iter``),
        in one phase, then the polish.
      admm_iter: method "admm": ADMM iterations (None: ``admm.max_iter // 8``).
      ipm_form: the steps' Newton system (:attr:`IPMSettings.form`); the tail keeps the
        settings' own. In the primal form ``D^-1`` is capped (``IPMSettings.primal_cap_f32``),
        which makes its steps as good as the dual form's without refinement; the dual form's
        steps need ``ipm_predictor_refine_iter >= 1`` in float32.
      ipm_predictor_refine_iter, ipm_refine_iter: the steps' refinements, at most the
        settings' (:attr:`IPMSettings.predictor_refine_iter`, ``refine_iter``).
      polish_refine_iter: refinements of each LU solve of the polish, at most the settings'
        (a first-pass candidate counts only where KKT-verified).
      schur_first_solve: the polish's first solve through the interior-point method's Schur
        complement (one Gauss-Jordan inverse of at most m x m, :mod:`cam_push.qp.polish`)
        instead of an LU factorization of the (n + m) KKT matrix; the corrections' solves
        stay LU.
      schur_rows: that solve's rows: ``"gathered"`` (where n < m, at most n active rows, those
        of largest margin, gathered into an n x n system) or ``"all"`` (the m x m system).
      schur_refine_iter: its refinements against the exact KKT system.

    Correction stage (method "ipm" with a polish and rows): the problems whose first polish
    is not KKT-verified, polished again from the same iterate with corrections, in trips:

    Attributes:
      corrections: active-set corrections of the stage (0: no stage, and none in the first
        pass).
      correction_size: problems per trip (0: no stage, the first pass corrects the whole
        batch's polish as long as its slowest problem needs; None: ``ceil(B /
        correction_div)``).
      correction_div: see ``correction_size``.

    Tail: the problems still unsolved, gathered and solved by :func:`solve_qp` with the full
    settings:

    Attributes:
      tail_size: problems per tail solve (None: ``ceil(B / tail_div)``). The tail runs
        ``ceil(unsolved / tail_size)`` trips, each as long as its slowest problem needs: a
        batch with many infeasible problems (which all reach the tail, for their
        certificates) is faster with a larger one.
      tail_div: see ``tail_size``.
    """

    ipm_steps: int = 7
    admm_iter: int | None = None
    ipm_form: str = "primal"
    ipm_predictor_refine_iter: int = 0
    ipm_refine_iter: int = 0
    polish_refine_iter: int = 1
    schur_first_solve: bool = True
    schur_rows: str = "gathered"
    schur_refine_iter: int = 2
    corrections: int = 2
    correction_size: int | None = None
    correction_div: int = 6
    tail_size: int | None = None
    tail_div: int = 64

    def __post_init__(self):
        _count("ipm_steps", self.ipm_steps, 1)
        _count_or_none("admm_iter", self.admm_iter, 1)
        _choice("ipm_form", self.ipm_form, IPM_FORMS)
        _count("ipm_predictor_refine_iter", self.ipm_predictor_refine_iter, 0)
        _count("ipm_refine_iter", self.ipm_refine_iter, 0)
        _count("polish_refine_iter", self.polish_refine_iter, 0)
        _choice("schur_rows", self.schur_rows, SCHUR_ROWS)
        _count("schur_refine_iter", self.schur_refine_iter, 0)
        _count("corrections", self.corrections, 0)
        _count_or_none("correction_size", self.correction_size, 0)
        _count("correction_div", self.correction_div, 1)
        _count_or_none("tail_size", self.tail_size, 1)
        _count("tail_div", self.tail_div, 1)


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp` / :func:`solve_box_qp` (a pytree; batched under vmap).

    Attributes:
      x: (n,) primal solution (differentiable w.r.t. P, q, A, l, u).
      y: (m,) duals of ``l <= Ax <= u`` (OSQP sign: y > 0 upper bound active, y < 0 lower);
        differentiable. For the box QP, m = n (duals of the bounds).
      z: (m,) ``Ax`` projected on [l, u] (warm-start data; not differentiated).
      status: () int32 status code (SOLVED, MAX_ITER_REACHED, PRIMAL_INFEASIBLE, DUAL_INFEASIBLE,
        SKIPPED).
      primal_residual: () ``|Ax - z|_inf`` (unscaled).
      dual_residual: () ``|Px + q + A'y|_inf`` (unscaled).
      iterations: () int32 iterations run (``method="ipm"``: interior-point iterations plus
        those of the ADMM fallback, which are 0 where the interior-point method or the polish
        from its iterate solved the problem).
      rho: () final scalar step size of the scaled problem (warm-start data).
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    iterations: jax.Array
    rho: jax.Array


class QPState(NamedTuple):
    """ADMM state of the scaled problem (shapes for one problem).

    Attributes:
      iteration: () int32 iterations run.
      x: (n,), z: (m,), y: (m,) scaled iterates; x_prev, y_prev: previous iterate (certificates).
      primal_residual, dual_residual: () unscaled residuals at the last check.
      status: () int32, ``RUNNING`` while running.
      rho: () scalar rho of the current factorization.
    """

    iteration: jax.Array
    x: jax.Array
    z: jax.Array
    y: jax.Array
    x_prev: jax.Array
    y_prev: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    status: jax.Array
    rho: jax.Array
