"""Gradients of the recovery margin w.r.t. the design parameters, and automatic tuning.

The paper's future work ("methods for automatically tuning the design parameters"), issue #7.

theta. The design parameters of the hip strategy (``rollout.Design``) as one flat vector in
``rollout.DESIGN_NAMES`` order: alpha_x, alpha_y, alpha_z (eq. 23, in [0, 1]), beta_x, beta_y,
beta_z (eq. 27, in (0, 1]), kp, ql, qp, ka (scalings of K_p, Q_l, Q_p, K_a of eqs. 13-17, > 0) and
mu (friction coefficient of the wrench QP, Sec. II-B, in (0, 2]); shape (11,).

Gradients. ``m(theta, I)`` is the soft-min recovery margin (``metrics``; dimensionless, > 0 iff
recovered) of one closed-loop rollout (``rollout``) with the design ``theta`` and a push of
impulse I (N s). Its derivatives are taken in forward mode: ``jax.jvp`` along one basis vector per
differentiated parameter, ``vmap``-ed over the basis (the primal is computed once) and over
pushes. Reverse mode cannot pass MJX's constraint-solver ``while_loop``; theta is small anyway.

Smoothing. The CAM reference's phase logic (eqs. 23-24) switches where the ankle torque crosses
``alpha tau_max``; ``RolloutConfig.cam_smoothing`` (N m) replaces that switch by a soft hinge and a
sigmoid blend (``cam_reference.step``), 0 = the exact logic. The metrics' time extremes (max tilt,
min pelvis height, ...) are differentiable almost everywhere and are left as they are.

Boundary. The max recoverable impulse I*(theta) of a direction solves ``m(theta, I*) = 0`` (the
margin is sign-exact, continuous in I). By the implicit function theorem

    dI*/dtheta = -(dm/dtheta) / (dm/dI)      at (theta, I*),                        (IFT)

evaluated here at the bisected I* (``bisect_istar``: the recovered end of the final bracket).

Tuning. Adam (written here) on unconstrained u with ``theta = transform(u)``: alpha = sigmoid(u),
beta = sigmoid(u) (in (0, 1)), kp, ql, qp, ka = exp(u) (> 0), mu = 2 sigmoid(u) (in (0, 2)).
Objectives (maximized; ``TuneConfig.objective``):

* ``mean_margin``: mean of m over the push batch;
* ``softmin_margin``: soft-min over the batch, ``-k log mean exp(-m / k)`` (k =
  ``softmin_temperature``, margin units), a soft worst case over directions at given impulses;
* ``softmin_istar``: the soft-min over directions of I*(theta) (k in N s), its gradient by (IFT).

The baseline ``method: random`` is a (1 + lambda) random search in the same u-space, scored on the
same push batches, stopped at the same rollout budget.

Costs are counted in rollouts (primal trajectories) and tangents (one jvp direction of one
rollout); ``budget_rollouts`` is spent at ``rollouts + tangent_cost * tangents``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import yaml

from cam_push import _files, metrics, outdir, provenance, rollout, simulate
from cam_push import config as cfgmod
from cam_push import push as push_mod
from cam_push._contact_solve import CONTACT_TANGENTS
from cam_push._device import device_label
from cam_push._search import first_failure_bracket, interior_points
from cam_push.config import (
    Choice,
    ConfigError,
    ControllerConfig,
    Integer,
    Number,
    Spec,
    Text,
    option,
    parse_section,
    section,
)

# How MJX's constraint solve is differentiated (``RolloutConfig.contact_tangents``).
CONTACT_TANGENTS_DOC = (
    "implicit: the converged solution's tangent; unrolled: every Newton iteration's (MJX's)"
)

__all__ = [
    "NAMES",
    "AdamState",
    "BoundaryGrad",
    "GradConfig",
    "GradOptions",
    "MarginGrad",
    "TuneCheckpoint",
    "TuneConfig",
    "TuneError",
    "adam_init",
    "adam_step",
    "bisect_istar",
    "boundary_gradient",
    "design_from_vector",
    "design_to_vector",
    "fd_gradient",
    "from_unconstrained",
    "grad_main",
    "load_checkpoint",
    "load_grad_config",
    "load_tune_config",
    "make_margin_fn",
    "make_margin_grad",
    "save_checkpoint",
    "softmin",
    "to_unconstrained",
    "tune",
    "tune_config_hash",
    "tune_main",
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
# Gains the simulate config accepts: (0, 100].
_GAIN_MAX = 100.0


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
    h = np.stack([fd_steps(t, names, rel_step) for t in th])  # (P, k)
    k = len(names)
    b = int(np.shape(pushes.impulse_Ns)[0])
    thetas = np.repeat(th[:, None], 2 * k, axis=1)  # (P, 2k, 11)
    for j, n in enumerate(names):
        thetas[:, 2 * j, _IDX[n]] += h[:, j]
        thetas[:, 2 * j + 1, _IDX[n]] -= h[:, j]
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
) -> BoundaryGrad:
    """I* per push by ``bisect_istar`` and dI*/dtheta by (IFT) at the bisected I*.

    ``margin_grad`` must be ``make_margin_grad(..., wrt_impulse=True)``. Where dm/dI is not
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
        rollouts=br.rollouts + b,
        tangents=b * (k + 1),
    )


# --------------------------------------------------------------------------------------------
# Soft-min and Adam


def softmin(x, temperature: float):
    """``-k log mean exp(-x / k)``: in [min x, mean x], -> min x as k -> 0. Differentiable."""
    x = jnp.asarray(x)
    return -temperature * (jax.nn.logsumexp(-x / temperature) - jnp.log(x.shape[-1]))


def softmin_weights(x, temperature: float) -> np.ndarray:
    """d softmin / dx_i = softmax(-x / k)_i, (n,)."""
    return np.asarray(jax.nn.softmax(-jnp.asarray(x) / temperature))


class AdamState(NamedTuple):
    """Adam moments (Kingma & Ba 2015) of a parameter vector (n,), and the step count."""

    m: jax.Array
    v: jax.Array
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class AdamSettings:
    lr: float = option(0.05, Number(lo=0.0, lo_open=True), "step size in u (unconstrained)")
    beta1: float = option(0.9, Number(lo=0.0, hi=1.0, hi_open=True), "first-moment decay")
    beta2: float = option(0.999, Number(lo=0.0, hi=1.0, hi_open=True), "second-moment decay")
    eps: float = option(1e-8, Number(lo=0.0, lo_open=True), "denominator floor")


def adam_init(x) -> AdamState:
    z = jnp.zeros_like(jnp.asarray(x))
    return AdamState(m=z, v=z, t=jnp.zeros((), jnp.int32))


def adam_step(
    s: AdamSettings, state: AdamState, x, grad, maximize: bool = True
) -> tuple[jax.Array, AdamState]:
    """One Adam step on ``x`` with gradient ``grad`` (ascent if ``maximize``): (new x, state).

    m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2;  x <- x +- lr m_hat / (sqrt(v_hat) + eps),
    with the bias corrections m_hat = m / (1 - b1^t), v_hat = v / (1 - b2^t).
    """
    g = jnp.asarray(grad)
    t = state.t + 1
    m = s.beta1 * state.m + (1.0 - s.beta1) * g
    v = s.beta2 * state.v + (1.0 - s.beta2) * g * g
    tf = t.astype(g.dtype)
    m_hat = m / (1.0 - s.beta1**tf)
    v_hat = v / (1.0 - s.beta2**tf)
    step = s.lr * m_hat / (jnp.sqrt(v_hat) + s.eps)
    x = jnp.asarray(x) + (step if maximize else -step)
    return x, AdamState(m=m, v=v, t=t)


# --------------------------------------------------------------------------------------------
# Config specs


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


@dataclasses.dataclass(frozen=True)
class NumberList(Spec):
    """A non-empty list of numbers of ``inner`` (a single number is a list of one)."""

    inner: Number = dataclasses.field(default_factory=Number)

    def describe(self) -> str:
        return f"{self.inner.describe()} or a non-empty list of them"

    def parse(self, value: Any, path: str, default: Any) -> tuple[float, ...]:
        if isinstance(value, list):
            if not value:
                raise self.fail(path, value)
            return tuple(self.inner.parse(v, f"{path}[{i}]", None) for i, v in enumerate(value))
        return (self.inner.parse(value, path, None),)


# --------------------------------------------------------------------------------------------
# `cam-push grad`


@dataclasses.dataclass(frozen=True)
class GradOptions:
    """The ``grad:`` section of a grad config (everything else is the simulate schema)."""

    params: tuple[str, ...] = option(NAMES, Names(), "names to differentiate")
    cam_smoothing: float = option(0.0, Number(lo=0.0), "N m, temperature of the CAM phase logic")
    contact_tangents: str = option("implicit", Choice(CONTACT_TANGENTS), CONTACT_TANGENTS_DOC)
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
    t0 = time.perf_counter()
    g = jax.tree.map(
        np.asarray, make_margin_grad(sim, params, names, wrt_impulse=True)(theta, pushes)
    )
    t_ad = time.perf_counter() - t0
    log(f"margin {float(g.margin[0]):.6f}, forward-mode gradient of {len(names)} in {t_ad:.1f} s")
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


# --------------------------------------------------------------------------------------------
# `cam-push tune`


@dataclasses.dataclass(frozen=True)
class TunePushes:
    """The push distribution: every direction x every impulse, jittered afresh each iteration."""

    directions_deg: tuple[float, ...] = option(
        tuple(float(d) for d in range(0, 360, 45)), NumberList(Number()), "deg, 0 = from behind"
    )
    direction_jitter_deg: float = option(
        0.0, Number(lo=0.0, hi=180.0), "deg, uniform +- jitter of each direction per iteration"
    )
    impulse_Ns: tuple[float, ...] = option(
        (20.0,), NumberList(Number(lo=0.0)), "N s, impulses (margin objectives)"
    )
    impulse_jitter_Ns: float = option(0.0, Number(lo=0.0), "N s, uniform +- jitter")
    start_s: float = option(0.5, Number(lo=0.0), "s, push start")
    duration_s: float = option(0.1, Number(lo=0.0, lo_open=True), "s, half-sine duration")
    height_offset_m: float = option(0.0, Number(lo=-0.3, hi=0.3), "m, from hip height")


@dataclasses.dataclass(frozen=True)
class IstarSettings:
    """Bisection of I* (objective ``softmin_istar``)."""

    min_Ns: float = option(5.0, Number(lo=0.0), "N s, lower end of the first bracket")
    max_Ns: float = option(64.0, Number(lo=0.0, lo_open=True), "N s, upper end")
    points: int = option(1, Integer(lo=1, hi=255), "impulses per bracket and round (1: bisection)")
    first_rounds: int = option(7, Integer(lo=1, hi=30), "rounds of the first, full-range search")
    rounds: int = option(4, Integer(lo=1, hi=30), "rounds of the warm-started searches")
    warm_halfwidth_Ns: float = option(
        2.0, Number(lo=0.0, lo_open=True), "N s, bracket = last I* +- this"
    )


@dataclasses.dataclass(frozen=True)
class RandomSettings:
    """(1 + lambda) random search in u-space (``method: random``)."""

    population: int = option(8, Integer(lo=1, hi=4096), "candidates per iteration")
    sigma: float = option(0.3, Number(lo=0.0, lo_open=True), "std of the u perturbation")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """``cam-push tune`` (see the module docstring); ``init:`` is simulate's ``controller:``."""

    name: str = option("tune", Text(), "run name")
    support: str = option("double", Choice(("double", "single_right")), "support phase")
    horizon_s: float = option(2.5, Number(lo=0.0, lo_open=True), "s, simulated time per rollout")
    method: str = option("adam", Choice(("adam", "random")), "optimizer")
    objective: str = option(
        "softmin_margin",
        Choice(("mean_margin", "softmin_margin", "softmin_istar")),
        "what is maximized",
    )
    params: tuple[str, ...] = option(NAMES[:10], Names(), "names that are tuned")
    softmin_temperature: float = option(
        0.05, Number(lo=0.0, lo_open=True), "k of the soft-min (margin units or N s)"
    )
    iterations: int = option(20, Integer(lo=1, hi=100000), "iterations at most")
    budget_rollouts: float = option(
        0.0, Number(lo=0.0), "stop when rollouts + tangent_cost tangents reach this (0: no limit)"
    )
    tangent_cost: float = option(1.5, Number(lo=0.0), "cost of one tangent in rollouts")
    cam_smoothing: float = option(0.0, Number(lo=0.0), "N m, temperature of the CAM phase logic")
    contact_tangents: str = option("implicit", Choice(CONTACT_TANGENTS), CONTACT_TANGENTS_DOC)
    margin: str = option("capture", Choice(cfgmod.MARGINS), cfgmod.MARGIN_DOC)
    pushes: TunePushes = dataclasses.field(
        default_factory=TunePushes, metadata=section(TunePushes, "the push distribution")
    )
    istar: IstarSettings = dataclasses.field(
        default_factory=IstarSettings, metadata=section(IstarSettings, "I* bisection")
    )
    adam: AdamSettings = dataclasses.field(
        default_factory=AdamSettings, metadata=section(AdamSettings, "Adam")
    )
    random: RandomSettings = dataclasses.field(
        default_factory=RandomSettings, metadata=section(RandomSettings, "random search")
    )
    init: ControllerConfig = dataclasses.field(
        default_factory=lambda: ControllerConfig(cam_enabled=True),
        metadata=section(ControllerConfig, "initial design (simulate's controller: keys)"),
    )
    seed: int = option(0, Integer(lo=0), "random seed (jitter, random search)")


def load_tune_config(source) -> TuneConfig:
    """Validated tune config from a YAML path or mapping (raises ``ConfigError``)."""
    data = dict(cfgmod.read_mapping(source))
    if "init" in data and isinstance(data["init"], Mapping) and "cam_enabled" not in data["init"]:
        data["init"] = {**data["init"], "cam_enabled": True}
    cfg = parse_section(TuneConfig, data)
    if not cfg.init.cam_enabled:
        raise ConfigError(
            "init.cam_enabled", "must be true (the design parameters act through the CAM strategy)"
        )
    p = cfg.pushes
    cfgmod.check_push_ends(p.start_s, p.duration_s, cfg.horizon_s, "pushes.start_s")
    if not cfg.istar.min_Ns < cfg.istar.max_Ns:
        raise ConfigError(
            "istar.min_Ns",
            f"must be < istar.max_Ns = {cfg.istar.max_Ns:g}, got {cfg.istar.min_Ns:g}",
        )
    return cfg


class Evaluation(NamedTuple):
    """Objective (and gradient w.r.t. the tuned theta entries) on one push batch."""

    objective: float
    grad: np.ndarray | None  # (k,) d objective / d theta[tuned], None without gradient
    per_push: np.ndarray  # (B,) margin or I* per push
    rollouts: int
    tangents: int


class Tuner:
    """Compiled functions of one tuning run (build once)."""

    def __init__(self, cfg: TuneConfig):
        self.cfg = cfg
        rc = rollout.RolloutConfig(
            support=cfg.support,
            horizon_s=cfg.horizon_s,
            cam_enabled=True,
            cam_smoothing=cfg.cam_smoothing,
            contact_tangents=cfg.contact_tangents,
            criteria=metrics.RecoveryCriteria(margin=cfg.margin),
        )
        self.sim = rollout.make_simulator(rc)
        self.dtype = self.sim.total_mass.dtype
        self.base = rollout.default_params(self.sim)
        self.names = cfg.params
        self.idx = np.array([_IDX[n] for n in self.names], int)
        p = cfg.pushes
        istar = cfg.objective == "softmin_istar"
        n = len(p.directions_deg) * (1 if istar else len(p.impulse_Ns))
        self.batch = n  # pushes per iteration
        # Every primal call runs in chunks of one size (one compile): a search round with its
        # end checks for softmin_istar, a random-search iteration's candidates x pushes (one
        # device call per iteration: in chunks of the push batch a (1+32) iteration on the GPU
        # ran 33 latency-bound calls: 511 s for iteration 0 on an H100 shared with another
        # job), the push batch else.
        if istar:
            chunk = n * (cfg.istar.points + 2)
        elif cfg.method == "random":
            chunk = n * (cfg.random.population + 1)
        else:
            chunk = n
        self.margin_batch = make_margin_batch(self.sim, self.base, chunk=chunk)
        # dm/dI is needed by softmin_istar only; computed always (one tangent more) so that every
        # objective shares one compiled program (and the tests' persistent-cache entries).
        self.margin_grad = make_margin_grad(self.sim, self.base, self.names, wrt_impulse=True)
        self.last_istar: np.ndarray | None = None

    def pushes(self, rng: np.random.Generator) -> push_mod.PushParams:
        """This iteration's batch: directions x impulses (D x M), jittered; (B,)."""
        p = self.cfg.pushes
        d = np.asarray(p.directions_deg, float)
        d = d + rng.uniform(-1, 1, d.shape) * p.direction_jitter_deg
        if self.cfg.objective == "softmin_istar":
            imp = np.zeros_like(d)
        else:
            i = np.asarray(p.impulse_Ns, float)
            d, i = np.meshgrid(d, i, indexing="ij")
            d, i = d.ravel(), i.ravel()
            imp = np.maximum(i + rng.uniform(-1, 1, i.shape) * p.impulse_jitter_Ns, 0.0)
        n = len(d)
        dt = self.dtype
        return push_mod.PushParams(
            impulse_Ns=jnp.asarray(imp, dt),
            direction_deg=jnp.asarray(d, dt),
            duration_s=jnp.full(n, p.duration_s, dt),
            start_s=jnp.full(n, p.start_s, dt),
            height_offset_m=jnp.full(n, p.height_offset_m, dt),
        )

    def _istar_bracket(self, n):
        s = self.cfg.istar
        if self.last_istar is None or len(self.last_istar) != n:
            return np.full(n, s.min_Ns), np.full(n, s.max_Ns), s.first_rounds, True
        c = self.last_istar
        lo = np.clip(c - s.warm_halfwidth_Ns, s.min_Ns, s.max_Ns)
        hi = np.clip(c + s.warm_halfwidth_Ns, s.min_Ns, s.max_Ns)
        return lo, hi, s.rounds, True

    def evaluate(self, theta, pushes, with_grad: bool) -> Evaluation:
        """Objective on ``pushes`` at theta (11,); with its gradient if ``with_grad``."""
        cfg = self.cfg
        b = int(np.shape(pushes.impulse_Ns)[0])
        k = len(self.names)
        theta = jnp.asarray(theta, self.dtype)
        if cfg.objective == "softmin_istar":
            lo, hi, rounds, check = self._istar_bracket(b)
            if with_grad:
                pts = cfg.istar.points
                bg = boundary_gradient(
                    self.margin_batch, self.margin_grad, theta, pushes, lo, hi, rounds, check, pts
                )
                istar, status, rollouts, tangents = bg.istar, bg.status, bg.rollouts, bg.tangents
            else:
                br = bisect_istar(
                    self.margin_batch, theta, pushes, lo, hi, rounds, check, cfg.istar.points
                )
                istar = np.where(br.status == 1, np.nan, br.lo)
                status, rollouts, tangents = br.status, br.rollouts, 0
            # Out-of-range cases: below -> the range's min, above -> the upper end (no gradient).
            val = np.where(status == 1, cfg.istar.min_Ns, np.where(status == 2, hi, istar))
            # A warm bracket that missed (status 1/2) is redone from the full range next time.
            self.last_istar = np.where(status == 0, val, np.nan)
            if np.any(status != 0):
                self.last_istar = None
            obj = float(softmin(val, cfg.softmin_temperature))
            grad = None
            if with_grad:
                grad = softmin_weights(val, cfg.softmin_temperature) @ bg.dtheta
            return Evaluation(obj, grad, val, rollouts, tangents)
        if with_grad:
            g = jax.tree.map(np.asarray, self.margin_grad(theta, pushes))
            m, dm = g.margin, g.dtheta
            rollouts, tangents = b, b * (k + 1)
        else:
            m, _ = self.margin_batch(theta, pushes)
            m, dm = np.asarray(m), None
            rollouts, tangents = b, 0
        if cfg.objective == "mean_margin":
            obj = float(np.mean(m))
            w = np.full(b, 1.0 / b)
        else:
            obj = float(softmin(m, cfg.softmin_temperature))
            w = softmin_weights(m, cfg.softmin_temperature)
        grad = None if dm is None else w @ dm
        return Evaluation(obj, grad, m, rollouts, tangents)

    def evaluate_many(self, thetas: np.ndarray, pushes) -> np.ndarray:
        """Objective (no gradient) of several designs (C, 11) on the same pushes: (C,)."""
        if self.cfg.objective == "softmin_istar":
            saved = self.last_istar
            out = []
            for th in thetas:
                self.last_istar = saved
                out.append(self.evaluate(th, pushes, with_grad=False))
            return out
        b = int(np.shape(pushes.impulse_Ns)[0])
        c = len(thetas)
        th_b = jnp.asarray(np.repeat(np.asarray(thetas), b, axis=0), self.dtype)
        pu = jax.tree.map(lambda x: jnp.tile(x, c), pushes)
        m, _ = self.margin_batch(th_b, pu)
        m = np.asarray(m).reshape(c, b)
        out = []
        for row in m:
            if self.cfg.objective == "mean_margin":
                obj = float(np.mean(row))
            else:
                obj = float(softmin(row, self.cfg.softmin_temperature))
            out.append(Evaluation(obj, None, row, b, 0))
        return out


def _du_dtheta_jac(u) -> np.ndarray:
    """Diagonal of d theta / d u, (11,) (transform derivative; 0 where u is clipped)."""
    _, t = jax.jvp(from_unconstrained, (u,), (jnp.ones_like(u),))
    return np.asarray(t)


class TuneCheckpoint(NamedTuple):
    """Everything ``tune`` carries from one iteration to the next, after iteration
    ``iteration``: resuming from it gives the same history as the uninterrupted run."""

    config_hash: str  # tune_config_hash of the run's config
    iteration: int  # the last completed iteration
    u: np.ndarray  # (11,) unconstrained design after that iteration's update
    adam: AdamState  # moments of the tuned entries (numpy arrays)
    rng_state: dict  # numpy Generator.bit_generator.state before the next iteration
    rollouts: float
    tangents: float
    seconds: float  # wall time spent so far (the history's `seconds` continues from it)
    last_istar: np.ndarray | None  # softmin_istar's warm bracket centres
    history: pd.DataFrame  # rows 0 .. iteration
    provenance: dict | None = None  # provenance.record() of the code that ran the iterations


def tune_config_hash(cfg: TuneConfig) -> str:
    """Hash of what determines a tuning run (everything but the name), and the precision."""
    import hashlib

    data = cfgmod.to_dict(cfg)
    data.pop("name")
    data["precision"] = "float64" if jax.config.jax_enable_x64 else "float32"
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def save_checkpoint(path: Path, ck: TuneCheckpoint) -> None:
    """``ck`` as one ``.npz``: arrays (the history's columns too) exact, the scalars and the rng
    state (integers) as JSON."""
    meta = {
        "config_hash": ck.config_hash,
        "iteration": ck.iteration,
        "rng_state": ck.rng_state,
        "rollouts": ck.rollouts,
        "tangents": ck.tangents,
        "seconds": ck.seconds,
        "history_columns": list(ck.history.columns),
        "provenance": ck.provenance,
    }
    arrays = {"u": ck.u, "m": ck.adam.m, "v": ck.adam.v, "t": ck.adam.t}
    for k, c in enumerate(ck.history.columns):
        col = ck.history[c]
        # text columns (``method``) as fixed-width unicode: no pickled objects in the file
        num = pd.api.types.is_numeric_dtype(col) or pd.api.types.is_bool_dtype(col)
        arrays[f"h{k}"] = col.to_numpy() if num else np.asarray(col.astype(str).tolist(), str)
    if ck.last_istar is not None:
        arrays["last_istar"] = ck.last_istar

    def write(p):
        with open(p, "wb") as f:  # a file object: np.savez would append ".npz" to a name
            np.savez(f, meta=np.asarray(_files.dumps(meta, indent=None)), **arrays)

    simulate._atomic_write(path, write)


def load_checkpoint(path: Path) -> TuneCheckpoint:
    """The checkpoint ``save_checkpoint`` wrote (raises on a file that is not one)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arr = {k: np.array(z[k]) for k in z.files if k != "meta"}
    cols = meta["history_columns"]
    hist = pd.DataFrame(
        {
            c: (a.tolist() if a.dtype.kind == "U" else a)  # text back as Python str
            for c, a in ((c, arr.pop(f"h{k}")) for k, c in enumerate(cols))
        }
    )
    return TuneCheckpoint(
        config_hash=meta["config_hash"],
        iteration=int(meta["iteration"]),
        u=arr["u"],
        adam=AdamState(m=arr["m"], v=arr["v"], t=arr["t"]),
        rng_state=meta["rng_state"],
        rollouts=float(meta["rollouts"]),
        tangents=float(meta["tangents"]),
        seconds=float(meta["seconds"]),
        last_istar=arr.get("last_istar"),
        history=hist,
        provenance=meta.get("provenance"),
    )


def tune(
    cfg: TuneConfig,
    log=print,
    on_iteration=None,
    resume: TuneCheckpoint | None = None,
    tuner: Tuner | None = None,
) -> tuple[pd.DataFrame, np.ndarray]:
    """Run the configured optimizer; returns (history, one row per iteration; final u (11,)).

    ``on_iteration(history_df, u, checkpoint)`` is called after every iteration (incremental
    writing; ``checkpoint`` is a ``TuneCheckpoint``). ``resume``: continue after the
    checkpoint's iteration with its state (same config: the caller checks the hash).
    ``tuner``: the compiled functions (default ``Tuner(cfg)``).
    Columns: iteration, objective, every theta name, grad_norm (of d objective / d theta over
    the tuned entries; NaN for random search), rollouts, tangents, cost (cumulative rollouts +
    tangent_cost tangents), seconds.
    """
    tuner = Tuner(cfg) if tuner is None else tuner
    rng = np.random.default_rng(cfg.seed)
    dt = tuner.dtype
    theta0 = design_to_vector(simulate.design_from_config(cfg.init, dt))
    u = np.array(to_unconstrained(theta0), float)  # a writable copy
    idx = tuner.idx
    state = adam_init(jnp.asarray(u[idx]))
    rows: list[dict] = []
    cost = rollouts = tangents = 0.0
    first, spent = 0, 0.0
    if resume is not None:
        first, spent = resume.iteration + 1, resume.seconds
        u = np.array(resume.u, float)
        state = AdamState(*(jnp.asarray(x) for x in resume.adam))
        rng.bit_generator.state = resume.rng_state
        rollouts, tangents = resume.rollouts, resume.tangents
        tuner.last_istar = None if resume.last_istar is None else np.array(resume.last_istar)
        rows = resume.history.to_dict("records")
        cost = rollouts + cfg.tangent_cost * tangents
    chash = tune_config_hash(cfg)
    t0 = time.perf_counter() - spent
    for it in range(first, cfg.iterations):
        if cfg.budget_rollouts > 0 and cost >= cfg.budget_rollouts:
            break  # a resumed run whose budget was spent
        pushes = tuner.pushes(rng)
        theta = np.array(from_unconstrained(jnp.asarray(u)))
        theta[np.setdiff1d(np.arange(N_THETA), idx)] = np.asarray(theta0)[
            np.setdiff1d(np.arange(N_THETA), idx)
        ]
        gnorm = float("nan")
        if cfg.method == "adam":
            ev = tuner.evaluate(theta, pushes, with_grad=True)
            rollouts += ev.rollouts
            tangents += ev.tangents
            obj = ev.objective
            g_theta = np.nan_to_num(ev.grad, nan=0.0, posinf=0.0, neginf=0.0)
            gnorm = float(np.linalg.norm(g_theta))
            detail = f"|grad| {gnorm:.3g}"
            g_u = g_theta * _du_dtheta_jac(jnp.asarray(u))[idx]
            u_new, state = adam_step(cfg.adam, state, jnp.asarray(u[idx]), jnp.asarray(g_u))
            row_theta = theta
            u[idx] = np.asarray(u_new)
        else:
            cand = [u.copy()]
            for _ in range(cfg.random.population):
                c = u.copy()
                c[idx] += rng.normal(0.0, cfg.random.sigma, len(idx))
                cand.append(c)
            thetas = np.stack([np.asarray(from_unconstrained(jnp.asarray(c))) for c in cand])
            fixed = np.setdiff1d(np.arange(N_THETA), idx)
            thetas[:, fixed] = np.asarray(theta0)[fixed]
            evs = tuner.evaluate_many(thetas, pushes)
            for ev in evs:
                rollouts += ev.rollouts
                tangents += ev.tangents
            objs = np.array([ev.objective for ev in evs])
            best = int(np.argmax(objs))
            obj = float(objs[0])  # the incumbent's objective on this batch
            detail = f"best of {len(cand)} candidates {float(objs[best]):.4f}"
            row_theta = thetas[0]
            u = cand[best]
            if cfg.objective == "softmin_istar":
                tuner.last_istar = None if best != 0 else tuner.last_istar
        cost = rollouts + cfg.tangent_cost * tangents
        row = {"iteration": it, "objective": obj, "method": cfg.method}
        row |= dict(zip(NAMES, map(float, row_theta), strict=True))
        row |= {
            "grad_norm": gnorm,
            "rollouts": int(rollouts),
            "tangents": int(tangents),
            "cost": float(cost),
            "seconds": time.perf_counter() - t0,
        }
        rows.append(row)
        log(
            f"iter {it}: objective {obj:.4f}, {detail}, cost {cost:.0f} rollouts, "
            f"{row['seconds']:.0f} s"
        )
        hist = pd.DataFrame(rows)
        if on_iteration is not None:
            ck = TuneCheckpoint(
                config_hash=chash,
                iteration=it,
                u=np.array(u),
                adam=AdamState(*(np.asarray(x) for x in state)),
                rng_state=rng.bit_generator.state,
                rollouts=rollouts,
                tangents=tangents,
                seconds=row["seconds"],
                last_istar=None if tuner.last_istar is None else np.array(tuner.last_istar),
                history=hist,
            )
            on_iteration(hist, u, ck)
        if cfg.budget_rollouts > 0 and cost >= cfg.budget_rollouts:
            log(f"budget of {cfg.budget_rollouts:g} rollouts spent")
            break
    return pd.DataFrame(rows), u


def final_theta(cfg: TuneConfig, u) -> np.ndarray:
    """The design after the last update (untuned entries at ``init``), (11,)."""
    theta0 = np.asarray(design_to_vector(simulate.design_from_config(cfg.init, jnp.float64)))
    # u's own precision (float64 numpy): float32 where JAX runs without x64, no warning
    theta = np.asarray(from_unconstrained(jnp.asarray(u)), float)
    idx = np.array([_IDX[n] for n in cfg.params], int)
    out = theta0.copy()
    out[idx] = theta[idx]
    return out


def tuned_yaml(cfg: TuneConfig, theta: np.ndarray, note: str = "") -> str:
    """A simulate config (``config.load_config`` accepts it) with the tuned ``controller:``."""
    v = dict(zip(NAMES, map(float, theta), strict=True))

    def gain(x):
        return float(min(max(x, 1e-6), _GAIN_MAX))

    doc = {
        "name": f"{cfg.name}_tuned",
        "support": cfg.support,
        "horizon_s": 3.0,
        "push": {
            "start_s": 1.0,
            "impulse_Ns": float(cfg.pushes.impulse_Ns[0]),
            "direction_deg": float(cfg.pushes.directions_deg[0]),
            "duration_s": cfg.pushes.duration_s,
            "height_offset_m": cfg.pushes.height_offset_m,
        },
        "controller": {
            "cam_enabled": True,
            "alpha": {a: float(min(max(v[f"alpha_{a}"], 0.0), 1.0)) for a in "xyz"},
            "beta": {a: float(min(max(v[f"beta_{a}"], 1e-6), 1.0)) for a in "xyz"},
            "kp": gain(v["kp"]),
            "ql": gain(v["ql"]),
            "qp": gain(v["qp"]),
            "ka": gain(v["ka"]),
            "mu": float(min(max(v["mu"], 1e-6), 2.0)),
        },
        "seed": cfg.seed,
    }
    head = f"# cam-push tune: {cfg.name}, method {cfg.method}, objective {cfg.objective}\n"
    if note:
        head += "".join(f"# {line}\n" for line in note.splitlines())
    return head + yaml.safe_dump(doc, sort_keys=False)


def plot_convergence(hist: pd.DataFrame, path: str, title: str) -> None:
    """Objective and gradient norm vs cumulative cost (rollouts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax[0].plot(hist["cost"], hist["objective"], marker="o", ms=3)
    ax[0].set_ylabel("objective")
    if np.isfinite(hist["grad_norm"]).any():
        ax[1].semilogy(hist["cost"], hist["grad_norm"], marker="o", ms=3)
    ax[1].set_ylabel("|d objective / d theta|")
    ax[1].set_xlabel("cost (rollouts + tangent_cost x tangents)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


class TuneError(Exception):
    """A tuning run that cannot start as asked (e.g. DIR holds a different run's checkpoint)."""


CHECKPOINT = "checkpoint.npz"


def tune_main(cfg: TuneConfig, out: Path, args, log=print) -> int:
    """``cam-push tune CONFIG --out DIR [--fresh]``: history.parquet, tuned.yaml and
    checkpoint.npz after every iteration, then convergence.png, meta.json.

    A DIR with the checkpoint of the same config (and precision) resumes after its last
    iteration (the same history as an uninterrupted run); one of a different config is refused
    (``TuneError``) unless ``--fresh``, which starts over.
    """
    resume = None
    ck_path = out / CHECKPOINT
    prov = provenance.record()
    if getattr(args, "fresh", False):
        ck_path.unlink(missing_ok=True)  # start over: the old run's state must not come back
    elif ck_path.exists():
        try:
            resume = load_checkpoint(ck_path)
        except (OSError, ValueError, KeyError) as e:
            msg = f"--out: {ck_path} is not a readable checkpoint ({e}); use --fresh"
            raise TuneError(msg) from None
        if resume.config_hash != tune_config_hash(cfg):
            raise TuneError(
                f"--out: {out} holds a tuning run of a different config or precision "
                "(use another DIR, or --fresh to start over)"
            )
        diff = provenance.difference(resume.provenance, prov)
        if diff is not None:
            raise TuneError(
                f"--out: {out} holds {resume.iteration + 1} iterations computed by other code "
                f"({diff}); rerun with --fresh to start over with this code, or use another --out"
            )
    out.mkdir(parents=True, exist_ok=True)
    w = simulate._atomic_write
    start = time.strftime("%Y-%m-%dT%H:%M:%S")
    meta = {
        "config": cfgmod.to_dict(cfg),
        "device": device_label(),
        "dtype": str(jnp.asarray(0.0).dtype),
        "provenance": prov,
        "start": start,
        "end": None,
        "status": "running",
    }
    _files.write_json(out / "meta.json", meta)

    def write(hist, u, ck):
        _files.write_parquet(out / "history.parquet", hist, provenance=prov)
        th = final_theta(cfg, u)
        w(out / "tuned.yaml", lambda p: Path(p).write_text(tuned_yaml(cfg, th)))
        save_checkpoint(ck_path, ck._replace(provenance=prov))  # last: a crash before it
        # repeats this iteration
        outdir.check_interrupted()  # a signal whose exception a callback lost: stop here

    log(
        f"tuning {cfg.name}: {cfg.method}, objective {cfg.objective}, {len(cfg.params)} "
        f"parameters, {cfg.iterations} iterations at most"
        + (f"; resuming after iteration {resume.iteration}" if resume is not None else "")
    )
    try:
        hist, u = tune(cfg, log=log, on_iteration=write, resume=resume)
    except BaseException as e:
        end = {"end": time.strftime("%Y-%m-%dT%H:%M:%S")}
        if outdir.interruption(e) is not None:
            _files.write_json(out / "meta.json", meta | end | {"status": "interrupted"})
        else:
            err = " ".join(f"{type(e).__name__}: {e}".split())
            _files.write_json(out / "meta.json", meta | end | {"status": "failed", "error": err})
        raise
    th = final_theta(cfg, u)
    note = (
        f"final objective on its last batch {hist['objective'].iloc[-1]:.4f} "
        f"(first {hist['objective'].iloc[0]:.4f}); cost {hist['cost'].iloc[-1]:.0f} rollouts"
    )
    _files.write_parquet(out / "history.parquet", hist, provenance=prov)
    w(out / "tuned.yaml", lambda p: Path(p).write_text(tuned_yaml(cfg, th, note)))
    w(out / "convergence.png", lambda p: plot_convergence(hist, p, f"{cfg.name}: {cfg.method}"))
    meta |= {
        "end": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "status": "complete",
        "tuned": dict(zip(NAMES, map(float, th), strict=True)),
    }
    _files.write_json(out / "meta.json", meta)
    log(f"wrote {out}/history.parquet, tuned.yaml, convergence.png, meta.json")
    return 0
