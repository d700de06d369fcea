"""Gradients of the recovery margin w.r.t. the design parameters, and the ``cam-push grad`` report.

theta. The design parameters of the hip strategy (``rollout.Design``) as one flat vector in
``rollout.DESIGN_NAMES`` order: alpha_x, alpha_y, alpha_z (eq. 23, in [0, 1]), beta_x, beta_y,
beta_z (eq. 27, in (0, 1]), kp, ql, qp, ka (scalings of K_p, Q_l, Q_p, K_a of eqs. 13-17, > 0) and
mu (friction coefficient of the wrench QP, Sec. II-B, in (0, 2]); shape (11,). Its unconstrained
form u (``from_unconstrained``, ``to_unconstrained``): alpha = sigmoid(u), beta = sigmoid(u)
(in (0, 1)), kp, ql, qp, ka = exp(u) (> 0), mu = 2 sigmoid(u) (in (0, 2)).

Gradients. ``m(theta, I)`` is the soft-min recovery margin (``metrics``; dimensionless, > 0 iff
recovered) of one closed-loop rollout (``rollout``) with the design ``theta`` and a push of
impulse I (N s). Its derivatives are taken in forward mode: ``jax.jvp`` along one basis vector per
differentiated parameter, ``vmap``-ed over the basis (the primal is computed once) and over
pushes. Reverse mode cannot pass MJX's constraint-solver ``while_loop``; theta is small anyway.
``fd_gradient`` gives central differences through the same rollout, ``ad_agrees`` the rule by
which a derivative predicts them.

Smoothing. The CAM reference's phase logic (eqs. 23-24) switches where the ankle torque crosses
``alpha tau_max``; ``RolloutConfig.cam_smoothing`` (N m) replaces that switch by a soft hinge and a
sigmoid blend (``cam_reference.step``), 0 = the exact logic. The metrics' time extremes (max tilt,
min pelvis height, ...) are differentiable almost everywhere and are left as they are.
``GradSmoothing`` averages the gradient over jittered designs instead.

Boundary. The max recoverable impulse I*(theta) of a direction solves ``m(theta, I*) = 0`` (the
margin is sign-exact, continuous in I). By the implicit function theorem

    dI*/dtheta = -(dm/dtheta) / (dm/dI)      at (theta, I*),                        (IFT)

evaluated here at the bisected I* (``bisect_istar``: the recovered end of the final bracket).

``cam-push grad``: the simulate config plus a ``grad:`` section (``GradOptions``,
``load_grad_config``), the margin's forward-mode gradient for its single push and, with
``--fd``, central differences beside it (``gradient_report``, ``grad_main``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cam_push._device import device_label
from cam_push.sim import push as push_mod
from cam_push.sim import rollout
from cam_push.sim.contact_solve import CONTACT_TANGENTS
from cam_push.studies import config as cfgmod
from cam_push.studies import files as _files
from cam_push.studies import provenance, simulate
from cam_push.studies.config import (
    Choice,
    ConfigError,
    Integer,
    Number,
    Spec,
    option,
    parse_section,
)
from cam_push.studies.search import first_failure_bracket, interior_points

# How MJX's constraint solve is differentiated (``RolloutConfig.contact_tangents``).
CONTACT_TANGENTS_DOC = (
    "implicit: the converged solution's tangent; unrolled: every Newton iteration's (MJX's)"
)

__all__ = [
    "NAMES",
    "N_THETA",
    "BoundaryGrad",
    "Bracket",
    "GradConfig",
    "GradOptions",
    "GradSmoothing",
    "MarginGrad",
    "Names",
    "ad_agrees",
    "bisect_istar",
    "boundary_gradient",
    "design_from_vector",
    "design_to_vector",
    "fd_designs",
    "fd_gradient",
    "fd_steps",
    "from_unconstrained",
    "grad_main",
    "gradient_report",
    "load_grad_config",
    "make_margin_batch",
    "make_margin_fn",
    "make_margin_grad",
    "smooth_gradient",
    "to_unconstrained",
]

NAMES = rollout.DESIGN_NAMES  # (11,) theta order
_IDX = {n: i for i, n in enumerate(NAMES)}
N_THETA = len(NAMES)

# Kind of range transform per entry of theta (see the module docstring).
_KIND = ("unit",) * 6 + ("pos",) * 4 + ("mu",)
_MU_MAX = 2.0
# Clip of u for the unit/mu transforms: keeps theta strictly inside the open interval, even in
# float32 (sigmoid(+-9) = 1 - 1.2e-4), and the gradient finite.
_U_CLIP = 9.0


# --------------------------------------------------------------------------------------------
# theta <-> Design, range transforms


def design_to_vector(d: rollout.Design) -> jax.Array:
    """``Design`` -> theta (11,) in ``NAMES`` order."""
    scal = [jnp.reshape(getattr(d, k), (1,)) for k in ("kp", "ql", "qp", "ka", "mu")]
    return jnp.concatenate([jnp.ravel(d.alpha), jnp.ravel(d.beta), *scal])


def design_from_vector(theta: jax.Array) -> rollout.Design:
    """theta (11,) in ``NAMES`` order -> ``Design`` (differentiable)."""
    return rollout.Design(
        alpha=theta[0:3],
        beta=theta[3:6],
        kp=theta[6],
        ql=theta[7],
        qp=theta[8],
        ka=theta[9],
        mu=theta[10],
    )


def from_unconstrained(u: jax.Array) -> jax.Array:
    """theta = transform(u), (11,): sigmoid for alpha, beta; exp for the gains; 2 sigmoid for mu.

    u of the bounded entries is clipped to [-9, 9] first (theta strictly inside its interval).
    """
    uc = jnp.clip(u, -_U_CLIP, _U_CLIP)
    kind = np.array(_KIND)
    sig = jax.nn.sigmoid(uc)
    return jnp.where(kind == "unit", sig, jnp.where(kind == "mu", _MU_MAX * sig, jnp.exp(u)))


def to_unconstrained(theta) -> jax.Array:
    """The inverse of ``from_unconstrained`` (theta values at the interval ends are moved in)."""
    theta = jnp.asarray(theta)
    kind = np.array(_KIND)
    eps = 1e-4
    p = jnp.where(kind == "mu", theta / _MU_MAX, theta)
    p = jnp.clip(p, eps, 1.0 - eps)
    logit = jnp.log(p) - jnp.log1p(-p)
    return jnp.where(kind == "pos", jnp.log(jnp.maximum(theta, 1e-12)), logit)


# --------------------------------------------------------------------------------------------
# Margin and its forward-mode derivatives


class MarginGrad(NamedTuple):
    """Margin and its partial derivatives for a batch of pushes.

    Attributes:
        margin: (B,) dimensionless recovery margin.
        dtheta: (B, k) d margin / d theta for the k differentiated names (in the caller's order).
        dimpulse: (B,) d margin / d I (1/(N s)), only if requested (else zeros).
        recovered: (B,) bool.
    """

    margin: jax.Array
    dtheta: jax.Array
    dimpulse: jax.Array
    recovered: jax.Array


def _push_batch(pushes: push_mod.PushParams, dtype) -> push_mod.PushParams:
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), pushes)


def make_margin_fn(sim: rollout.Simulator, base: rollout.RolloutParams):
    """``f(theta (11,), push: PushParams) -> RolloutMetrics`` of one rollout (pure)."""

    def f(theta, push):
        params = rollout.apply_design(sim, base._replace(push=push), design_from_vector(theta))
        return sim.rollout(params).metrics

    return f


def make_margin_batch(sim: rollout.Simulator, base: rollout.RolloutParams, chunk: int = 0):
    """``(theta (11,) or (B, 11), pushes (B,)) -> (margin (B,), recovered (B,))``, numpy.

    Jitted and ``vmap``-ed over the batch. With ``chunk > 0`` every call runs in batches of
    exactly ``chunk`` rollouts (the last one padded with a repeat), so any B compiles once.
    """
    f = make_margin_fn(sim, base)

    @jax.jit
    def run(theta, pushes):
        m = rollout.vmap_blocks(f)(theta, pushes)  # blocks of rows on the CPU
        return m.margin, m.recovered

    def call(theta, pushes):
        b = int(np.shape(pushes.impulse_Ns)[0])
        theta = jnp.asarray(theta)
        if theta.ndim == 1:
            theta = jnp.broadcast_to(theta, (b, theta.shape[0]))
        size = chunk if chunk > 0 else b
        ms, rs = [], []
        for s in range(0, b, size):
            sel = np.arange(s, min(s + size, b))
            sel = np.concatenate([sel, np.full(size - len(sel), sel[-1])])
            m, r = run(theta[sel], jax.tree.map(lambda x, i=sel: x[i], pushes))
            n = min(size, b - s)
            ms.append(np.asarray(m)[:n])
            rs.append(np.asarray(r)[:n])
        return np.concatenate(ms), np.concatenate(rs)

    return call


def _map_pushes_default() -> bool:
    """True on the CPU backend (resolved at trace time): see ``make_margin_grad``."""
    return jax.default_backend() == "cpu"


@dataclasses.dataclass(frozen=True)
class GradSmoothing:
    """Randomized smoothing of the margin's forward-mode gradient (static, hashable).

    With ``pairs = P > 0`` the gradient is the mean of the forward-mode gradients at 2 P designs
    ``theta +- sigma * eps_j`` (antithetic pairs, eps_j ~ N(0, I) over the differentiated names,
    drawn once from ``seed``: the same for every push and call), with
    ``sigma_i = rel_sigma * max(|theta_i|, 0.1)``, the scale of ``fd_steps``. That is the
    gradient of the Gaussian-smoothed margin E[m(theta + sigma eps)], which a step of a few sigma
    changes as its secant does, where the exact local derivative misses what discrete events
    (phase switches, the time of the extreme, the limiting term) do inside the step. The
    reported margin and verdict stay those at theta itself (one more jvp). ``pairs = 0``: the
    exact local derivative. Cost: 2 P + 1 calls of the exact gradient's compiled program (no
    other compilation).
    """

    pairs: int = 0
    rel_sigma: float = 0.01
    seed: int = 0

    def __post_init__(self):
        if self.pairs < 0:
            raise ValueError(f"GradSmoothing.pairs: must be >= 0, got {self.pairs}")
        if not (math.isfinite(self.rel_sigma) and self.rel_sigma > 0):
            raise ValueError(f"GradSmoothing.rel_sigma: must be > 0, got {self.rel_sigma}")

    @property
    def calls(self) -> int:
        """Calls of the exact gradient's compiled program per gradient: 2 pairs + 1 (1: exact)."""
        return 2 * self.pairs + 1

    def jitter(self, k: int) -> np.ndarray:
        """``(1 + 2 pairs, k)``: row 0 zeros (theta itself), then eps_1 .. eps_P ~ N(0, I) from
        ``seed`` and their negatives (the antithetic pairs), in units of sigma."""
        eps = np.random.default_rng(self.seed).standard_normal((self.pairs, k))
        return np.concatenate([np.zeros((1, k)), eps, -eps])


def make_margin_grad(
    sim: rollout.Simulator,
    base: rollout.RolloutParams,
    names,
    wrt_impulse=False,
    map_pushes: bool | None = None,
    smoothing: GradSmoothing | None = None,
):
    """Jitted ``(theta (11,), pushes (B,)) -> MarginGrad`` by forward mode.

    One ``jax.jvp`` per basis vector of the differentiated ``names`` (and of the impulse when
    ``wrt_impulse``), ``vmap``-ed over the basis (the primal is not batched) and over the pushes.
    ``smoothing`` (``GradSmoothing``; default none): the mean of those gradients over
    jittered designs instead of the exact local derivative (then a Python function that calls
    the jitted one per design).

    ``map_pushes`` (default: on the CPU backend) runs the pushes one after the other
    (``lax.map``) instead of ``vmap``: with jaxlib 0.10.2 on CPU, batched LAPACK calls
    (``ParallelBatchMap``) that the thunk executor runs concurrently, as the primal and tangent
    branches of a jvp do, deadlock XLA:CPU's intra-op pool when it has few threads (measured
    here: a (10 pushes x 12 tangents) jvp of the closed loop hung with both pool threads in
    ``lapack_dtrsm_ffi``; jaxlib 0.11.2 compiles that parallel path out). With the pushes
    mapped, the primal's LAPACK calls have batch 1 (run inline).
    """
    names = tuple(names)
    f = make_margin_fn(sim, base)
    idx = np.array([_IDX[n] for n in names], int)
    k = len(names)
    n_tan = k + (1 if wrt_impulse else 0)

    smoothing = GradSmoothing() if smoothing is None else smoothing

    def one(theta, push):
        dt = theta.dtype
        eye = np.eye(n_tan)
        e_theta = np.zeros((n_tan, N_THETA))
        e_theta[np.arange(k), idx] = 1.0
        e_imp = eye[:, k] if wrt_impulse else np.zeros(n_tan)

        def g(th, imp):
            m = f(th, push._replace(impulse_Ns=imp))
            return m.margin, m.recovered

        def jvps(th):  # one jvp per tangent at the design th: (n_tan,) x 3
            def jvp1(et, ei):
                m, dm, rec = jax.jvp(g, (th, push.impulse_Ns), (et, ei), has_aux=True)
                return m, rec, dm

            return jax.vmap(jvp1)(jnp.asarray(e_theta, dt), jnp.asarray(e_imp, dt))

        m, rec, dm = jvps(theta)
        dimp = dm[k] if wrt_impulse else jnp.zeros((), dt)
        return MarginGrad(margin=m[0], dtheta=dm[:k], dimpulse=dimp, recovered=rec[0])

    mapped = _map_pushes_default() if map_pushes is None else map_pushes
    if not mapped:
        exact = jax.jit(jax.vmap(one, in_axes=(None, 0)))
    else:

        @jax.jit
        def exact(theta, pushes):
            return jax.lax.map(lambda p: one(theta, p), pushes)

    return exact if smoothing.pairs == 0 else smooth_gradient(exact, names, smoothing)


def smooth_gradient(exact, names, smoothing: GradSmoothing):
    """``(theta (11,), pushes) -> MarginGrad``: ``GradSmoothing``'s estimate from ``exact``, a
    ``make_margin_grad`` function of the same ``names`` (exact local derivatives): its gradient
    averaged over the jittered designs (``smoothing.jitter``), its margin and verdict at theta.
    Each design is one call of ``exact`` (the same compiled program)."""
    idx = np.array([_IDX[n] for n in names], int)
    jitter = smoothing.jitter(len(idx))

    def smoothed(theta, pushes):
        theta = jnp.asarray(theta)
        scale = smoothing.rel_sigma * jnp.maximum(jnp.abs(theta[idx]), 0.1)
        at = [exact(theta.at[idx].add(jnp.asarray(j, theta.dtype) * scale), pushes) for j in jitter]
        return MarginGrad(
            margin=at[0].margin,
            dtheta=jnp.mean(jnp.stack([g.dtheta for g in at[1:]]), axis=0),
            dimpulse=jnp.mean(jnp.stack([g.dimpulse for g in at[1:]]), axis=0),
            recovered=at[0].recovered,
        )

    return smoothed


def fd_steps(theta, names, rel_step: float) -> np.ndarray:
    """Central-difference steps ``h_i = rel_step * max(|theta_i|, 0.1)`` for ``names``, (k,)."""
    th = np.asarray(theta)
    return np.array([rel_step * max(abs(float(th[_IDX[n]])), 0.1) for n in names])


def fd_designs(theta, names, rel_step: float) -> tuple[np.ndarray, np.ndarray]:
    """The designs of a central difference: ``(designs (2k, 11), h (k,))`` with rows
    ``theta + h_j e_j`` and ``theta - h_j e_j`` for the j-th of ``names`` (``fd_steps``)."""
    th = np.asarray(theta, float)
    h = fd_steps(th, names, rel_step)
    designs = np.repeat(th[None], 2 * len(names), axis=0)
    for j, n in enumerate(names):
        designs[2 * j, _IDX[n]] += h[j]
        designs[2 * j + 1, _IDX[n]] -= h[j]
    return designs, h


def ad_agrees(ad, fd, rel_tol: float, abs_tol: float):
    """Whether a derivative ``ad`` predicts the central difference ``fd`` (arrays broadcast):
    ``|ad - fd| <= max(rel_tol |fd|, abs_tol)``."""
    ad, fd = np.asarray(ad), np.asarray(fd)
    ok = np.abs(ad - fd) <= np.maximum(rel_tol * np.abs(fd), abs_tol)
    return bool(ok) if ok.ndim == 0 else ok


def fd_gradient(margin_batch, theta, pushes, names, rel_step: float) -> np.ndarray:
    """Central differences ``(m(theta + h e_i) - m(theta - h e_i)) / (2 h)`` through the same
    rollout, for every push and name: (B, k), or (P, B, k) for a stack of P designs ``theta``
    (P, 11) (a gradient field: every design's steps in the same call). One batch of
    ``2 k B`` (``2 k B P``) rollouts.

    ``margin_batch`` is ``make_margin_batch``'s function; ``pushes`` a (B,) ``PushParams``;
    ``h = fd_steps(theta_p, names, rel_step)`` per design.
    """
    th = np.asarray(theta, float)
    single = th.ndim == 1
    th = np.atleast_2d(th)  # (P, 11)
    n_designs = th.shape[0]
    steps = [fd_designs(t, names, rel_step) for t in th]
    thetas = np.stack([d for d, _ in steps])  # (P, 2k, 11)
    h = np.stack([hh for _, hh in steps])  # (P, k)
    k = len(names)
    b = int(np.shape(pushes.impulse_Ns)[0])
    th_b = np.repeat(thetas.reshape(-1, N_THETA), b, axis=0)  # (P 2k B, 11): candidate-major
    pu = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), 2 * k * n_designs), pushes)
    dt = jnp.asarray(theta).dtype
    m, _ = margin_batch(jnp.asarray(th_b, dt), pu)
    m = np.asarray(m).reshape(n_designs, 2 * k, b)
    d = np.swapaxes((m[:, 0::2] - m[:, 1::2]) / (2.0 * h[:, :, None]), 1, 2)  # (P, B, k)
    return d[0] if single else d


# --------------------------------------------------------------------------------------------
# Boundary: bisected I* and its IFT gradient


class BoundaryGrad(NamedTuple):
    """The max recoverable impulse per push and its gradient.

    Attributes:
        istar: (B,) N s, the recovered end of the final bisection bracket (NaN: below range).
        upper: (B,) N s, the failing end (the range's max when above range).
        dtheta: (B, k) N s per unit of theta, dI*/dtheta by (IFT) at ``istar``.
        dm_dI: (B,) 1/(N s), dm/dI there (negative at a regular boundary crossing).
        margin: (B,) the margin at ``istar`` (>= 0, small).
        status: (B,) int, 0 ok, 1 below range (falls at the range's min), 2 above range.
        rollouts: int, primal rollouts spent (bisection and the jvp primal).
        tangents: int, jvp tangents spent.
    """

    istar: np.ndarray
    upper: np.ndarray
    dtheta: np.ndarray
    dm_dI: np.ndarray
    margin: np.ndarray
    status: np.ndarray
    rollouts: int
    tangents: int


class Bracket(NamedTuple):
    lo: np.ndarray  # (B,) N s, recovered
    hi: np.ndarray  # (B,) N s, not recovered
    status: np.ndarray  # (B,) int, as BoundaryGrad.status
    rollouts: int


def bisect_istar(
    margin_batch,
    theta,
    pushes,
    lo,
    hi,
    rounds: int,
    check_ends: bool = True,
    points: int = 1,
) -> Bracket:
    """Batched search of the recovered/fallen boundary in the impulse, per push.

    Each round evaluates ``points`` impulses evenly inside every bracket (``points = 1``: a
    bisection) in one batch of ``B points`` rollouts and keeps the sub-bracket where recovery
    first fails (recovery assumed monotone in I, as in ``region``): the width shrinks by
    ``points + 1`` per round. ``check_ends`` evaluates both ends first, in the first round's
    batch; without it they are assumed valid.

    Args:
        margin_batch: ``make_margin_batch``'s function.
        theta: (11,) or (B, 11) design.
        pushes: (B,) ``PushParams`` (their impulse is ignored).
        lo, hi: (B,) or () N s, the initial bracket.
    """
    b = int(np.shape(pushes.impulse_Ns)[0])
    dt = jnp.asarray(theta).dtype
    theta = jnp.asarray(theta)
    th_b = theta if theta.ndim == 2 else jnp.broadcast_to(theta, (b, theta.shape[0]))
    lo = np.broadcast_to(np.asarray(lo, float), (b,)).copy()
    hi = np.broadcast_to(np.asarray(hi, float), (b,)).copy()
    used = 0

    def rec(imp):  # imp: (B, P) -> (B, P) bool, one batch of B P rollouts
        nonlocal used
        n = imp.shape[1]
        used += b * n
        pu = jax.tree.map(lambda x: jnp.repeat(x, n), pushes)
        pu = pu._replace(impulse_Ns=jnp.asarray(imp.ravel(), dt))
        _, r = margin_batch(jnp.repeat(th_b, n, axis=0), pu)
        return np.asarray(r, bool).reshape(b, n)

    status = np.zeros(b, int)
    for r in range(rounds):
        x = interior_points(lo, hi, points)
        if r == 0 and check_ends:
            ok = rec(np.concatenate([lo[:, None], hi[:, None], x], axis=1))
            status = np.where(~ok[:, 0], 1, np.where(ok[:, 1], 2, 0))
            ok = ok[:, 2:]
        else:
            ok = rec(x)
        active = status == 0
        new_lo, new_hi = first_failure_bracket(x, ok, lo, hi)
        lo, hi = np.where(active, new_lo, lo), np.where(active, new_hi, hi)
    if rounds == 0 and check_ends:
        ok = rec(np.stack([lo, hi], axis=1))
        status = np.where(~ok[:, 0], 1, np.where(ok[:, 1], 2, 0))
    return Bracket(lo=lo, hi=hi, status=status, rollouts=used)


def boundary_gradient(
    margin_batch,
    margin_grad,
    theta,
    pushes,
    lo,
    hi,
    rounds: int,
    check_ends: bool = True,
    points: int = 1,
    grad_calls: int = 1,
) -> BoundaryGrad:
    """I* per push by ``bisect_istar`` and dI*/dtheta by (IFT) at the bisected I*.

    ``margin_grad`` must be ``make_margin_grad(..., wrt_impulse=True)``; ``grad_calls``: the
    calls of the exact gradient one of its calls makes (``GradSmoothing.calls``), for the
    rollout and tangent counts. Where dm/dI is not
    negative (no regular crossing) or the case is out of range, the gradient is 0. Gradient-safe:
    the division uses a clamped denominator (``dm/dI <= -1e-6``).
    """
    br = bisect_istar(margin_batch, theta, pushes, lo, hi, rounds, check_ends, points)
    dt = jnp.asarray(theta).dtype
    # Below range the gradient is evaluated at lo as well, and masked below.
    g = margin_grad(theta, pushes._replace(impulse_Ns=jnp.asarray(br.lo, dt)))
    dm_dth, dm_di = np.asarray(g.dtheta), np.asarray(g.dimpulse)
    regular = (br.status == 0) & (dm_di < -1e-6)
    safe = np.where(regular, dm_di, -1.0)
    d_istar = np.where(regular[:, None], -dm_dth / safe[:, None], 0.0)
    b = len(br.lo)
    k = dm_dth.shape[1]
    return BoundaryGrad(
        istar=np.where(br.status == 1, np.nan, br.lo),
        upper=br.hi,
        dtheta=d_istar,
        dm_dI=dm_di,
        margin=np.asarray(g.margin),
        status=br.status,
        rollouts=br.rollouts + b * grad_calls,
        tangents=b * (k + 1) * grad_calls,
    )


# --------------------------------------------------------------------------------------------
# Config spec: design-parameter names


@dataclasses.dataclass(frozen=True)
class Names(Spec):
    """A non-empty list of distinct design-parameter names (``rollout.DESIGN_NAMES``)."""

    def describe(self) -> str:
        return "a non-empty list of distinct names from " + ", ".join(NAMES)

    def parse(self, value: Any, path: str, default: Any) -> tuple[str, ...]:
        if not isinstance(value, list) or not value:
            raise self.fail(path, value)
        for i, v in enumerate(value):
            if v not in NAMES:
                raise ConfigError(f"{path}[{i}]", f"must be one of {', '.join(NAMES)}, got {v!r}")
        if len(set(value)) != len(value):
            raise self.fail(path, value, "duplicates")
        return tuple(value)


# --------------------------------------------------------------------------------------------
# `cam-push grad`


# The randomized-smoothing keys of grad and tune configs (``GradSmoothing``'s pairs, rel_sigma).
SMOOTHING_PAIRS = Integer(lo=0, hi=64)
SMOOTHING_PAIRS_DOC = "randomized smoothing (GradSmoothing): antithetic pairs; 0: exact"
SMOOTHING_SIGMA = Number(lo=0.0, hi=0.5, lo_open=True)
SMOOTHING_SIGMA_DOC = "smoothing: sigma / max(|theta|, 0.1)"


@dataclasses.dataclass(frozen=True)
class GradOptions:
    """The ``grad:`` section of a grad config (everything else is the simulate schema)."""

    params: tuple[str, ...] = option(NAMES, Names(), "names to differentiate")
    cam_smoothing: float = option(0.0, Number(lo=0.0), "N m, temperature of the CAM phase logic")
    contact_tangents: str = option("implicit", Choice(CONTACT_TANGENTS), CONTACT_TANGENTS_DOC)
    smoothing_pairs: int = option(0, SMOOTHING_PAIRS, SMOOTHING_PAIRS_DOC)
    smoothing_rel_sigma: float = option(0.02, SMOOTHING_SIGMA, SMOOTHING_SIGMA_DOC)
    fd_rel_step: float = option(
        0.01, Number(lo=0.0, hi=0.1, lo_open=True), "central-difference step / max(|theta|, 0.1)"
    )
    fd_rel_tol: float = option(
        0.25, Number(lo=0.0, lo_open=True), "--fd: AD agrees if |AD - FD| <= this |FD| ..."
    )
    fd_abs_tol: float = option(0.02, Number(lo=0.0), "... or <= this (margin per unit theta)")


class GradConfig(NamedTuple):
    sim: cfgmod.SimConfig
    grad: GradOptions


def load_grad_config(source) -> GradConfig:
    """The simulate schema (``config.SimConfig``) plus an optional ``grad:`` section
    (``GradOptions``). Raises ``ConfigError`` (one line naming the field)."""
    data = dict(cfgmod.read_mapping(source))
    g = data.pop("grad", {})
    sim = parse_section(cfgmod.SimConfig, data)
    opts = parse_section(GradOptions, g, "grad")
    cfgmod.check_push_ends(sim.push.start_s, sim.push.duration_s, sim.horizon_s, "push.start_s")
    c = sim.controller
    cfgmod.warn_cam_only(data.get("controller"), c, [c.cam_enabled])
    return GradConfig(sim=sim, grad=opts)


def _sim_for(cfg: cfgmod.SimConfig, opts: GradOptions) -> rollout.Simulator:
    rc = simulate.rollout_config(cfg, record=False)
    rc = dataclasses.replace(
        rc, cam_smoothing=opts.cam_smoothing, contact_tangents=opts.contact_tangents
    )
    return rollout.make_simulator(rc)


def gradient_report(cfg: GradConfig, fd: bool, log=print) -> dict:
    """``{"margin": m, name: {"ad": ..[, "fd": ..]}, ...}`` for the config's single push."""
    sim = _sim_for(cfg.sim, cfg.grad)
    dt = sim.total_mass.dtype
    params = simulate.rollout_params(sim, cfg.sim)
    theta = design_to_vector(simulate.design_from_config(cfg.sim.controller, dt))
    pushes = jax.tree.map(lambda x: jnp.reshape(x, (1,)), params.push)
    names = cfg.grad.params
    opts = cfg.grad
    smoothing = GradSmoothing(opts.smoothing_pairs, opts.smoothing_rel_sigma, seed=cfg.sim.seed)
    t0 = time.perf_counter()
    g = jax.tree.map(
        np.asarray,
        make_margin_grad(sim, params, names, wrt_impulse=True, smoothing=smoothing)(theta, pushes),
    )
    t_ad = time.perf_counter() - t0
    kind = (
        f"randomized smoothing over {2 * smoothing.pairs} designs"
        if smoothing.pairs
        else "the exact forward-mode gradient"
    )
    log(f"margin {float(g.margin[0]):.6f}, {kind} of {len(names)} in {t_ad:.1f} s")
    out: dict[str, Any] = {
        "margin": float(g.margin[0]),
        "recovered": bool(g.recovered[0]),
    }
    for j, n in enumerate(names):
        out[n] = {"ad": float(g.dtheta[0, j])}
    out["impulse_Ns"] = {"ad": float(g.dimpulse[0])}  # dm/dI, 1/(N s)
    meta = {
        "cam_smoothing_Nm": cfg.grad.cam_smoothing,
        "contact_tangents": cfg.grad.contact_tangents,
        "smoothing": dataclasses.asdict(smoothing) if smoothing.pairs else None,
        "theta": dict(zip(NAMES, map(float, np.asarray(theta)), strict=True)),
        "ad_seconds": t_ad,
        "device": device_label(),
        "dtype": str(dt),
    }
    if fd:
        t0 = time.perf_counter()
        mb = make_margin_batch(sim, params)
        d = fd_gradient(mb, theta, pushes, names, cfg.grad.fd_rel_step)
        meta["fd_seconds"] = time.perf_counter() - t0
        h = fd_steps(theta, names, cfg.grad.fd_rel_step)
        log(f"central differences: {2 * len(names)} rollouts in {meta['fd_seconds']:.1f} s")
        for j, n in enumerate(names):
            ad, fdj = out[n]["ad"], float(d[0, j])
            ok = ad_agrees(ad, fdj, cfg.grad.fd_rel_tol, cfg.grad.fd_abs_tol)
            out[n] |= {"fd": fdj, "fd_step": float(h[j]), "agree": ok}
            log(
                f"  {n:8s} AD {ad:+.4g}  FD {fdj:+.4g} (h = {h[j]:.3g})"
                + ("" if ok else "  WARNING: AD and FD disagree")
            )
        bad = [n for n in names if not out[n]["agree"]]
        if bad:
            log(
                f"warning: the forward-mode derivative does not predict the margin's change at "
                f"this step for {', '.join(bad)}: a discrete event (phase switch, contact change, "
                "the limiting term) moves inside the step; docs/tuning.md"
            )
        meta["fd_rule"] = "central, h = fd_rel_step * max(|theta|, 0.1)"
        meta["fd_rel_step"] = cfg.grad.fd_rel_step
        meta["agree_rule"] = "|AD - FD| <= max(fd_rel_tol |FD|, fd_abs_tol)"
    out["meta"] = meta
    out["config"] = cfgmod.to_dict(cfg.sim) | {"grad": dataclasses.asdict(cfg.grad)}
    out["config"]["grad"]["params"] = list(names)
    return out


def grad_main(cfg: GradConfig, out: Path, args, log=print) -> int:
    """``cam-push grad CONFIG --out DIR [--fd]``: writes ``DIR/gradient.json``."""
    rep = gradient_report(cfg, bool(getattr(args, "fd", False)), log)
    out.mkdir(parents=True, exist_ok=True)
    _files.write_json(out / "gradient.json", rep | {"provenance": provenance.record()})
    log(f"wrote {out}/gradient.json")
    return 0
