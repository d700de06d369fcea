"""The sweep config schema and its expansion into rollouts (``cam-push sweep``, ``sweep``).

A sweep config names thousands of closed-loop rollouts over a grid and/or random samples of
push, controller and model parameters; ``load_sweep_config`` validates it, ``expand`` lists its
rollouts, a row each, and ``config_hash`` identifies what determines their results.

Config (extends the ``simulate`` schema, ``cam_push.studies.config``)::

    name: paper_ds
    support: double               # double | single_right, or a list of them (grid axis)
    horizon_s: 3.0                # s per rollout
    batch_size: 4096              # rollouts per compiled chunk
    samples: 0                    # draws of the random leaves (0: no random leaves allowed)
    seed: 0                       # of the random draws
    push:                         # start_s, impulse_Ns, direction_deg, duration_s, height_offset_m
      impulse_Ns: {min: 0, max: 60, num: 61}
      direction_deg: [0, 90, 180, 270]
    controller:                   # cam_enabled, alpha, beta, l_max (per axis), kp, ql, qp, ka,
                                  # mu
      cam_enabled: [false, true]
      alpha: {x: 0.9, y: [0.8, 0.9], z: 0.9}
    model:                        # mass_scale, friction, push_height_offset_m (robustness)
      mass_scale: {normal: [1.0, 0.05]}

Every numeric leaf under ``push``, ``controller`` and ``model`` is one of

* a number: fixed;
* a list of numbers: a grid axis;
* ``{min: a, max: b, num: n}``: a grid axis of ``n`` evenly spaced values (``numpy.linspace``);
* ``{uniform: [lo, hi]}`` or ``{normal: [mean, sd]}``: a random leaf, drawn ``samples`` times.
  Normal draws outside the field's allowed range are redrawn (a truncated normal).

``alpha``, ``beta`` and ``l_max`` (the CAM storage bound, N m s, not in the paper; 0 = none,
docs/cam.md) take these forms for all three axes at once, or a mapping
``{x: .., y: .., z: ..}`` of them (one axis each). ``cam_enabled`` and ``support`` are a value
or a list. The rollouts are the Cartesian product of the grid axes with the ``samples`` draws
(each draw sets all random leaves at once). Unknown keys, values out of range and wrong types
are one-line errors naming the field (``cam_push.studies.config.ConfigError``).

The gain keys ``kp``, ``ql``, ``qp``, ``ka`` scale the diagonal matrices K_p, Q_l, Q_p, K_a of
the motion optimization (eqs. 13-17) relative to their hand-tuned defaults
(``motion_opt.default_params``); ``mu`` is the friction coefficient assumed by the wrench QP.
The ``model`` keys change the simulated robot only (the controller keeps the nominal model):
``mass_scale`` scales every body's mass and inertia, ``friction`` is the sole-floor friction
coefficient (nominal 1), ``push_height_offset_m`` adds to ``push.height_offset_m``.

The expansion's columns (``PARAM_COLUMNS``, in this order, after ``case``, the row of the
expansion): ``support``, ``cam_enabled``, ``impulse_Ns``, ``direction_deg``, ``duration_s``,
``start_s``, ``height_offset_m``, ``alpha_x`` .. ``beta_z``, ``kp``, ``ql``, ``qp``, ``ka``,
``mu``, ``l_max_x`` .. ``l_max_z``, ``mass_scale``, ``friction``, ``push_height_offset_m``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from cam_push.studies import config as cfgmod
from cam_push.studies.config import (
    AXES,
    GAIN_SCALE,
    Boolean,
    Choice,
    ConfigError,
    Integer,
    Number,
    Spec,
    Text,
    option,
    parse_section,
    section,
)

__all__ = [
    "PARAM_COLUMNS",
    "AxisLeaf",
    "Fixed",
    "Grid",
    "Leaf",
    "RandomLeaf",
    "SweepConfig",
    "SweepController",
    "SweepModel",
    "SweepPush",
    "config_hash",
    "expand",
    "load_sweep_config",
    "resolved",
]


# --------------------------------------------------------------------------------------------
# Leaves: fixed values, grid axes, random draws


class Fixed(NamedTuple):
    value: Any


class Grid(NamedTuple):
    values: tuple


class RandomLeaf(NamedTuple):
    dist: str  # "uniform" | "normal"
    a: float  # lo or mean
    b: float  # hi or standard deviation


@dataclasses.dataclass(frozen=True)
class Leaf(Spec):
    """A sweepable value of ``inner``: fixed, a list (grid), ``{min, max, num}`` (linspace) or, for
    numbers, ``{uniform: [lo, hi]}`` / ``{normal: [mean, sd]}`` (random)."""

    inner: Spec = dataclasses.field(default_factory=Number)

    @property
    def numeric(self) -> bool:
        return isinstance(self.inner, Number) and not isinstance(self.inner, Integer)

    def describe(self) -> str:
        forms = f"{self.inner.describe()}, or a non-empty list of them"
        if self.numeric:
            forms += ", or {min: .., max: .., num: ..}, {uniform: [lo, hi]}, {normal: [mean, sd]}"
        return forms

    def parse(self, value: Any, path: str, default: Any) -> Fixed | Grid | RandomLeaf:
        if isinstance(value, list):
            if not value:
                raise self.fail(path, value, "an empty list")
            return Grid(
                tuple(self.inner.parse(v, f"{path}[{i}]", None) for i, v in enumerate(value))
            )
        if isinstance(value, Mapping) and self.numeric:
            return self._parse_mapping(value, path)
        return Fixed(self.inner.parse(value, path, default))

    def _parse_mapping(self, value: Mapping, path: str) -> Grid | RandomLeaf:
        keys = set(value)
        if keys <= {"min", "max", "num"} and keys:
            for k in ("min", "max", "num"):
                if k not in value:
                    raise ConfigError(f"{path}.{k}", "missing (a range needs min, max and num)")
            lo = self.inner.parse(value["min"], f"{path}.min", None)
            hi = self.inner.parse(value["max"], f"{path}.max", None)
            num = Integer(lo=1, hi=100_000).parse(value["num"], f"{path}.num", None)
            if hi < lo:
                raise ConfigError(path, f"must have min <= max, got min {lo:g}, max {hi:g}")
            return Grid(tuple(float(v) for v in np.linspace(lo, hi, num)))
        if len(keys) == 1 and keys <= {"uniform", "normal"}:
            (dist,) = keys
            pair = value[dist]
            sub = f"{path}.{dist}"
            if not (isinstance(pair, list) and len(pair) == 2):
                raise ConfigError(sub, f"must be a list of two numbers [a, b], got {pair!r}")
            if dist == "uniform":
                lo = self.inner.parse(pair[0], f"{sub}[0]", None)
                hi = self.inner.parse(pair[1], f"{sub}[1]", None)
                if not lo < hi:
                    raise ConfigError(sub, f"must have lo < hi, got [{lo:g}, {hi:g}]")
                return RandomLeaf("uniform", lo, hi)
            mean = self.inner.parse(pair[0], f"{sub}[0]", None)
            sd = Number(lo=0.0, lo_open=True).parse(pair[1], f"{sub}[1]", None)
            return RandomLeaf("normal", mean, sd)
        allowed = "min, max, num | uniform | normal"
        raise ConfigError(path, f"unknown form {sorted(keys)} (allowed keys: {allowed})")


@dataclasses.dataclass(frozen=True)
class AxisLeaf(Spec):
    """A per-axis (x, y, z) sweepable value: one ``Leaf`` form for all three axes at once, or a
    mapping ``{x: .., y: .., z: ..}`` of them (missing axes keep the default)."""

    inner: Number = dataclasses.field(default_factory=Number)

    def describe(self) -> str:
        return f"{Leaf(self.inner).describe()}; or a mapping {{x: .., y: .., z: ..}} of such"

    def parse(self, value: Any, path: str, default: Any) -> dict:
        leaf = Leaf(self.inner)
        if isinstance(value, Mapping) and set(value) and set(value) <= set(AXES):
            return {
                a: (leaf.parse(value[a], f"{path}.{a}", None) if a in value else Fixed(d))
                for a, d in zip(AXES, default, strict=True)
            }
        forms = {"min", "max", "num", "uniform", "normal"}
        if isinstance(value, Mapping) and not set(value) <= forms:
            bad = sorted(str(k) for k in set(value) - set(AXES) - forms)[0]
            raise ConfigError(
                f"{path}.{bad}",
                "unknown key (allowed: x, y, z per axis; or min, max, num | uniform | normal)",
            )
        return {"all": leaf.parse(value, path, None)}


def _leaf(default, spec: Spec, doc: str = ""):
    return option(Fixed(default), Leaf(spec), doc)


@dataclasses.dataclass(frozen=True)
class SweepPush:
    start_s: Fixed | Grid | RandomLeaf = _leaf(1.0, Number(lo=0.0), "s")
    impulse_Ns: Fixed | Grid | RandomLeaf = _leaf(18.0, Number(lo=0.0), "N s")
    direction_deg: Fixed | Grid | RandomLeaf = _leaf(0.0, Number(), "deg")
    duration_s: Fixed | Grid | RandomLeaf = _leaf(0.1, Number(lo=0.0, lo_open=True), "s")
    height_offset_m: Fixed | Grid | RandomLeaf = _leaf(0.0, Number(lo=-0.3, hi=0.3), "m")


_PER_AXIS = ("alpha", "beta", "l_max")  # the controller's per-axis (x, y, z) leaves
_ALPHA = Number(lo=0.0, hi=1.0)
_BETA = Number(lo=0.0, hi=1.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class SweepController:
    cam_enabled: Fixed | Grid = _leaf(False, Boolean(), "CAM hip strategy on/off")
    alpha: dict = option((0.9, 0.9, 0.9), AxisLeaf(_ALPHA), "eq. (23), per axis")
    beta: dict = option((0.4, 0.4, 0.4), AxisLeaf(_BETA), "eq. (27), per axis")
    kp: Fixed | Grid | RandomLeaf = _leaf(1.0, GAIN_SCALE, "scaling of K_p (eq. 16)")
    ql: Fixed | Grid | RandomLeaf = _leaf(1.0, GAIN_SCALE, "scaling of Q_l (eq. 13)")
    qp: Fixed | Grid | RandomLeaf = _leaf(1.0, GAIN_SCALE, "scaling of Q_p (eq. 13)")
    ka: Fixed | Grid | RandomLeaf = _leaf(1.0, GAIN_SCALE, "scaling of K_a (eq. 17)")
    mu: Fixed | Grid | RandomLeaf = _leaf(0.5, Number(lo=0.0, hi=2.0, lo_open=True), "friction")
    l_max: dict = option(
        (0.0, 0.0, 0.0), AxisLeaf(cfgmod.STORAGE_BOUND.inner), cfgmod.STORAGE_BOUND_DOC
    )

    def __post_init__(self):
        # Defaults of the per-axis fields are plain tuples; normalise them to the parsed form.
        for name in _PER_AXIS:
            v = getattr(self, name)
            if isinstance(v, tuple):
                object.__setattr__(self, name, {a: Fixed(x) for a, x in zip(AXES, v, strict=True)})


@dataclasses.dataclass(frozen=True)
class SweepModel:
    mass_scale: Fixed | Grid | RandomLeaf = _leaf(1.0, Number(lo=0.5, hi=2.0), "mass x this")
    friction: Fixed | Grid | RandomLeaf = _leaf(1.0, Number(lo=0.0, hi=2.0, lo_open=True), "")
    push_height_offset_m: Fixed | Grid | RandomLeaf = _leaf(0.0, Number(lo=-0.3, hi=0.3), "m")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A validated sweep (see the module docstring for the schema)."""

    name: str = option("sweep", Text(), "run name")
    support: Fixed | Grid = _leaf("double", Choice(("double", "single_right")), "support")
    horizon_s: float = option(3.0, Number(lo=0.0, lo_open=True), "s per rollout")
    joint_rate_fraction: float = option(1.0, cfgmod.JOINT_SHARE, cfgmod.JOINT_RATE_FRACTION_DOC)
    joint_range_fraction: float = option(1.0, cfgmod.JOINT_SHARE, cfgmod.JOINT_RANGE_FRACTION_DOC)
    batch_size: int = option(256, Integer(lo=1, hi=1_000_000), "rollouts per chunk")
    samples: int = option(0, Integer(lo=0, hi=10_000_000), "draws of the random leaves")
    push: SweepPush = dataclasses.field(
        default_factory=SweepPush, metadata=section(SweepPush, "the push")
    )
    controller: SweepController = dataclasses.field(
        default_factory=SweepController, metadata=section(SweepController, "controller")
    )
    model: SweepModel = dataclasses.field(
        default_factory=SweepModel, metadata=section(SweepModel, "model uncertainty")
    )
    seed: int = option(0, Integer(lo=0), "random seed of the draws")

    def __post_init__(self):
        leaves = dict(_leaves(self))
        random = [k for k, v in leaves.items() if isinstance(v, RandomLeaf)]
        if random and self.samples == 0:
            raise ConfigError("samples", f"must be >= 1 when a leaf is random ({random[0]}), got 0")
        if not random and self.samples > 0:
            raise ConfigError("samples", "must be 0 when no leaf is random ({uniform:}/{normal:})")
        starts, durations = _values(leaves["push.start_s"]), _values(leaves["push.duration_s"])
        cfgmod.check_push_ends(max(starts), max(durations), self.horizon_s, "push.start_s")
        n = self.n_rollouts
        if n > 50_000_000:
            raise ConfigError("", f"the sweep expands to {n} rollouts (at most 50,000,000)")

    @property
    def n_rollouts(self) -> int:
        grid = math.prod(len(v.values) for _, v in _leaves(self) if isinstance(v, Grid))
        return grid * max(1, self.samples)


def _values(leaf) -> list:
    """Every value a leaf can take (the range ends for random leaves)."""
    if isinstance(leaf, Fixed):
        return [leaf.value]
    if isinstance(leaf, Grid):
        return list(leaf.values)
    if leaf.dist == "uniform":
        return [leaf.a, leaf.b]
    return [leaf.a]  # normal: bounded by the field's range when drawn


# Columns of the expansion, in table order, and the config leaf each comes from.
_COLUMN_LEAVES = (
    ("support", "support"),
    ("cam_enabled", "controller.cam_enabled"),
    ("impulse_Ns", "push.impulse_Ns"),
    ("direction_deg", "push.direction_deg"),
    ("duration_s", "push.duration_s"),
    ("start_s", "push.start_s"),
    ("height_offset_m", "push.height_offset_m"),
    *((f"alpha_{a}", f"controller.alpha.{a}") for a in AXES),
    *((f"beta_{a}", f"controller.beta.{a}") for a in AXES),
    ("kp", "controller.kp"),
    ("ql", "controller.ql"),
    ("qp", "controller.qp"),
    ("ka", "controller.ka"),
    ("mu", "controller.mu"),
    *((f"l_max_{a}", f"controller.l_max.{a}") for a in AXES),
    ("mass_scale", "model.mass_scale"),
    ("friction", "model.friction"),
    ("push_height_offset_m", "model.push_height_offset_m"),
)
PARAM_COLUMNS = tuple(c for c, _ in _COLUMN_LEAVES)


def _leaves(cfg: SweepConfig):
    """``(dotted name, leaf)`` for every sweepable leaf; a joint per-axis leaf is named
    ``controller.alpha`` (one axis of the grid for all three components)."""
    yield "support", cfg.support
    for sec in ("push", "controller", "model"):
        obj = getattr(cfg, sec)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, dict):
                if "all" in v:
                    yield f"{sec}.{f.name}", v["all"]
                else:
                    for a in AXES:
                        yield f"{sec}.{f.name}.{a}", v[a]
            else:
                yield f"{sec}.{f.name}", v


def _field_spec(cfg_cls, dotted: str) -> Number:
    """The ``Number`` spec that bounds a leaf (for redrawing truncated normals)."""
    sec, name = dotted.split(".")[:2]
    cls = {"push": SweepPush, "controller": SweepController, "model": SweepModel}[sec]
    spec = {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)}[name]
    return spec.inner


def _draw(leaf: RandomLeaf, spec: Number, n: int, rng: np.random.Generator, name: str):
    if leaf.dist == "uniform":
        return rng.uniform(leaf.a, leaf.b, n)
    out = rng.normal(leaf.a, leaf.b, n)
    for _ in range(100):  # truncated normal: redraw what falls outside the field's range
        bad = ~np.array([spec._in_range(float(x)) for x in out])
        if not bad.any():
            return out
        out[bad] = rng.normal(leaf.a, leaf.b, int(bad.sum()))
    raise ConfigError(name, f"normal [{leaf.a:g}, {leaf.b:g}] mostly falls outside the range")


def expand(cfg: SweepConfig) -> pd.DataFrame:
    """The rollouts of a sweep, a row each (``PARAM_COLUMNS`` + ``case``), in a fixed order:
    the grid's Cartesian product (first leaf slowest) times the random draws."""
    leaves = dict(_leaves(cfg))
    grid_names = [k for k, v in leaves.items() if isinstance(v, Grid)]
    grid = list(itertools.product(*(leaves[k].values for k in grid_names))) or [()]
    n_s = max(1, cfg.samples)
    rng = np.random.default_rng(cfg.seed)
    draws = {
        k: _draw(v, _field_spec(SweepConfig, k), n_s, rng, k)
        for k, v in leaves.items()
        if isinstance(v, RandomLeaf)
    }
    n = len(grid) * n_s
    cols: dict[str, np.ndarray] = {}
    for k, v in leaves.items():
        if isinstance(v, Fixed):
            cols[k] = np.full(n, v.value, dtype=object if isinstance(v.value, str) else None)
        elif isinstance(v, Grid):
            j = grid_names.index(k)
            cols[k] = np.repeat(np.array([g[j] for g in grid]), n_s)
        else:
            cols[k] = np.tile(draws[k], len(grid))
    # A joint per-axis leaf sets all three components.
    for sec in _PER_AXIS:
        key = f"controller.{sec}"
        if key in cols:
            v = cols.pop(key)
            for a in AXES:
                cols[f"{key}.{a}"] = v
    df = pd.DataFrame({col: cols[leaf] for col, leaf in _COLUMN_LEAVES})
    df["cam_enabled"] = df["cam_enabled"].astype(bool)
    df["support"] = df["support"].astype(str)
    df.insert(0, "case", np.arange(n, dtype=np.int64))
    return df


# --------------------------------------------------------------------------------------------
# Validation and resolution


def load_sweep_config(source) -> SweepConfig:
    """Validated sweep config from a YAML path or a mapping (raises ``ConfigError``)."""
    data = cfgmod.read_mapping(source)
    cfg = parse_section(SweepConfig, data)
    c = cfg.controller
    cfgmod.warn_cam_only(data.get("controller"), c, _values(c.cam_enabled), same=_same_leaf)
    return cfg


def _same_leaf(a, b) -> bool:
    """Whether two parsed leaves take the same values (a joint per-axis leaf ``{"all": ..}``
    equals the per-axis mapping that repeats it)."""

    def axes(v):
        return {x: v["all"] for x in AXES} if isinstance(v, dict) and "all" in v else v

    return axes(a) == axes(b)


def _plain(leaf):
    if isinstance(leaf, Fixed):
        return leaf.value
    if isinstance(leaf, Grid):
        return list(leaf.values)
    if isinstance(leaf, RandomLeaf):
        return {leaf.dist: [leaf.a, leaf.b]}
    if isinstance(leaf, dict):
        return _plain(leaf["all"]) if "all" in leaf else {a: _plain(leaf[a]) for a in AXES}
    return leaf


def resolved(cfg: SweepConfig) -> dict:
    """The config with every default filled in, as JSON data (grids written out as lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {g.name: _plain(getattr(v, g.name)) for g in dataclasses.fields(v)}
        else:
            out[f.name] = _plain(v)
    return out


def config_hash(cfg: SweepConfig) -> str:
    """Hash of what determines the results (everything but the name), and the precision."""
    data = resolved(cfg)
    data.pop("name")
    data["precision"] = _precision()
    blob = json.dumps(data, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _precision() -> str:
    import jax

    return "float64" if jax.config.jax_enable_x64 else "float32"
