"""Automatic tuning of the design parameters by their margin gradients, and random search.

The paper's future work ("methods for automatically tuning the design parameters").
The design vector theta, the margin m(theta, I) with its forward-mode gradient and the boundary
gradient of I*(theta) are ``gradients``'s.

Tuning. Adam (written here) on unconstrained u with ``theta = transform(u)``
(``gradients.from_unconstrained``): alpha = sigmoid(u), beta = sigmoid(u) (in (0, 1)), kp, ql, qp,
ka = exp(u) (> 0), mu = 2 sigmoid(u) (in (0, 2)).
Objectives (maximized; ``TuneConfig.objective``):

* ``mean_margin``: mean of m over the push batch;
* ``softmin_margin``: soft-min over the batch, ``-k log mean exp(-m / k)`` (k =
  ``softmin_temperature``, margin units), a soft worst case over directions at given impulses;
* ``softmin_istar``: the soft-min over directions of I*(theta) (k in N s), its gradient by the
  implicit function theorem (``gradients.boundary_gradient``).

The baseline ``method: random`` is a (1 + lambda) random search in the same u-space, scored on the
same push batches, stopped at the same rollout budget.

The gradient is the exact forward-mode one, or with ``smoothing_pairs`` > 0 randomized smoothing
(``gradients.GradSmoothing``, ``2 smoothing_pairs + 1`` exact calls per gradient).

Costs are counted in rollouts (primal trajectories) and tangents (one jvp direction of one
rollout); ``budget_rollouts`` is spent at ``rollouts + tangent_cost * tangents``.

``cam-push tune``: ``TuneConfig``, the ``Tuner``'s compiled functions, resumable checkpoints
(``TuneCheckpoint``), the tuned simulate config (``tuned_yaml``) and the convergence plot.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import yaml

from cam_push._device import device_label
from cam_push.sim import metrics, rollout
from cam_push.sim import push as push_mod
from cam_push.sim.contact_solve import CONTACT_TANGENTS
from cam_push.studies import config as cfgmod
from cam_push.studies import files as _files
from cam_push.studies import outdir, provenance, simulate
from cam_push.studies.config import (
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
from cam_push.studies.gradients import (
    CONTACT_TANGENTS_DOC,
    N_THETA,
    NAMES,
    SMOOTHING_PAIRS,
    SMOOTHING_PAIRS_DOC,
    SMOOTHING_SIGMA,
    SMOOTHING_SIGMA_DOC,
    GradSmoothing,
    Names,
    bisect_istar,
    boundary_gradient,
    design_to_vector,
    from_unconstrained,
    make_margin_batch,
    make_margin_grad,
    to_unconstrained,
)

__all__ = [
    "AdamState",
    "TuneCheckpoint",
    "TuneConfig",
    "TuneError",
    "adam_init",
    "adam_step",
    "load_checkpoint",
    "load_tune_config",
    "save_checkpoint",
    "softmin",
    "tune",
    "tune_config_hash",
    "tune_main",
]

_IDX = {n: i for i, n in enumerate(NAMES)}

# Gains the simulate config accepts: (0, 100].
_GAIN_MAX = 100.0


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
    smoothing_pairs: int = option(0, SMOOTHING_PAIRS, SMOOTHING_PAIRS_DOC)
    smoothing_rel_sigma: float = option(0.02, SMOOTHING_SIGMA, SMOOTHING_SIGMA_DOC)
    margin: str = option("reserve", Choice(cfgmod.MARGINS), cfgmod.MARGIN_DOC)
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
        # smoothing_pairs > 0: GradSmoothing's mean of the exact gradients at 2 pairs jittered
        # designs (drawn from the config's seed), one exact call each and one at theta.
        self.smoothing = GradSmoothing(cfg.smoothing_pairs, cfg.smoothing_rel_sigma, seed=cfg.seed)
        self.margin_grad = make_margin_grad(
            self.sim, self.base, self.names, wrt_impulse=True, smoothing=self.smoothing
        )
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
                    self.margin_batch,
                    self.margin_grad,
                    theta,
                    pushes,
                    lo,
                    hi,
                    rounds,
                    check,
                    pts,
                    grad_calls=self.smoothing.calls,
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
            calls = self.smoothing.calls
            rollouts, tangents = b * calls, b * (k + 1) * calls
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
