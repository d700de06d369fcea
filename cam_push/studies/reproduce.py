"""Reproductions of the paper's figures: ``cam-push reproduce fig3|exp1|exp2 --out DIR``.

* ``fig3``: the simulated push of Sec. III-C (Fig. 3): 12 N s from behind (+x) at t = 1 s in
  double support. The paper does not give the push duration; we use 0.1 s (the package's
  default pulse, 188 N peak; 0.02-0.05 s give the same peak ankle torque). Seven closed-loop
  variants run in ONE vmapped batch:
  ``alpha_y`` in {0.7, 0.8, 0.9} (beta_y = 0.4), ``beta_y`` in {0.3, 0.4, 0.5} (alpha_y = 0.9)
  and ``Q_l`` scaled by {3, 1, 0.3} from ``motion_opt.default_params`` (alpha_y = 0.9,
  beta_y = 0.4), so ``Q_l,1 > Q_l,2 > Q_l,3`` as in Fig. 3d. The x and z axes keep the
  defaults (0.9, 0.4).
* ``exp1``: experiment #1 (Sec. IV-B, Fig. 5): double support, from behind at hip height, 65 N
  peak, 18 N s, i.e. a half-sine of T = pi I / (2 F_peak) = 0.435 s.
* ``exp2``: experiment #2 (Fig. 7, 8): single support on the right leg, from the front (180 deg),
  75 N peak, 22.5 N s (T = 0.471 s; the same formula, pi I / (2 F_peak)).

Each writes PNGs and a JSON summary (recovered, margin, phase sequence per axis, peak CAM) into
``DIR`` atomically; with ``--video`` exp1 and exp2 also write the run as ``<target>.mp4`` and a
strip of its key frames as ``<target>_frames.png`` (``cam_push.sim.video``). The functions that
build parameters, extract phase boundaries and plot are pure and take numpy inputs, so they can
be tested without a rollout.
"""

from __future__ import annotations

import dataclasses
import math
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cam_push._device import device_label
from cam_push.robot import toro
from cam_push.sim import push, rollout
from cam_push.studies import simulate

__all__ = [
    "EXP1",
    "EXP2",
    "FIG3",
    "FIG3_ALPHAS",
    "FIG3_BETAS",
    "FIG3_QL_SCALES",
    "TARGETS",
    "Experiment",
    "Variant",
    "dof_series",
    "exp_params",
    "fig3_params",
    "fig3_variants",
    "phase_boundaries",
    "phase_sequence",
    "plot_exp",
    "plot_exp_dof",
    "plot_fig3",
    "push_duration",
    "run",
    "summarize",
]

AXES = "xyz"


def push_duration(impulse_Ns: float, peak_N: float) -> float:
    """Half-sine duration with impulse I and peak F: ``T = pi I / (2 F)`` (s)."""
    return math.pi * impulse_Ns / (2.0 * peak_N)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One of the paper's pushes (Sec. III-C, IV-B)."""

    name: str
    support: str  # "double" | "single_right"
    impulse_Ns: float
    direction_deg: float  # 0 = from behind (+x), 180 = from the front
    duration_s: float
    start_s: float = 1.0
    horizon_s: float = 4.0
    axis: int = 1  # the sagittal pushes are compensated about y

    @property
    def peak_N(self) -> float:
        return math.pi * self.impulse_Ns / (2.0 * self.duration_s)


FIG3 = Experiment("fig3", "double", 12.0, 0.0, 0.1, horizon_s=4.0)
EXP1 = Experiment("exp1", "double", 18.0, 0.0, push_duration(18.0, 65.0), horizon_s=4.0)
EXP2 = Experiment("exp2", "single_right", 22.5, 180.0, push_duration(22.5, 75.0), horizon_s=4.5)
TARGETS = {"fig3": FIG3, "exp1": EXP1, "exp2": EXP2}

FIG3_ALPHAS = (0.7, 0.8, 0.9)  # Fig. 3b, beta_y = 0.4
FIG3_BETAS = (0.3, 0.4, 0.5)  # Fig. 3c, alpha_y = FIG3_ALPHA
FIG3_QL_SCALES = (3.0, 1.0, 0.3)  # Fig. 3d: Q_l,1 > Q_l,2 > Q_l,3 (factor on the default Q_l)
BASE_ALPHA, BASE_BETA = 0.9, 0.4  # the paper's experimental values (Sec. IV-A)
# alpha_y of Fig. 3a, c, d: the paper's experimental value (its Fig. 3b compares 0.7, 0.8, 0.9).
FIG3_ALPHA = BASE_ALPHA


@dataclasses.dataclass(frozen=True)
class Variant:
    alpha_y: float
    beta_y: float
    ql_scale: float

    @property
    def label(self) -> str:
        return f"alpha_y={self.alpha_y:g}, beta_y={self.beta_y:g}, Ql x{self.ql_scale:g}"


def fig3_variants() -> tuple[Variant, ...]:
    """The distinct settings of Fig. 3b-d (the shared base setting once, first)."""
    out = [Variant(FIG3_ALPHA, BASE_BETA, 1.0)]
    out += [Variant(a, BASE_BETA, 1.0) for a in FIG3_ALPHAS]
    out += [Variant(FIG3_ALPHA, b, 1.0) for b in FIG3_BETAS]
    out += [Variant(FIG3_ALPHA, BASE_BETA, s) for s in FIG3_QL_SCALES]
    seen: list[Variant] = []
    for v in out:
        if v not in seen:
            seen.append(v)
    return tuple(seen)


def _push_params(sim: rollout.Simulator, exp: Experiment) -> push.PushParams:
    dt = sim.total_mass.dtype
    return push.PushParams(
        impulse_Ns=jnp.asarray(exp.impulse_Ns, dt),
        direction_deg=jnp.asarray(exp.direction_deg, dt),
        duration_s=jnp.asarray(exp.duration_s, dt),
        start_s=jnp.asarray(exp.start_s, dt),
        height_offset_m=jnp.asarray(0.0, dt),
    )


def exp_params(sim: rollout.Simulator, exp: Experiment) -> rollout.RolloutParams:
    """Default gains, alpha = 0.9 and beta = 0.4 on every axis, the experiment's push."""
    return rollout.default_params(sim, _push_params(sim, exp))


def fig3_params(
    sim: rollout.Simulator, variants: tuple[Variant, ...], exp: Experiment = FIG3
) -> rollout.RolloutParams:
    """A batch (leading axis: variant) of rollout parameters for ``variants``."""
    base = exp_params(sim, exp)
    b = len(variants)
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), base)
    dt = sim.total_mass.dtype
    alpha = p.cam.alpha.at[:, exp.axis].set(jnp.asarray([v.alpha_y for v in variants], dt))
    beta = p.cam.beta.at[:, exp.axis].set(jnp.asarray([v.beta_y for v in variants], dt))
    ql = p.motion.ql * jnp.asarray([v.ql_scale for v in variants], dt)[:, None]
    return p._replace(cam=p.cam._replace(alpha=alpha, beta=beta), motion=p.motion._replace(ql=ql))


def phase_boundaries(t: np.ndarray, phase: np.ndarray) -> list[tuple[float, int]]:
    """``[(time, phase), ...]``: each time the phase (one axis, (T,) ints) changes to a phase
    other than 0 (the beginning of phases 1, 2, 3 as in the paper's dashed lines)."""
    t = np.asarray(t)
    phase = np.asarray(phase)
    ch = np.flatnonzero(np.diff(phase) != 0) + 1
    return [(float(t[i]), int(phase[i])) for i in ch if phase[i] != 0]


def phase_sequence(phase: np.ndarray) -> list[int]:
    """The run-length-collapsed phases of one axis, e.g. ``[0, 1, 2, 3, 0]``."""
    phase = np.asarray(phase)
    if phase.size == 0:
        return []
    keep = np.concatenate([[True], np.diff(phase) != 0])
    return [int(p) for p in phase[keep]]


def summarize(exp: Experiment, metrics, rec, label: str | None = None) -> dict:
    """JSON-able summary of one run (numpy ``RolloutMetrics`` / ``Record``, no batch axis)."""
    status = int(metrics.status)
    fall = float(metrics.fall_time_s)
    return {
        "label": label or exp.name,
        "recovered": bool(metrics.recovered),
        "status": simulate.STATUS_NAMES.get(status, str(status)),
        "margin": float(metrics.margin),
        "fall_time_s": fall if np.isfinite(fall) else None,
        "phase_sequence": {a: phase_sequence(rec.phase[:, k]) for k, a in enumerate(AXES)},
        "phase_starts_s": {
            a: [[round(tt, 4), p] for tt, p in phase_boundaries(rec.t, rec.phase[:, k])]
            for k, a in enumerate(AXES)
        },
        "peak_abs_cam_Nms": {
            name: {a: float(np.max(np.abs(arr[:, k]))) for k, a in enumerate(AXES)}
            for name, arr in (("measured", rec.cam), ("l_ref", rec.l_ref), ("l_cmd", rec.l_cmd))
        },
    }


# --------------------------------------------------------------------------- plotting helpers


def _wrap(text: str, width: int) -> str:
    return "\n".join(textwrap.fill(line, width) for line in text.splitlines())


def n_cols(fig) -> int:
    return 2 if fig.get_figwidth() > 10 else 1


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _decorate(ax, t, phase, push_window=None, colors=("C3", "C2", "C4")):
    """Dashed lines at the starts of phases 1, 2, 3 (one axis) and the push as a grey band."""
    if push_window is not None:
        ax.axvspan(*push_window, color="0.85", lw=0, zorder=0)
    for tt, p in phase_boundaries(t, phase):
        ax.axvline(tt, color=colors[p - 1], ls="--", lw=0.9, zorder=1)
    ax.grid(alpha=0.3)


def _phase_legend(ax):
    for p, c in zip((1, 2, 3), ("C3", "C2", "C4"), strict=True):
        ax.plot([], [], color=c, ls="--", lw=0.9, label=f"start of phase {p}")


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    k = np.ones(n) / n
    return np.convolve(np.pad(x, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def plot_fig3(t, recs: dict, variants, exp: Experiment, path: str, title: str = "") -> None:
    """Fig. 3 (a)-(d). ``recs``: ``{Variant: Record-like}`` (numpy, fields ``tau_ankle``,
    ``tau_v``, ``tau_min``, ``tau_max``, ``phase``, ``l_ref``, ``l_cmd``, ``cam``; (T, 3) each)."""
    plt = _plt()
    ax_i = exp.axis
    a = AXES[ax_i]
    win = (exp.start_s, exp.start_s + exp.duration_s)
    t = np.asarray(t)
    base = Variant(FIG3_ALPHA, BASE_BETA, 1.0)
    fig, axs = plt.subplots(2, 2, figsize=(13, 8.5))
    (a0, a1), (a2, a3) = axs
    r = recs[base]
    a0.plot(t, r.tau_ankle[:, ax_i], color="k", label=rf"$\tau^{{ankle}}_{{v,{a}}}$")
    a0.plot(t, r.tau_v[:, ax_i], color="C0", lw=0.9, label=rf"$\tau_{{v,{a}}}$")
    al = FIG3_ALPHA
    a0.plot(t, al * r.tau_min[:, ax_i], color="C1", ls="-.", label=rf"{al:g} $\tau_{{min}}$ (23)")
    a0.plot(t, al * r.tau_max[:, ax_i], color="C1", ls=":", label=rf"{al:g} $\tau_{{max}}$ (23)")
    a0.plot(t, r.tau_min[:, ax_i], color="0.5", lw=0.8, label=r"$\tau_{min}, \tau_{max}$")
    a0.plot(t, r.tau_max[:, ax_i], color="0.5", lw=0.8)
    _decorate(a0, t, r.phase[:, ax_i], win)
    _phase_legend(a0)
    a0.set_ylabel(f"torque about {a} (N m)")
    a0.set_title(rf"(a) ankle torque of the virtual foot, $\alpha_{a}$ = {FIG3_ALPHA:g}")

    def _family(ax, group, name, key):
        for v, c in zip(group, ("C0", "C1", "C2"), strict=True):
            rv = recs[v]
            ax.plot(t, rv.l_ref[:, ax_i], color=c, label=f"{name} = {key(v):g}")
            for tt, _p in phase_boundaries(t, rv.phase[:, ax_i]):
                ax.axvline(tt, color=c, ls="--", lw=0.8, alpha=0.8)
        ax.axvspan(*win, color="0.85", lw=0, zorder=0)
        ax.grid(alpha=0.3)
        ax.set_ylabel(rf"$l^{{ref}}_{{c,{a}}}$ (N m s)")

    _family(
        a1, [Variant(x, BASE_BETA, 1.0) for x in FIG3_ALPHAS], rf"$\alpha_{a}$", lambda v: v.alpha_y
    )
    a1.set_title(rf"(b) reference CAM for $\alpha_{a}$ ($\beta_{a}$ = {BASE_BETA:g})")
    _family(
        a2, [Variant(FIG3_ALPHA, x, 1.0) for x in FIG3_BETAS], rf"$\beta_{a}$", lambda v: v.beta_y
    )
    a2.set_title(rf"(c) reference CAM for $\beta_{a}$ ($\alpha_{a}$ = {FIG3_ALPHA:g})")
    for v, c, n in zip(
        [Variant(FIG3_ALPHA, BASE_BETA, s) for s in FIG3_QL_SCALES],
        ("C0", "C1", "C2"),
        ("1", "2", "3"),
        strict=True,
    ):
        rv = recs[v]
        a3.plot(
            t, rv.l_cmd[:, ax_i], color=c, label=rf"$l^{{cmd}}$, $Q_{{l,{n}}}$ = {v.ql_scale:g} x"
        )
        a3.plot(t, rv.l_ref[:, ax_i], color=c, ls=":", lw=1.2)
        for tt, _p in phase_boundaries(t, rv.phase[:, ax_i]):
            a3.axvline(tt, color=c, ls="--", lw=0.8, alpha=0.8)
    a3.plot([], [], color="k", ls=":", label=r"$l^{ref}$ (same colour)")
    a3.axvspan(*win, color="0.85", lw=0, zorder=0)
    a3.grid(alpha=0.3)
    a3.set_ylabel(rf"CAM about {a} (N m s)")
    a3.set_title(
        rf"(d) commanded vs reference CAM, $Q_{{l,1}} > Q_{{l,2}} > Q_{{l,3}}$ ($\alpha_{a}$ = "
        rf"{FIG3_ALPHA:g})"
    )
    for ax in axs.flat:
        ax.set_xlabel("time (s)")
        ax.set_xlim(exp.start_s - 0.3, t[-1])
        ax.legend(loc="lower right" if ax is a0 else "best", fontsize=8, ncol=2 if ax is a0 else 1)
    fig.suptitle(_wrap(title, 120 if n_cols(fig) > 1 else 100), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def plot_exp(t, rec, exp: Experiment, poly: dict, path: str, title: str = "") -> None:
    """Fig. 5 / 7-like: (a) virtual-foot torques with limits, (b) CAM reference/commanded/
    measured, (c) their rates, (d) CoP and CoM x with the support limits (sagittal axis)."""
    plt = _plt()
    i = exp.axis
    a = AXES[i]
    t = np.asarray(t)
    win = (exp.start_s, exp.start_s + exp.duration_s)
    ph = rec.phase[:, i]
    fig, axs = plt.subplots(4, 1, figsize=(9, 12), sharex=True)
    ax = axs[0]
    ax.plot(t, rec.tau_ankle[:, i], color="C0", label=rf"$\tau^{{ankle}}_{{v,{a}}}$")
    ax.plot(t, rec.tau_hip[:, i], color="C2", label=rf"$\tau^{{hip}}_{{v,{a}}}$")
    ax.plot(t, rec.tau_v[:, i], color="k", lw=1.2, label=rf"$\tau_{{v,{a}}}$")
    ax.plot(t, rec.tau_min[:, i], color="C3", lw=0.8, label=r"$\tau_{min}, \tau_{max}$ (22)")
    ax.plot(t, rec.tau_max[:, i], color="C3", lw=0.8)
    ax.set_ylabel(f"torque about {a} (N m)")
    ax.set_title("(a) virtual stance-foot torques")
    ax = axs[1]
    ax.plot(t, rec.l_ref[:, i], color="C1", label=r"$l^{ref}_c$")
    ax.plot(t, rec.l_cmd[:, i], color="C0", ls="--", label=r"$l^{cmd}_c$")
    ax.plot(t, rec.cam[:, i], color="k", lw=0.9, label=r"$l_c$ (measured)")
    ax.set_ylabel(f"CAM about {a} (N m s)")
    ax.set_title("(b) centroidal angular momentum")
    ax = axs[2]
    dt = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    n = max(1, round(0.01 / dt))  # 10 ms moving average of the finite differences
    for arr, c, ls, lab in (
        (rec.l_ref, "C1", "-", r"$\dot l^{ref}_c$"),
        (rec.l_cmd, "C0", "--", r"$\dot l^{cmd}_c$"),
        (rec.cam, "k", "-", r"$\dot l_c$ (measured)"),
    ):
        ax.plot(t, _smooth(np.gradient(arr[:, i], dt), n), color=c, ls=ls, lw=0.9, label=lab)
    vis = t >= exp.start_s - 0.3
    ys = np.concatenate([ln.get_ydata()[vis] for ln in ax.get_lines()])
    m = 1.1 * max(np.max(np.abs(ys)), 1e-3)
    ax.set_ylim(-m, m)
    ax.set_ylabel(f"CAM rate about {a} (N m)")
    ax.set_title("(c) rate of change of CAM (finite differences, 10 ms average)")
    ax = axs[3]
    cx = 0.5 * (poly["x_min"] + poly["x_max"])
    ax.plot(t, rec.cop[:, 0] - cx, color="C0", label="CoP x")
    ax.plot(t, rec.com[:, 0] - cx, color="k", label="CoM x")
    ax.axhline(poly["x_min"] - cx, color="C3", lw=0.8, label="support limits x")
    ax.axhline(poly["x_max"] - cx, color="C3", lw=0.8)
    ax.set_ylabel("x from support centre (m)")
    ax.set_xlabel("time (s)")
    ax.set_title("(d) combined CoP and CoM")
    for ax in axs:
        _decorate(ax, t, ph, win)
    _phase_legend(axs[0])
    for ax in axs:
        ax.legend(loc="upper right", fontsize=8, ncol=2)
    axs[-1].set_xlim(exp.start_s - 0.3, t[-1])
    fig.suptitle(_wrap(title, 120 if n_cols(fig) > 1 else 100), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def dof_series(sim: rollout.Simulator, rec, m: mujoco.MjModel | None = None) -> list[dict]:
    """Fig. 8's DoF: hip pitch rate, swing-sole x velocity (single support only) and the first
    right shoulder joint: optimized velocity with its bounds, and commanded (integrated
    ``xdot_opt``) and measured positions with their limits, relative to the start."""
    m = toro.load_model() if m is None else m
    lay = sim.layout
    lim = sim.limits
    t = np.asarray(rec.t)
    dt = float(sim.mx.opt.timestep)
    out = []
    qpos = np.asarray(rec.qpos)

    # hip pitch: world-frame rotation vector of q q0^-1 (y component)
    quat = qpos[:, 3:7]
    q0inv = np.zeros(4)
    mujoco.mju_negQuat(q0inv, quat[0])
    rv = np.zeros((len(t), 3))
    tmp = np.zeros(4)
    for k in range(len(t)):
        mujoco.mju_mulQuat(tmp, quat[k], q0inv)
        mujoco.mju_quat2Vel(rv[k], tmp, 1.0)
    j = 1  # hip angular velocity, y: position 1 of the layout
    out.append(
        dict(
            name="hip pitch (y)",
            unit_v="rad/s",
            unit_x="rad",
            j=j,
            meas=rv[:, 1],
            lim=(float(lim.hip_lo[1]), float(lim.hip_hi[1])),
        )
    )
    if lay.n_swing:
        j = len(lay.task) - lay.n_swing  # swing sole x velocity
        d = mujoco.MjData(m)
        sid = m.site(toro.SOLE_SITES[1]).id
        xs = np.zeros(len(t))
        for k in range(len(t)):
            d.qpos[:] = qpos[k]
            mujoco.mj_kinematics(m, d)
            xs[k] = d.site_xpos[sid, 0]
        out.append(
            dict(
                name="swing (left) sole x",
                unit_v="m/s",
                unit_x="m",
                j=j,
                meas=xs - xs[0],
                lim=(float(lim.swing_lo[0]), float(lim.swing_hi[0])),
            )
        )
    name = toro.JOINT_GROUPS["right_arm"][0]
    jid = m.joint(name).id
    j = lay.n_hip + 1  # after the waist: the first right-arm joint
    q = qpos[:, m.jnt_qposadr[jid]]
    lo, hi = m.jnt_range[jid]
    out.append(
        dict(
            name=f"right shoulder sagittal ({name})",
            unit_v="rad/s",
            unit_x="rad",
            j=j,
            meas=q - q[0],
            lim=(lo - q[0], hi - q[0]),
        )
    )
    xo = np.asarray(rec.xdot_opt)
    for s in out:
        s["v"] = xo[:, s["j"]]
        s["v_lo"] = np.asarray(rec.xdot_lo)[:, s["j"]]
        s["v_hi"] = np.asarray(rec.xdot_hi)[:, s["j"]]
        s["cmd"] = np.cumsum(s["v"]) * dt
    return out


def plot_exp_dof(t, series: list[dict], phase, exp: Experiment, path: str, title: str = ""):
    """Fig. 8-like: per DoF, the optimized velocity with its bounds (top) and the position with
    its limits (bottom)."""
    plt = _plt()
    t = np.asarray(t)
    win = (exp.start_s, exp.start_s + exp.duration_s)
    n = len(series)
    fig, axs = plt.subplots(2, n, figsize=(4.6 * n, 7), sharex=True, squeeze=False)
    for c, s in enumerate(series):
        ax = axs[0, c]
        ax.plot(t, s["v"], color="C0", label=r"$\dot x^{opt}_a$")
        ax.plot(
            t, s["v_lo"], color="C3", lw=0.8, label="bounds: (17), clipped by the accel. limits"
        )
        ax.plot(t, s["v_hi"], color="C3", lw=0.8)
        ax.set_ylabel(f"velocity ({s['unit_v']})")
        ax.set_title(s["name"], fontsize=10)
        ax = axs[1, c]
        ax.plot(t, s["cmd"], color="C0", label=r"$x^{opt}_a$ (integrated)")
        ax.plot(t, s["meas"], color="k", lw=0.9, ls="--", label="measured")
        ax.axhline(s["lim"][0], color="C3", lw=0.8, label="position limits")
        ax.axhline(s["lim"][1], color="C3", lw=0.8)
        ax.set_ylabel(f"position from start ({s['unit_x']})")
        ax.set_xlabel("time (s)")
        lo, hi = s["lim"]
        pad = 0.08 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)  # the whole range between the limits, as in Fig. 8
    for ax in axs.flat:
        _decorate(ax, t, phase, win)
        ax.legend(loc="best", fontsize=7)
        ax.set_xlim(exp.start_s - 0.3, t[-1])
    fig.suptitle(_wrap(title, 120 if n_cols(fig) > 1 else 100), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


# --------------------------------------------------------------------------- running


def _caption(exp: Experiment, s: dict) -> str:
    where = "single support (right leg)" if exp.support == "single_right" else "double support"
    frm = (
        "from behind"
        if exp.direction_deg == 0
        else f"at {exp.direction_deg:g} deg (from the front)"
    )
    verdict = s["status"] + (
        f" at t = {s['fall_time_s']:.2f} s" if s.get("fall_time_s") is not None else ""
    )
    return (
        f"{exp.name}: {where}, {exp.impulse_Ns:g} N s {frm} at hip height, half-sine "
        f"{exp.duration_s:.3f} s ({exp.peak_N:.0f} N peak) at t = {exp.start_s:g} s; CAM on, "
        f"alpha = 0.9, beta = 0.4 -> {verdict} (margin {s['margin']:.3f}); "
        f"phases {AXES[exp.axis]}: {s['phase_sequence'][AXES[exp.axis]]}"
    )


def _write_json(path: Path, obj) -> None:
    """``obj`` as strict JSON (``_files``), with the provenance of the code that made it."""
    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    _files.write_json(path, {**obj, "provenance": provenance.record()})


def run(
    which: str,
    out: Path,
    log: Callable[[str], None] = lambda s: None,
    video_settings=None,
) -> dict:
    """Simulate ``which`` (fig3 | exp1 | exp2) and write its PNGs and ``<which>.json``.

    With ``video_settings`` (a ``cam_push.sim.video.VideoSettings``; exp1 and exp2 only) also the
    run's video ``<which>.mp4`` and its key frames ``<which>_frames.png``, after the rest (a
    ``video.RenderError`` leaves the figures and the JSON written).
    """
    if which not in TARGETS:
        raise ValueError(f"unknown target {which!r} (allowed: {', '.join(TARGETS)})")
    if video_settings is not None and which == "fig3":
        raise ValueError("fig3 has no video (allowed: exp1, exp2)")
    exp = TARGETS[which]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sim = rollout.make_simulator(
        rollout.RolloutConfig(
            support=exp.support, horizon_s=exp.horizon_s, cam_enabled=True, record=True
        )
    )
    poly = simulate.support_polygon(sim)
    t0 = time.perf_counter()
    if which == "fig3":
        variants = fig3_variants()
        log(f"fig3: {len(variants)} variants in one batch, {exp.horizon_s:g} s each ...")
        res = rollout.to_numpy(rollout.batched(sim)(fig3_params(sim, variants)))
        wall = time.perf_counter() - t0
        recs, runs = {}, []
        for b, v in enumerate(variants):
            mb = jax.tree.map(lambda x, b=b: x[b], res.metrics)
            rb = jax.tree.map(lambda x, b=b: x[b], res.record)
            recs[v] = rb
            runs.append({**dataclasses.asdict(v), **summarize(exp, mb, rb, v.label)})
        base = runs[0]
        t = res.record.t[0]
        summary = {
            "target": which,
            "experiment": {**dataclasses.asdict(exp), "peak_N": exp.peak_N},
            "ql_default": [float(x) for x in np.asarray(rollout.default_params(sim).motion.ql)],
            "runs": runs,
            "wall_s": round(wall, 1),
            "device": device_label(),
        }
        r9 = recs[Variant(BASE_ALPHA, BASE_BETA, 1.0)]
        k_peak = int(np.argmin(r9.tau_ankle[:, exp.axis]))  # the push is from behind: tau < 0
        peak = float(-r9.tau_ankle[k_peak, exp.axis])
        lim = float(-r9.tau_min[k_peak, exp.axis])  # the limit of eq. (22) at that tick
        rec_all = sum(r["recovered"] for r in runs)
        started = [
            f"{a:g}"
            for a in FIG3_ALPHAS
            if 1 in phase_sequence(recs[Variant(a, BASE_BETA, 1.0)].phase[:, exp.axis])
        ]
        alphas = ", ".join(f"{a:g}" for a in FIG3_ALPHAS)
        title = (
            f"Fig. 3 reproduction: double support, 12 N s from behind (+x) at t = 1 s, half-sine "
            f"0.1 s (duration not given in the paper; our choice), CAM on; Q_l scaled by "
            f"{', '.join(f'{s:g}' for s in FIG3_QL_SCALES)} x default.\n"
            f"{rec_all}/{len(runs)} variants recovered. The ankle torque peaks at {peak:.0f} N m, "
            f"{peak / lim:.2f} of its limit; phase 1 starts for alpha_y = "
            f"{', '.join(started) if started else 'none'} of {alphas}; "
            f"(a, c, d) use alpha_y = {FIG3_ALPHA:g} (phases y: {base['phase_sequence']['y']}). "
            "Dashed lines: starts of phases 1, 2, 3; grey: push."
        )
        simulate._atomic_write(
            out / "fig3.png", lambda p: plot_fig3(t, recs, variants, exp, p, title)
        )
        _write_json(out / "fig3.json", summary)
        log(f"fig3: {rec_all}/{len(runs)} recovered; wrote {out}/fig3.png, fig3.json")
        return summary

    log(f"{which}: {exp.support} support, {exp.impulse_Ns:g} N s over {exp.duration_s:.3f} s ...")
    res = rollout.to_numpy(jax.jit(sim.rollout)(exp_params(sim, exp)))
    wall = time.perf_counter() - t0
    rec = res.record
    s = summarize(exp, res.metrics, rec)
    summary = {
        "target": which,
        "experiment": {**dataclasses.asdict(exp), "peak_N": exp.peak_N},
        **s,
        "support_polygon_m": poly,
        "wall_s": round(wall, 1),
        "device": device_label(),
    }
    cap = _caption(exp, s)
    fig = "Fig. 7" if exp.support == "single_right" else "Fig. 5"
    simulate._atomic_write(
        out / f"{which}.png",
        lambda p: plot_exp(rec.t, rec, exp, poly, p, f"{fig} reproduction. {cap}"),
    )
    series = dof_series(sim, rec)
    simulate._atomic_write(
        out / f"{which}_dof.png",
        lambda p: plot_exp_dof(
            rec.t, series, rec.phase[:, exp.axis], exp, p, f"Fig. 8 reproduction. {cap}"
        ),
    )
    _write_json(out / f"{which}.json", summary)
    log(f"{cap}; wrote {out}/{which}.png, {which}_dof.png, {which}.json")
    if video_settings is not None:
        write_videos(exp, rec, s, out, video_settings, log)
    return summary


def write_videos(exp: Experiment, rec, s: dict, out: Path, settings, log) -> None:
    """``<name>.mp4`` (the run, real time) and ``<name>_frames.png`` (its key frames) of one
    experiment's run: ``rec`` its numpy ``Record``, ``s`` its ``summarize`` dict."""
    from cam_push.sim import video

    clip = video.Clip(
        label=f"{exp.name}: CAM on",
        t=np.asarray(rec.t),
        qpos=np.asarray(rec.qpos),
        push_force=np.asarray(rec.push_force),
        phase=np.asarray(rec.phase),
        direction_deg=exp.direction_deg,
        status=s["status"],
        verdict=video.verdict_text(s["status"], s["margin"], s["fall_time_s"]),
        cam_enabled=True,
    )
    path = out / f"{exp.name}.mp4"
    log(f"rendering {path} ({settings.width}x{settings.height}, {settings.fps} fps) ...")
    st = video.write_video([clip], path, settings, log=log)
    moments = video.write_frame_strip(clip, out / f"{exp.name}_frames.png")
    log(
        f"rendered {st['frames']} frames in {st['wall_s']:.1f} s ({st['frames_per_s']:.1f} "
        f"frames/s, MUJOCO_GL={st['gl']}); wrote {path} ({path.stat().st_size / 1e6:.2f} MB), "
        f"{exp.name}_frames.png ({', '.join(c for c, _ in moments)})"
    )
