"""Stability regions: the largest recoverable impulse per push direction and parameter set.

``cam-push region CONFIG.yaml --out DIR``. The config extends ``simulate``'s: ``push.direction_deg``
is a number or a list, ``push.impulse_Ns`` a search range ``{min: .., max: ..}``, and ``support``,
``controller.cam_enabled``, ``controller.alpha``, ``controller.beta`` may be lists (a grid).

Search. Every case (support x CAM x alpha x beta x direction) keeps a bracket ``[lo, hi]``
(recovered at ``lo``, not at ``hi``) that shrinks until ``hi - lo <= resolution_Ns``. It assumes
recovery is monotone in the impulse, as it is for a balancer without stepping. Each round is one
(or, when it does not fit ``batch_size``, a few) batched rollout call; a round costs the same
wall time on a GPU whether it simulates 100 or 1000 rollouts (latency-bound), so the number of
rounds sets the time to a map.

* ``search: bisection``: two rounds for the range ends, then one midpoint per case and round:
  ``2 + ceil(log2(range / resolution))`` rounds of ``n_cases`` rollouts.
* ``search: multisection`` (default): ``m`` impulses per case and round, ``m`` chosen from
  ``batch_size // n_cases``. Round 1 evaluates ``m`` evenly spaced impulses from ``min`` to
  ``max`` (the range ends included), each later round ``m`` evenly spaced interior points of the
  bracket, which shrinks by ``m + 1``. ``m`` is the smallest count that reaches the fewest
  rounds ``batch_size`` allows (fewer rollouts, same number of rounds). With
  ``batch_size < 2 n_cases`` it is the bisection. The new bracket is ``[last recovered impulse
  before the first failure, first failure]``: with one interior point that is the bisection step.
* ``rounds: R`` (multisection only; default 0: as above) fixes the number of rounds instead:
  ``m`` is the smallest count that resolves the range in at most ``R`` rounds, whatever
  ``batch_size`` (a round that does not fit it takes several calls). ``rounds: 1`` is a grid
  search: ``m = ceil((max - min) / resolution_Ns) + 1`` evenly spaced impulses from ``min`` to
  ``max``, and the bracket is the same first failure along that grid, so with a monotone
  recovery it brackets the same boundary as more rounds (exactly the same bracket where the
  grids nest, e.g. 0 .. 40 N s at 5 N s in 1 round of 9 or 2 rounds of 3 impulses).

Either way ``max_impulse_Ns`` is the bracket's ``lo``: an impulse that was simulated and
recovered, within ``resolution_Ns`` of the boundary, and ``upper_bracket_Ns`` the simulated
failure above it. Cases whose ``min`` already falls get ``status = below_range`` (and NaN);
cases that recover at ``max`` get ``above_range``; both keep the bracket ``[min, max]``. The two
methods give the same boundary (brackets that overlap, each at most ``resolution_Ns`` wide), on
different impulse grids (tests/test_region.py).

Shared prefix (``share_prefix: true``, default). Until the push starts, every impulse and every
direction of a design (``alpha``, ``beta``) runs the same rollout (the force is exactly 0
before its window, whatever its size and direction), so the search simulates those ticks once
per design in its first round (``rollout.Simulator.prefix``, a batch of one row per design:
``prefix_designs``) and continues every case and impulse from its design's state
(``Simulator.rollout_from``): each round then costs ``horizon - start`` instead of the whole
horizon. Only when the push starts at least ``MIN_PREFIX_STEPS`` ticks in: it compiles two
programs instead of one. The continued rollouts agree with whole ones to round-off
(tests/test_region.py::test_shared_prefix_continues_the_same_rollout).

Fallen rollouts' QPs stop (``freeze_qps_after_fall: true``, default). Once a rollout has
fallen, nothing after can make it recovered, and the search reads only ``recovered``; but under
``vmap`` a QP's loop runs as many iterations as the slowest problem of the batch, and a fallen
robot's wrench QP is the slowest (it runs its whole budget of 200 iterations on many ticks).
With the option its QPs return the last tick's solutions (``qp.SKIPPED``) from the tick after
the fall on (``rollout.RolloutConfig.freeze_qps_after_fall``).

Writes ``DIR/boundary.parquet``, ``DIR/region.png`` (polar plot; bars below three directions)
and ``DIR/meta.json``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cam_push import qp
from cam_push.control import motion_opt, wbc
from cam_push.sim import rollout
from cam_push.studies import config as cfgmod
from cam_push.studies import outdir
from cam_push.studies.config import (
    Boolean,
    Choice,
    ConfigError,
    Integer,
    Number,
    PerAxis,
    Spec,
    Text,
    option,
    parse_section,
    section,
)
from cam_push.studies.search import first_failure_bracket, interior_points

__all__ = [
    "SEARCH_METHODS",
    "RegionConfig",
    "SearchPlan",
    "SearchResult",
    "case_rows",
    "load_region_config",
    "make_runner",
    "plan_search",
    "run_region",
    "search",
    "search_cases",
    "write_region",
]

SEARCH_METHODS = ("multisection", "bisection")


@dataclasses.dataclass(frozen=True)
class OneOrList(Spec):
    """One value or a non-empty list of values of ``inner`` (a grid axis); gives a tuple."""

    inner: Spec = dataclasses.field(default_factory=Number)

    def describe(self) -> str:
        return f"{self.inner.describe()}, or a non-empty list of them"

    def parse(self, value: Any, path: str, default: Any) -> tuple:
        if isinstance(value, list):
            if not value:
                raise self.fail(path, value)
            d = default[0] if default else None
            return tuple(self.inner.parse(v, f"{path}[{i}]", d) for i, v in enumerate(value))
        return (self.inner.parse(value, path, default[0] if default else None),)


@dataclasses.dataclass(frozen=True)
class Interval(Spec):
    """A search range ``{min: a, max: b}`` with ``lo <= a < b``; gives ``(a, b)``."""

    lo: float = 0.0

    def describe(self) -> str:
        return f"a mapping {{min: .., max: ..}} with {self.lo:g} <= min < max"

    def parse(self, value: Any, path: str, default: Any) -> tuple[float, float]:
        if not isinstance(value, Mapping):
            raise self.fail(path, value)
        for k in value:
            if k not in ("min", "max"):
                raise ConfigError(f"{path}.{k}", "unknown key (allowed: min, max)")
        num = Number(lo=self.lo)
        a = num.parse(value["min"], f"{path}.min", None) if "min" in value else default[0]
        b = num.parse(value["max"], f"{path}.max", None) if "max" in value else default[1]
        if not a < b:
            raise ConfigError(path, f"must have min < max, got min {a:g}, max {b:g}")
        return (a, b)


@dataclasses.dataclass(frozen=True)
class RegionPush:
    start_s: float = option(1.0, Number(lo=0.0), "s, start time")
    impulse_Ns: tuple[float, float] = option((0.0, 60.0), Interval(), "N s, search range")
    direction_deg: tuple[float, ...] = option((0.0,), OneOrList(Number()), "deg, grid axis")
    duration_s: float = option(0.1, Number(lo=0.0, lo_open=True), "s, half-sine duration")
    height_offset_m: float = option(0.0, Number(lo=-0.3, hi=0.3), "m, from hip height")


@dataclasses.dataclass(frozen=True)
class RegionController:
    cam_enabled: tuple[bool, ...] = option((False,), OneOrList(Boolean()), "grid axis")
    alpha: tuple[tuple[float, float, float], ...] = option(
        ((0.9, 0.9, 0.9),), OneOrList(PerAxis(Number(lo=0.0, hi=1.0))), "eq. (23), grid axis"
    )
    beta: tuple[tuple[float, float, float], ...] = option(
        ((0.4, 0.4, 0.4),),
        OneOrList(PerAxis(Number(lo=0.0, hi=1.0, lo_open=True))),
        "eq. (27), grid axis",
    )
    mu: float = option(0.5, Number(lo=0.0, hi=2.0, lo_open=True), "friction coefficient")
    # Scalings of the motion optimization's diagonal weights (not grid axes): what `cam-push
    # tune` writes in tuned.yaml, so a tuned design's map can be searched independently.
    kp: float = option(1.0, cfgmod.GAIN_SCALE, "scaling of K_p (eq. 16)")
    ql: float = option(1.0, cfgmod.GAIN_SCALE, "scaling of Q_l (eq. 13)")
    qp: float = option(1.0, cfgmod.GAIN_SCALE, "scaling of Q_p (eq. 13)")
    ka: float = option(1.0, cfgmod.GAIN_SCALE, "scaling of K_a (eq. 17)")
    l_max: tuple[tuple[float, float, float], ...] = option(
        ((0.0, 0.0, 0.0),),
        OneOrList(cfgmod.STORAGE_BOUND),
        cfgmod.STORAGE_BOUND_DOC + "; grid axis (CAM on only)",
    )


@dataclasses.dataclass(frozen=True)
class RegionConfig:
    name: str = option("region", Text(), "run name")
    support: tuple[str, ...] = option(
        ("double",), OneOrList(Choice(("double", "single_right"))), "grid axis"
    )
    horizon_s: float = option(3.0, Number(lo=0.0, lo_open=True), "s, simulated time per rollout")
    joint_rate_fraction: float = option(1.0, cfgmod.JOINT_SHARE, cfgmod.JOINT_RATE_FRACTION_DOC)
    joint_range_fraction: float = option(1.0, cfgmod.JOINT_SHARE, cfgmod.JOINT_RANGE_FRACTION_DOC)
    resolution_Ns: float = option(0.5, Number(lo=0.0, lo_open=True), "N s, search stop")
    batch_size: int = option(256, Integer(lo=1), "rollouts per compiled batch")
    search: str = option(
        "multisection", Choice(SEARCH_METHODS), "impulses per case and round: batch/cases, or 1"
    )
    rounds: int = option(
        0, Integer(lo=0), "multisection: at most this many rounds (0: the fewest batch_size allows)"
    )
    share_prefix: bool = option(
        True,
        Boolean(),
        "simulate the ticks before the push once per design, not per direction and impulse "
        "(when they are at least MIN_PREFIX_STEPS = 200)",
    )
    freeze_qps_after_fall: bool = option(
        True,
        Boolean(),
        "once a rollout has fallen, its controller's QPs stop iterating (a fall is final: "
        "recovered is unchanged, the batch's QP loops get shorter)",
    )
    push: RegionPush = dataclasses.field(
        default_factory=RegionPush, metadata=section(RegionPush, "the push")
    )
    controller: RegionController = dataclasses.field(
        default_factory=RegionController, metadata=section(RegionController, "controller")
    )
    seed: int = option(0, Integer(lo=0), "random seed")

    def __post_init__(self):
        cfgmod.check_push_ends(
            self.push.start_s, self.push.duration_s, self.horizon_s, "push.start_s"
        )
        if self.rounds and self.search != "multisection":
            raise ConfigError("rounds", "only with search: multisection (or rounds: 0)")


def load_region_config(source) -> RegionConfig:
    """Validated region config from a YAML path or a mapping (raises ``ConfigError``)."""
    data = cfgmod.read_mapping(source)
    cfg = parse_section(RegionConfig, data)
    c = cfg.controller
    cfgmod.warn_cam_only(data.get("controller"), c, c.cam_enabled)
    return cfg


def _params_batch(sim: rollout.Simulator, cfg: RegionConfig, cases, impulses):
    """RolloutParams for ``cases`` (alpha, beta, direction) at ``impulses`` (batch axis 0), with
    the config's ``mu`` and gain scalings (``rollout.apply_design`` per row)."""
    dt = sim.total_mass.dtype
    n = len(cases)
    base = rollout.default_params(sim)
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), base)
    push = p.push._replace(
        impulse_Ns=jnp.asarray(impulses, dt),
        direction_deg=jnp.asarray([c[2] for c in cases], dt),
        duration_s=jnp.full(n, cfg.push.duration_s, dt),
        start_s=jnp.full(n, cfg.push.start_s, dt),
        height_offset_m=jnp.full(n, cfg.push.height_offset_m, dt),
    )
    c = cfg.controller
    design = rollout.Design(
        alpha=jnp.asarray([k[0] for k in cases], dt),
        beta=jnp.asarray([k[1] for k in cases], dt),
        **{k: jnp.full(n, getattr(c, k), dt) for k in ("kp", "ql", "qp", "ka", "mu")},
    )
    if len(c.l_max) != 1:
        raise ValueError("_params_batch needs one l_max (run_region loops over its grid axis)")
    p = rollout.with_storage_bound(p._replace(push=push), c.l_max[0])
    return jax.vmap(lambda pi, di: rollout.apply_design(sim, pi, di))(p, design)


# Relative slack when comparing a bracket width with the resolution (float round-off of the
# evenly spaced impulses; 1e-9 is far below any resolution a config can ask for).
_WIDTH_RTOL = 1e-9


class SearchPlan(NamedTuple):
    """How the search of one (support, CAM) pair runs (see the module docstring)."""

    method: str  # what runs: "bisection" | "multisection" (after the batch_size fallback)
    points: int  # impulses per case and round (1: bisection)
    rounds: int  # rounds of batched calls, the range ends' rounds included
    batch: int  # rollouts per compiled call (one shape for the whole search)


class SearchResult(NamedTuple):
    """Outcome of one (support, CAM) search over ``n`` cases.

    ``lo``, ``hi``: (n,) N s, the final brackets; ``ok_min``, ``ok_max``: (n,) bool, recovered at
    the range ends. ``rollouts``: rollouts asked for (padding excluded); ``calls``: batched calls
    of ``plan.batch`` rollouts each; ``seconds``: wall time of the search (s, compile included
    unless the runner was compiled beforehand).
    """

    lo: np.ndarray
    hi: np.ndarray
    ok_min: np.ndarray
    ok_max: np.ndarray
    plan: SearchPlan
    rollouts: int
    calls: int
    seconds: float
    prefix_steps: int = 0  # ticks simulated once per design (0: none shared)
    prefix_calls: int = 0  # batched calls of ``prefix_batch`` rows that simulated them
    prefix_batch: int = 0  # rows per prefix call: the designs, at most ``plan.batch``
    round_seconds: tuple[float, ...] = ()  # (rounds,) s: each round's wall time (1: with prefix)
    prefix_seconds: float = 0.0  # s: wall time of the prefix calls (part of round 1)


class Runner(NamedTuple):
    """A simulator and its batched rollout ``run(params) -> RolloutResult`` (leading axis:
    ``SearchPlan.batch``); ``run`` may be ``rollout.batched(sim)`` or an AOT-compiled
    executable of it.

    With ``prefix_steps > 0`` the search runs ``prefix(params) -> RolloutState`` once per design
    (the ticks before the push, ``Simulator.prefix``) and ``run_from(params, state) ->
    RolloutResult`` per impulse (``Simulator.rollout_from``) instead of ``run``.
    """

    sim: rollout.Simulator
    run: Any
    prefix: Any = None
    run_from: Any = None
    prefix_steps: int = 0


@jax.jit
def _take_rows(tree, rows):
    """Rows ``rows`` of every leaf of ``tree`` (one dispatch, not one per leaf)."""
    return jax.tree.map(lambda x: x[rows], tree)


def prefix_designs(cases) -> tuple[np.ndarray, np.ndarray]:
    """The designs of ``cases`` = [(alpha3, beta3, direction)] that a shared prefix simulates:
    ``(first, design_of)``, ``first[j]`` the first case of design ``j`` (distinct ``(alpha,
    beta)`` in order of appearance) and ``design_of[i]`` the design of case ``i``. The ticks
    before a push do not depend on its direction or impulse, so one prefix row per design
    serves every case of it."""
    index: dict = {}
    design_of = np.array(
        [index.setdefault((tuple(c[0]), tuple(c[1])), len(index)) for c in cases], dtype=np.int64
    )
    first = np.array([int(np.argmax(design_of == j)) for j in range(len(index))], dtype=np.int64)
    return first, design_of


@jax.jit
def _concat_rows(parts):
    """The leaves of ``parts`` (a list of pytrees) concatenated along axis 0 (one dispatch)."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)


# The shortest shared prefix worth compiling two programs (the prefix and the continuation,
# ~20-25 s each on a CPU) instead of the whole rollout's one: 200 ticks (0.2 s).
MIN_PREFIX_STEPS = 200


def _multisection_rounds(ratio: float, points: int) -> int:
    """Rounds of the ``points``-impulse schedule (``points >= 2``) until a range of
    ``ratio`` resolutions is resolved: round 1 leaves ``ratio / (points - 1)``, each later round
    divides by ``points + 1``."""
    width, rounds = ratio / (points - 1), 1
    while width > 1.0 + _WIDTH_RTOL:
        width /= points + 1
        rounds += 1
    return rounds


def _points_for_rounds(ratio: float, rounds: int) -> int:
    """The smallest ``points >= 2`` whose schedule resolves ``ratio`` resolutions in at most
    ``rounds`` rounds (``_multisection_rounds`` does not grow with ``points``; one round always
    suffices with ``ceil(ratio) + 1``, every resolution step from min to max)."""
    lo, hi = 2, max(2, math.ceil(ratio) + 1)
    while lo < hi:
        mid = (lo + hi) // 2
        if _multisection_rounds(ratio, mid) <= rounds:
            hi = mid
        else:
            lo = mid + 1
    return lo


def plan_search(
    n_cases: int,
    impulse_range: tuple[float, float],
    resolution: float,
    batch_size: int | None,
    method: str = "multisection",
    points: int | None = None,
    rounds: int | None = None,
) -> SearchPlan:
    """The schedule of a search over ``n_cases`` cases (``impulse_range`` and ``resolution`` in
    N s). ``points`` forces the impulses per case and round of a multisection (tests,
    benchmarks); by default it is the smallest count that needs no more rounds than
    ``batch_size // n_cases`` would. ``rounds`` (multisection, not with ``points``) instead
    takes the smallest count that needs at most ``rounds`` rounds, whatever ``batch_size``.
    ``batch_size = None``: no limit, every round is one call (without ``points`` or ``rounds``
    that is one round)."""
    if method not in SEARCH_METHODS:
        raise ValueError(f"method must be one of {SEARCH_METHODS}, got {method!r}")
    if points is not None and points < 1:
        raise ValueError(f"points must be >= 1, got {points}")
    if rounds is not None and (rounds < 1 or method != "multisection" or points is not None):
        raise ValueError(f"rounds must be >= 1, for a multisection without points, got {rounds}")
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be >= 1 or None, got {batch_size}")
    ratio = (impulse_range[1] - impulse_range[0]) / resolution

    def batch(rollouts_per_round: int) -> int:
        return rollouts_per_round if batch_size is None else min(batch_size, rollouts_per_round)

    if rounds is not None:
        m = _points_for_rounds(ratio, rounds)
        return SearchPlan("multisection", m, _multisection_rounds(ratio, m), batch(n_cases * m))
    if points is not None:
        m_max = points
    elif batch_size is None:
        m_max = _points_for_rounds(ratio, 1)
    else:
        m_max = batch_size // n_cases
    if method == "bisection" or m_max < 2:
        rounds = 2 + max(0, math.ceil(math.log2(ratio)))  # the range ends, then midpoints
        return SearchPlan("bisection", 1, rounds, batch(n_cases))
    fewest = _multisection_rounds(ratio, m_max)
    m = m_max
    if points is None:
        m = next(k for k in range(2, m_max + 1) if _multisection_rounds(ratio, k) == fewest)
    return SearchPlan("multisection", m, fewest, batch(n_cases * m))


def make_runner(
    support: str,
    horizon_s: float,
    cam: bool,
    joint_share: motion_opt.JointLimitShare = motion_opt.FULL_LIMITS,
    wbc_qp: qp.QPSettings | None = None,
    motion_qp: qp.QPSettings | None = None,
    push_start_s: float | None = None,
    freeze_qps_after_fall: bool = True,
    min_prefix_steps: int = MIN_PREFIX_STEPS,
) -> Runner:
    """The simulator of one (support, CAM) pair in the current precision (float64 iff x64 is
    enabled) and ``rollout.batched`` of it (compiles on its first call).
    ``wbc_qp``, ``motion_qp``: the wrench and motion QPs' settings (None: the controller's
    own), for benchmarks of the solver options. ``push_start_s`` (s): share the ticks before a
    push that starts then (``Runner.prefix``) when they are at least ``min_prefix_steps``
    (default ``MIN_PREFIX_STEPS``); None: never. ``freeze_qps_after_fall``:
    ``rollout.RolloutConfig``'s (a map reads only ``recovered``, which it leaves unchanged)."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    motion = motion_opt.MotionOptConfig(support=support, joint_share=joint_share)
    if motion_qp is not None:
        motion = dataclasses.replace(motion, qp_settings=motion_qp)
    w = wbc.WbcConfig(support=support)
    if wbc_qp is not None:
        w = dataclasses.replace(w, qp_settings=wbc_qp)
    rcfg = rollout.RolloutConfig(
        support=support,
        horizon_s=horizon_s,
        cam_enabled=cam,
        motion=motion,
        wbc=w,
        freeze_qps_after_fall=freeze_qps_after_fall,
    )
    sim = rollout.make_simulator(rcfg, dtype=dtype)
    k = 0 if push_start_s is None else rollout.quiet_steps(sim, push_start_s)
    if k < min_prefix_steps:
        return Runner(sim, rollout.batched(sim))
    return Runner(
        sim,
        rollout.batched(sim),
        prefix=jax.jit(rollout.vmap_blocks(lambda p: sim.prefix(p, k))),
        run_from=jax.jit(rollout.vmap_blocks(lambda p, st: sim.rollout_from(p, st, k))),
        prefix_steps=k,
    )


def search_cases(
    cfg: RegionConfig,
    support: str,
    cam: bool,
    cases,
    log=print,
    runner: Runner | None = None,
    points: int | None = None,
) -> SearchResult:
    """Search one (support, cam) pair over ``cases`` = [(alpha3, beta3, direction)] with
    ``cfg.search`` and ``cfg.rounds`` (see the module docstring); ``runner`` reuses a built (or
    compiled) one, ``points`` forces the impulses per case and round (``plan_search``; not with
    ``cfg.rounds``)."""
    runner = runner or make_runner(
        support,
        cfg.horizon_s,
        cam,
        cfgmod.joint_share(cfg),
        push_start_s=cfg.push.start_s if cfg.share_prefix else None,
        freeze_qps_after_fall=cfg.freeze_qps_after_fall,
    )
    sim, run = runner.sim, runner.run
    if runner.prefix_steps > rollout.quiet_steps(sim, cfg.push.start_s):
        raise ValueError(
            f"the runner shares {runner.prefix_steps} ticks, but the push starts at "
            f"{cfg.push.start_s} s: build it with make_runner(push_start_s=...) of this config"
        )
    n = len(cases)
    a, b = cfg.push.impulse_Ns
    plan = plan_search(
        n, (a, b), cfg.resolution_Ns, cfg.batch_size, cfg.search, points, cfg.rounds or None
    )
    bs = plan.batch
    first, design_of = prefix_designs(cases)
    pb = min(len(first), bs) if runner.prefix_steps else 0  # rows per prefix call
    counts = {"rollouts": 0, "calls": 0, "prefix_calls": 0, "prefix_seconds": 0.0}
    round_ends: list[float] = []
    shared: list = []  # [RolloutState of every design], once the first round asks for it

    def padded(x: np.ndarray, size: int = bs) -> np.ndarray:
        return np.r_[x, np.repeat(x[-1:], size - len(x))]  # one compiled shape: repeat the last

    def prefix_states():
        """The state of every design before its push (``Runner.prefix``; row ``j``: design
        ``j``, then padding), in calls of ``pb`` rows."""
        if not shared:
            parts = []
            for s in range(0, len(first), pb):
                rows = padded(first[s : s + pb], pb)
                # Any impulse and direction: the force before the window is exactly 0.
                p = _params_batch(sim, cfg, [cases[i] for i in rows], np.full(pb, a))
                # Whole calls, padding rows included: trimming each leaf eagerly would
                # compile one small program per leaf inside the timed search.
                tp = time.perf_counter()
                # waiting here costs nothing: the continuation needs the states next
                parts.append(jax.block_until_ready(runner.prefix(p)))
                counts["prefix_seconds"] += time.perf_counter() - tp
                counts["prefix_calls"] += 1
            shared.append(parts[0] if len(parts) == 1 else _concat_rows(parts))
        return shared[0]

    def recovered(case_idx: np.ndarray, impulses: np.ndarray) -> np.ndarray:
        """Whether case ``case_idx[i]`` recovers at ``impulses[i]`` N s, in calls of ``bs``."""
        out = np.zeros(len(case_idx), bool)
        for s in range(0, len(case_idx), bs):
            sl = slice(s, min(s + bs, len(case_idx)))
            ci, imp = case_idx[sl], impulses[sl]
            ci_p, imp_p = padded(ci), padded(imp)
            p = _params_batch(sim, cfg, [cases[i] for i in ci_p], imp_p)
            if runner.prefix_steps:
                states = _take_rows(prefix_states(), jnp.asarray(design_of[ci_p]))
                res = runner.run_from(p, states)
            else:
                res = run(p)
            out[sl] = np.asarray(res.metrics.recovered)[: len(ci)]
            counts["calls"] += 1
        counts["rollouts"] += len(case_idx)
        return out

    log(
        f"{support}, CAM {'on' if cam else 'off'}: {n} cases, {plan.method}, "
        f"{plan.points} impulses per case and round, {plan.rounds} rounds of batch {bs}"
        + (
            f", the first {runner.prefix_steps} ticks once for each of {len(first)} designs"
            if runner.prefix_steps
            else ""
        )
    )
    t0 = time.perf_counter()
    every = np.arange(n)

    def progress(r: int) -> None:
        round_ends.append(time.perf_counter() - t0)
        outdir.check_interrupted()  # a signal whose exception a callback lost: stop here
        rate = counts["rollouts"] / round_ends[-1]
        log(f"  round {r}/{plan.rounds}: {counts['rollouts']} rollouts, {rate:.1f} rollouts/s")

    lo, hi = np.full(n, float(a)), np.full(n, float(b))
    if plan.method == "bisection":
        ok_min = recovered(every, lo)
        progress(1)
        ok_max = recovered(every, hi)
        progress(2)
        active = ok_min & ~ok_max
        for r in range(3, plan.rounds + 1):
            act = np.flatnonzero(active)
            if len(act):
                mid = interior_points(lo[act], hi[act], 1)
                ok = recovered(act, mid[:, 0])[:, None]
                lo[act], hi[act] = first_failure_bracket(mid, ok, lo[act], hi[act])
            progress(r)
    else:
        m = plan.points
        grid = np.linspace(a, b, m)  # the range ends exactly
        ok = recovered(np.repeat(every, m), np.tile(grid, n)).reshape(n, m)
        ok_min, ok_max = ok[:, 0], ok[:, -1]
        active = ok_min & ~ok_max
        act = np.flatnonzero(active)
        pts = np.broadcast_to(grid, (len(act), m))
        lo[act], hi[act] = first_failure_bracket(pts[:, 1:-1], ok[act, 1:-1], pts[:, 0], pts[:, -1])
        progress(1)
        for r in range(2, plan.rounds + 1):
            if len(act):
                pts = interior_points(lo[act], hi[act], m)
                ok = recovered(np.repeat(act, m), pts.ravel()).reshape(len(act), m)
                lo[act], hi[act] = first_failure_bracket(pts, ok, lo[act], hi[act])
            progress(r)
    wide = active & (hi - lo > cfg.resolution_Ns * (1 + _WIDTH_RTOL))
    if wide.any():  # the plan's round count is wrong: a bug, not a property of the cases
        raise RuntimeError(f"brackets wider than resolution_Ns after the search: cases {wide}")
    return SearchResult(
        lo=lo,
        hi=hi,
        ok_min=ok_min,
        ok_max=ok_max,
        plan=plan,
        rollouts=counts["rollouts"],
        calls=counts["calls"],
        seconds=time.perf_counter() - t0,
        prefix_steps=runner.prefix_steps,
        prefix_calls=counts["prefix_calls"],
        prefix_batch=pb,
        round_seconds=tuple(float(e) for e in np.diff(round_ends, prepend=0.0)),
        prefix_seconds=counts["prefix_seconds"],
    )


def search(
    cfg: RegionConfig, support: str, cam: bool, cases, log=print
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``search_cases`` for one (support, cam) pair over ``cases`` = [(alpha3, beta3,
    direction)].

    Returns ``(lo, hi, ok_min, ok_max)`` per case: the final bracket (N s) and whether the
    range ends recovered.
    """
    res = search_cases(cfg, support, cam, cases, log)
    return res.lo, res.hi, res.ok_min, res.ok_max


def case_rows(
    support: str, cam: bool, cases, res: SearchResult, resolution: float
) -> list[dict[str, Any]]:
    """The boundary table's rows of one searched (support, CAM) pair (one per case)."""
    rows = []
    for k, (alpha, beta, direction) in enumerate(cases):
        ok_min, ok_max = bool(res.ok_min[k]), bool(res.ok_max[k])
        status = "ok" if ok_min and not ok_max else ("below_range" if not ok_min else "above_range")
        rows.append(
            {
                "support": support,
                "cam_enabled": cam,
                "direction_deg": direction,
                "alpha_x": alpha[0],
                "alpha_y": alpha[1],
                "alpha_z": alpha[2],
                "beta_x": beta[0],
                "beta_y": beta[1],
                "beta_z": beta[2],
                "max_impulse_Ns": float(res.lo[k]) if ok_min else float("nan"),
                "upper_bracket_Ns": float(res.hi[k]),
                "resolution_Ns": resolution,
                "status": status,
            }
        )
    return rows


def run_region(cfg: RegionConfig, log=print) -> pd.DataFrame:
    """Every (support, CAM) pair of the grid; one row per case."""
    c = cfg.controller
    cases = list(itertools.product(c.alpha, c.beta, cfg.push.direction_deg))
    rows = []
    for support, cam in itertools.product(cfg.support, c.cam_enabled):
        # The storage bound acts on the hip strategy only: CAM off is searched once, unbounded.
        for lm in c.l_max if cam else ((0.0, 0.0, 0.0),):
            one = dataclasses.replace(cfg, controller=dataclasses.replace(c, l_max=(lm,)))
            res = search_cases(one, support, cam, cases, log)
            new = case_rows(support, cam, cases, res, cfg.resolution_Ns)
            for row in new:  # 0: no bound (the paper's generator)
                row.update({f"l_max_{a}": float(v) for a, v in zip("xyz", lm, strict=True)})
            rows += new
    df = pd.DataFrame(rows)
    for k in ("kp", "ql", "qp", "ka", "mu"):  # the design's scalars, same on every row
        df[k] = float(getattr(c, k))
    return df


def _setting_keys(df: pd.DataFrame) -> list[str]:
    keys = ["support", "cam_enabled", "alpha_y", "beta_y"]
    if "l_max_y" in df and df.l_max_y.nunique() > 1:
        keys.append("l_max_y")
    return keys


def _setting_label(key: tuple) -> str:
    label = f"{key[0]}, CAM {'on' if key[1] else 'off'}, a_y {key[2]:g}, b_y {key[3]:g}"
    if len(key) > 4 and key[1]:
        label += f", l_max,y {key[4]:g}" if key[4] > 0 else ", no l_max"
    return label


def plot_region(df: pd.DataFrame, path: str, title: str) -> None:
    """Polar plot of the max recoverable impulse vs push direction, one line per setting; with
    fewer than three directions (no curve to draw) a bar per setting and direction instead."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = _setting_keys(df)
    groups = list(df.groupby(keys))
    dirs = np.sort(df.direction_deg.unique())
    if len(dirs) < 3:
        n = len(groups)
        fig, ax = plt.subplots(figsize=(7.0, 1.2 + 0.32 * n * len(dirs)))
        h = 0.8 / len(dirs)
        for j, d in enumerate(dirs):
            vals = [g.loc[g.direction_deg == d, "max_impulse_Ns"].max() for _, g in groups]
            y = np.arange(n) + (j - (len(dirs) - 1) / 2) * h
            bars = ax.barh(y, vals, h, label=f"push direction {d:g} deg")
            ax.bar_label(bars, fmt="%.1f", fontsize=7, padding=2)
        ax.set_yticks(np.arange(n), [_setting_label(k) for k, _ in groups], fontsize=7)
        ax.invert_yaxis()  # the first setting on top
        ax.set_xlim(0, 1.15 * np.nanmax(df.max_impulse_Ns.to_numpy()))  # room for the labels
        ax.set_xlabel("max recoverable impulse (N s)")
        ax.set_title(f"{title}\nmax recoverable impulse per setting", fontsize=10, pad=20)
        # above the bars, under the title: nothing of the data is hidden
        kw = dict(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(dirs), frameon=False)
        ax.legend(fontsize=7, **kw)
    else:
        fig = plt.figure(figsize=(6.5, 6.5))
        ax = fig.add_subplot(projection="polar")
        for key, g in groups:
            g = g.sort_values("direction_deg")
            th = np.deg2rad(g.direction_deg.to_numpy())
            r = g.max_impulse_Ns.to_numpy()
            # (a setting may have fewer directions than the map: check the count first)
            if len(th) > 2 and np.isclose(
                (th[-1] - th[0]) % (2 * np.pi), 2 * np.pi - (th[1] - th[0])
            ):
                th, r = np.r_[th, th[0]], np.r_[r, r[0]]  # close a full circle
            ax.plot(th, r, marker="o", ms=3, label=_setting_label(key))
        ax.set_theta_zero_location("N")  # 0 deg (push from behind, +x) at the top
        ax.set_title(f"{title}\nmax recoverable impulse (N s) vs push direction (deg)", fontsize=10)
        ax.legend(loc="lower left", bbox_to_anchor=(-0.15, -0.18), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def write_region(out: Path, cfg: RegionConfig, df: pd.DataFrame, meta: dict) -> None:
    """``boundary.parquet`` (``meta["provenance"]`` in its file metadata), ``region.png`` and
    ``meta.json`` (strict JSON) into ``out``, atomically each."""
    from cam_push.studies import files as _files

    out.mkdir(parents=True, exist_ok=True)
    _files.write_parquet(out / "boundary.parquet", df, provenance=meta.get("provenance"))
    _files.atomic_write(out / "region.png", lambda p: plot_region(df, p, cfg.name))
    _files.write_json(out / "meta.json", meta)


def log_stderr(msg: str) -> None:
    print(f"cam-push region: {msg}", file=sys.stderr, flush=True)
