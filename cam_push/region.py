"""Stability regions: the largest recoverable impulse per push direction and parameter set.

``cam-push region CONFIG.yaml --out DIR``. The config extends ``simulate``'s: ``push.direction_deg``
is a number or a list, ``push.impulse_Ns`` a search range ``{min: .., max: ..}``, and ``support``,
``controller.cam_enabled``, ``controller.alpha``, ``controller.beta`` may be lists (a grid).

Search: a batched bisection. Every case (support x CAM x alpha x beta x direction) keeps a
bracket ``[lo, hi]`` (recovered at ``lo``, not at ``hi``); each round evaluates all midpoints in
one vmapped batch, until ``hi - lo <= resolution_Ns``. It assumes recovery is monotone in the
impulse, as it is for a balancer without stepping. ``max_impulse_Ns`` is the bracket's ``lo``:
an impulse that was simulated and recovered, within ``resolution_Ns`` of the boundary.
Cases whose ``min`` already falls get ``status = below_range`` (and NaN); cases that recover at
``max`` get ``above_range``.

Writes ``DIR/boundary.parquet``, ``DIR/region.png`` (polar plot) and ``DIR/meta.json``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cam_push import config as cfgmod
from cam_push import rollout
from cam_push.config import (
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

__all__ = ["RegionConfig", "load_region_config", "run_region", "search", "write_region"]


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


@dataclasses.dataclass(frozen=True)
class RegionConfig:
    name: str = option("region", Text(), "run name")
    support: tuple[str, ...] = option(
        ("double",), OneOrList(Choice(("double", "single_right"))), "grid axis"
    )
    horizon_s: float = option(3.0, Number(lo=0.0, lo_open=True), "s, simulated time per rollout")
    resolution_Ns: float = option(0.5, Number(lo=0.0, lo_open=True), "N s, bisection stop")
    batch_size: int = option(256, Integer(lo=1), "rollouts per compiled batch")
    push: RegionPush = dataclasses.field(
        default_factory=RegionPush, metadata=section(RegionPush, "the push")
    )
    controller: RegionController = dataclasses.field(
        default_factory=RegionController, metadata=section(RegionController, "controller")
    )
    seed: int = option(0, Integer(lo=0), "random seed")

    def __post_init__(self):
        if self.push.start_s + self.push.duration_s > self.horizon_s:
            raise ConfigError(
                "push.start_s",
                f"the push must end within horizon_s = {self.horizon_s:g} s, "
                f"got start {self.push.start_s:g} s + duration {self.push.duration_s:g} s",
            )


def load_region_config(source) -> RegionConfig:
    """Validated region config from a YAML path or a mapping (raises ``ConfigError``)."""
    if isinstance(source, Mapping):
        return parse_section(RegionConfig, source)
    data = cfgmod._read_yaml(source)
    if not isinstance(data, Mapping):
        raise ConfigError("", f"{source}: top level must be a mapping")
    return parse_section(RegionConfig, data)


def _params_batch(sim: rollout.Simulator, cfg: RegionConfig, cases, impulses):
    """RolloutParams for ``cases`` (alpha, beta, direction) at ``impulses`` (batch axis 0)."""
    dt = sim.total_mass.dtype
    n = len(cases)
    base = rollout.default_params(sim)
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), base)
    alpha = jnp.asarray([c[0] for c in cases], dt)
    beta = jnp.asarray([c[1] for c in cases], dt)
    direction = jnp.asarray([c[2] for c in cases], dt)
    push = p.push._replace(
        impulse_Ns=jnp.asarray(impulses, dt),
        direction_deg=direction,
        duration_s=jnp.full(n, cfg.push.duration_s, dt),
        start_s=jnp.full(n, cfg.push.start_s, dt),
        height_offset_m=jnp.full(n, cfg.push.height_offset_m, dt),
    )
    bal = p.balancer._replace(mu=jnp.full(n, cfg.controller.mu, dt))
    return p._replace(push=push, balancer=bal, cam=p.cam._replace(alpha=alpha, beta=beta))


def search(
    cfg: RegionConfig, support: str, cam: bool, cases, log=print
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bisection for one (support, cam) pair over ``cases`` = [(alpha3, beta3, direction)].

    Returns ``(lo, hi, ok_min, ok_max)`` per case: the final bracket and whether the range ends
    recovered.
    """
    sim = rollout.make_simulator(
        rollout.RolloutConfig(support=support, horizon_s=cfg.horizon_s, cam_enabled=cam)
    )
    run = rollout.batched(sim)
    n, bs = len(cases), min(cfg.batch_size, len(cases))

    def recovered(impulses) -> np.ndarray:
        out = np.zeros(n, bool)
        for s in range(0, n, bs):
            idx = list(range(s, min(s + bs, n)))
            pad = bs - len(idx)
            idx_p = idx + [idx[-1]] * pad  # one compiled shape: pad with a repeat
            p = _params_batch(sim, cfg, [cases[i] for i in idx_p], impulses[idx_p])
            rec = np.asarray(run(p).metrics.recovered)
            out[idx] = rec[: len(idx)]
        return out

    lo_v, hi_v = cfg.push.impulse_Ns
    lo = np.full(n, lo_v)
    hi = np.full(n, hi_v)
    t0 = time.perf_counter()
    ok_min = recovered(lo)
    ok_max = recovered(hi)
    rounds = max(0, math.ceil(math.log2((hi_v - lo_v) / cfg.resolution_Ns)))
    log(f"{support}, CAM {'on' if cam else 'off'}: {n} cases, {rounds} bisection rounds")
    active = ok_min & ~ok_max
    for r in range(rounds):
        mid = 0.5 * (lo + hi)
        ok = recovered(mid)
        lo = np.where(active & ok, mid, lo)
        hi = np.where(active & ~ok, mid, hi)
        done = (r + 1) * n + 2 * n
        rate = done / (time.perf_counter() - t0)
        log(f"  round {r + 1}/{rounds}: {done} rollouts, {rate:.1f} rollouts/s")
    return lo, hi, ok_min, ok_max


def run_region(cfg: RegionConfig, log=print) -> pd.DataFrame:
    """Every (support, CAM) pair of the grid; one row per case."""
    c = cfg.controller
    cases = list(itertools.product(c.alpha, c.beta, cfg.push.direction_deg))
    rows = []
    for support, cam in itertools.product(cfg.support, c.cam_enabled):
        lo, hi, ok_min, ok_max = search(cfg, support, cam, cases, log)
        for k, (alpha, beta, direction) in enumerate(cases):
            status = (
                "ok"
                if ok_min[k] and not ok_max[k]
                else ("below_range" if not ok_min[k] else "above_range")
            )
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
                    "max_impulse_Ns": float(lo[k]) if ok_min[k] else float("nan"),
                    "upper_bracket_Ns": float(hi[k]),
                    "resolution_Ns": cfg.resolution_Ns,
                    "status": status,
                }
            )
    return pd.DataFrame(rows)


def plot_region(df: pd.DataFrame, path: str, title: str) -> None:
    """Polar plot of the max recoverable impulse vs push direction, one line per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.5, 6.5))
    ax = fig.add_subplot(projection="polar")
    keys = ["support", "cam_enabled", "alpha_y", "beta_y"]
    for key, g in df.groupby(keys):
        g = g.sort_values("direction_deg")
        th = np.deg2rad(g.direction_deg.to_numpy())
        r = g.max_impulse_Ns.to_numpy()
        if len(th) > 2 and np.isclose((th[-1] - th[0]) % (2 * np.pi), 2 * np.pi - (th[1] - th[0])):
            th, r = np.r_[th, th[0]], np.r_[r, r[0]]  # close a full circle
        label = f"{key[0]}, CAM {'on' if key[1] else 'off'}, a_y {key[2]:g}, b_y {key[3]:g}"
        ax.plot(th, r, marker="o", ms=3, label=label)
    ax.set_theta_zero_location("N")  # 0 deg (push from behind, +x) at the top
    ax.set_title(f"{title}\nmax recoverable impulse (N s) vs push direction (deg)", fontsize=10)
    ax.legend(loc="lower left", bbox_to_anchor=(-0.15, -0.18), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def write_region(out: Path, cfg: RegionConfig, df: pd.DataFrame, meta: dict) -> None:
    from cam_push.simulate import _atomic_write

    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "boundary.parquet", lambda p: df.to_parquet(p, index=False))
    _atomic_write(out / "region.png", lambda p: plot_region(df, p, cfg.name))
    _atomic_write(out / "meta.json", lambda p: Path(p).write_text(json.dumps(meta, indent=2)))


def log_stderr(msg: str) -> None:
    print(f"cam-push region: {msg}", file=sys.stderr, flush=True)
