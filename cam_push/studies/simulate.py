"""One closed-loop run from a validated config: ``cam-push simulate CONFIG.yaml --out DIR``.

Writes ``DIR/summary.json`` (verdict, margin, resolved config, provenance),
``DIR/trajectory.parquet`` (a row per 1 ms step) and ``DIR/run.png``. Files are written to
temporary names and renamed, so an interrupted run leaves no half-written result.

``summary.json`` is strict JSON: a quantity that is not finite (the margin of a diverged run)
is ``null``, and ``status`` says why; ``fall_time_s`` is ``null`` when the robot did not fall.
``provenance`` is ``cam_push.studies.provenance.record()``: the code version (git commit and dirty
flag, package version, source digest), the library versions, the precision and the device.

``trajectory.parquet`` holds the unit of every column as its parquet field metadata
(``unit``, read with ``pyarrow.parquet.read_schema(path).field(name).metadata``; the table is
``TRAJECTORY_UNITS``) and the provenance as the file's ``cam_push.provenance`` metadata. With
CAM off the CAM reference columns (``phase_*``, ``l_ref_*``, ``l_cmd_*``) are zero: the
reference generator runs in the loop, but nothing it computes acts then.
"""

from __future__ import annotations

import fnmatch
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cam_push._device import device_label
from cam_push.control import motion_opt
from cam_push.robot import toro
from cam_push.sim import metrics, push, rollout
from cam_push.sim import summary as rollout_summary
from cam_push.studies import config as config_mod
from cam_push.studies import files as _files
from cam_push.studies import provenance

__all__ = [
    "CAM_REFERENCE_COLUMNS",
    "STATUS_NAMES",
    "TRAJECTORY_UNITS",
    "column_unit",
    "run",
    "support_polygon",
    "trajectory_frame",
    "write_outputs",
]

STATUS_NAMES = {
    metrics.STATUS_RECOVERED: "recovered",
    metrics.STATUS_FELL: "fell",
    metrics.STATUS_DIVERGED: "diverged",
    metrics.STATUS_NOT_SETTLED: "not_settled",
}


def design_from_config(c: config_mod.ControllerConfig, dtype=jnp.float64) -> rollout.Design:
    """The design parameters of a validated ``controller:`` section."""
    dtype = jax.dtypes.canonicalize_dtype(dtype)  # float32 without x64, as in make_simulator

    def a(v):
        return jnp.asarray(v, dtype)

    return rollout.Design(
        alpha=a(c.alpha), beta=a(c.beta), kp=a(c.kp), ql=a(c.ql), qp=a(c.qp), ka=a(c.ka), mu=a(c.mu)
    )


def rollout_config(cfg: config_mod.SimConfig, record: bool = True) -> rollout.RolloutConfig:
    """The static rollout settings of a simulate config."""
    return rollout.RolloutConfig(
        support=cfg.support,
        horizon_s=cfg.horizon_s,
        cam_enabled=cfg.controller.cam_enabled,
        record=record,
        plant_variation=not cfg.model.nominal,
        criteria=metrics.RecoveryCriteria(margin=cfg.margin),
        motion=motion_opt.MotionOptConfig(
            support=cfg.support, joint_share=config_mod.joint_share(cfg)
        ),
    )


def rollout_params(sim: rollout.Simulator, cfg: config_mod.SimConfig) -> rollout.RolloutParams:
    """Traced parameters of the run described by ``cfg``."""
    dt = sim.total_mass.dtype
    p = cfg.push
    pp = push.PushParams(
        impulse_Ns=jnp.asarray(p.impulse_Ns, dt),
        direction_deg=jnp.asarray(p.direction_deg, dt),
        duration_s=jnp.asarray(p.duration_s, dt),
        start_s=jnp.asarray(p.start_s, dt),
        height_offset_m=jnp.asarray(p.height_offset_m + cfg.model.push_height_offset_m, dt),
    )
    base = rollout.default_params(sim, pp)
    base = base._replace(
        plant=rollout.PlantParams(
            mass_scale=jnp.asarray(cfg.model.mass_scale, dt),
            friction=jnp.asarray(cfg.model.friction, dt),
        )
    )
    base = rollout.with_storage_bound(base, cfg.controller.l_max)
    return rollout.apply_design(sim, base, design_from_config(cfg.controller, dt))


def support_polygon(sim: rollout.Simulator) -> dict[str, float]:
    """Axis-aligned support area (m, world) of the stance sole(s) at the start."""
    hx, hy = toro.SOLE_HALF_SIZE
    soles = np.asarray(sim.dx0.site_xpos[np.array(sim.idx.sole_sites)])
    stance = soles if sim.cfg.support == "double" else soles[:1]
    return {
        "x_min": float(stance[:, 0].min() - hx),
        "x_max": float(stance[:, 0].max() + hx),
        "y_min": float(stance[:, 1].min() - hy),
        "y_max": float(stance[:, 1].max() + hy),
    }


# Units of the trajectory's columns, by name pattern (``fnmatch``; the longest matching
# pattern wins); ``qpos_k``: ``column_unit``. "1": dimensionless; "code": an integer code
# (phase: 0 idle, 1 CAM generation, 2 CAM reduction, 3 posture recovery; qp_status:
# cam_push.qp's codes); "count": iterations.
TRAJECTORY_UNITS = {
    "t": "s",
    "com_*": "m",
    "com_vel_*": "m/s",
    "l_meas_*": "N m s",
    "cop_*": "m",
    "contact_fz": "N",
    "tau_*": "N m",
    "phase_*": "code",
    "l_ref_*": "N m s",
    "l_cmd_*": "N m s",
    "f_vz": "N",
    "pelvis_height": "m",
    "push_f*": "N",
    "qp_status": "code",
    "qp_iterations": "count",
    "motion_qp_iterations": "count",
}
# The CAM reference's columns, zero with CAM off.
CAM_REFERENCE_COLUMNS = ("phase_", "l_ref_", "l_cmd_")


def column_unit(name: str) -> str:
    """The unit of trajectory column ``name`` (``TRAJECTORY_UNITS``; MuJoCo's ``qpos``: m for
    the free joint's position, 1 for its quaternion, rad for the hinges)."""
    if name.startswith("qpos_"):
        k = int(name[5:])
        return "m" if k < 3 else ("1" if k < 7 else "rad")
    matches = [p for p in TRAJECTORY_UNITS if fnmatch.fnmatchcase(name, p)]
    if not matches:
        raise KeyError(f"trajectory column {name!r} has no unit in TRAJECTORY_UNITS")
    return TRAJECTORY_UNITS[max(matches, key=len)]


def trajectory_frame(rec: rollout_summary.Record, cam_enabled: bool = True) -> pd.DataFrame:
    """The recorded time series as a table (a row per step; SI units as in
    ``rollout_summary.Record``, each column's in ``column_unit``).

    ``t`` is the start of the step; ``qpos_0 .. qpos_{nq-1}`` are MuJoCo's ``qpos`` at its end.
    With ``cam_enabled`` false the CAM reference columns (``CAM_REFERENCE_COLUMNS``) are zero:
    the generator ran, but nothing it computed acted.
    """
    r = jax.tree.map(np.asarray, rec)
    cols: dict[str, np.ndarray] = {"t": r.t}
    for name, arr in (("com", r.com), ("com_vel", r.com_vel), ("l_meas", r.cam)):
        for k, ax in enumerate("xyz"):
            cols[f"{name}_{ax}"] = arr[:, k]
    cols["cop_x"], cols["cop_y"] = r.cop[:, 0], r.cop[:, 1]
    cols["contact_fz"] = r.contact_fz
    per_axis = (
        ("tau_ankle", r.tau_ankle),
        ("tau_hip", r.tau_hip),
        ("tau_v", r.tau_v),
        ("tau_min", r.tau_min),
        ("tau_max", r.tau_max),
        ("phase", r.phase),
        ("l_ref", r.l_ref),
        ("l_cmd", r.l_cmd),
    )
    for name, arr in per_axis:
        for k, ax in enumerate("xyz"):
            cols[f"{name}_{ax}"] = arr[:, k]
    cols["f_vz"] = r.f_vz
    cols["pelvis_height"] = r.pelvis_height
    for k, ax in enumerate("xyz"):
        cols[f"push_f{ax}"] = r.push_force[:, k]
    cols["qp_status"] = r.qp_status
    cols["qp_iterations"] = r.qp_iterations
    cols["motion_qp_iterations"] = r.motion_qp_iterations
    # MuJoCo qpos at the end of each step (free joint: position m, quaternion; hinges: rad), so
    # a finished run can be rendered (cam_push.sim.video) without simulating again.
    for k in range(r.qpos.shape[1]):
        cols[f"qpos_{k}"] = r.qpos[:, k]
    if not cam_enabled:
        for name in [c for c in cols if c.startswith(CAM_REFERENCE_COLUMNS)]:
            cols[name] = np.zeros_like(cols[name])
    return pd.DataFrame(cols)


@functools.lru_cache(maxsize=8)
def _simulator(rcfg: rollout.RolloutConfig, dtype: np.dtype):
    """``(Simulator, jitted rollout)`` of ``rcfg`` at ``dtype``, built once per process: runs
    that differ only in traced values (push, gains, design) share the traced and compiled
    program instead of tracing it again (seconds per run on a CPU)."""
    sim = rollout.make_simulator(rcfg, dtype=dtype)
    return sim, jax.jit(sim.rollout)


def run(cfg: config_mod.SimConfig) -> tuple[dict, pd.DataFrame, dict[str, float]]:
    """Simulate ``cfg``; returns (summary, trajectory table, support polygon).

    Runs of one process with the same static settings (``rollout_config``: support, horizon,
    CAM on/off, model variation, margin, joint shares) reuse one simulator and its compiled
    rollout."""
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)  # float32 where x64 is off
    sim, rollout_fn = _simulator(rollout_config(cfg, record=True), np.dtype(dtype))
    res = rollout_fn(rollout_params(sim, cfg))
    m = jax.tree.map(np.asarray, res.metrics)
    status = int(m.status)
    fall = float(m.fall_time_s)
    summary = {
        "name": cfg.name,
        "recovered": bool(m.recovered),
        "margin": float(m.margin),
        "status": STATUS_NAMES[status],
        "status_code": status,
        "fall_time_s": fall if np.isfinite(fall) else None,  # null: did not fall
        "slacks": dict(zip(metrics.SLACK_NAMES, (float(s) for s in m.slacks), strict=True)),
        "capture_slack": float(m.capture),
        "torque_reserve": float(m.torque_reserve),
        "peak_force_N": float(np.pi * cfg.push.impulse_Ns / (2 * cfg.push.duration_s)),
        "device": device_label(),
        "config": config_mod.to_dict(cfg),
        "provenance": provenance.record(),
    }
    peaks = jax.tree.map(np.asarray, res.summary)
    summary |= {
        **{f"cam_peak_{a}_Nms": float(peaks.cam_peak[k]) for k, a in enumerate("xyz")},
        "hip_torque_peak_Nm": float(peaks.hip_torque_peak),
        "cop_margin_min_m": float(peaks.cop_margin_min),
        "joint_limit_usage_max": float(peaks.joint_limit_usage_max),
        "joint_speed_usage_max": float(peaks.joint_speed_usage_max),
        "opt_joint_usage_max": float(peaks.opt_joint_usage_max),
        "opt_speed_usage_max": float(peaks.opt_speed_usage_max),
    }
    traj = trajectory_frame(res.record, cfg.controller.cam_enabled)
    return summary, traj, support_polygon(sim)


_atomic_write = _files.atomic_write  # the name the other modules import


def plot_run(df: pd.DataFrame, poly: dict[str, float], summary: dict, path: str) -> None:
    """CoM, CoP with the support limits, virtual-foot torques and the push force."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    t = df["t"]
    for a in "xy":
        ax[0].plot(t, df[f"com_{a}"], label=f"CoM {a}")
        ax[1].plot(t, df[f"cop_{a}"], label=f"CoP {a}")
    for a, ls in (("x", ":"), ("y", "--")):
        for b in ("min", "max"):
            ax[1].axhline(poly[f"{a}_{b}"], color="gray", ls=ls, lw=0.8)
    ax[1].plot([], [], color="gray", ls=":", label="support x limits")
    ax[1].plot([], [], color="gray", ls="--", label="support y limits")
    for a in "xy":
        ax[2].plot(t, df[f"tau_ankle_{a}"], label=rf"$\tau^{{ankle}}_{{v,{a}}}$")
        ax[2].plot(t, df[f"tau_v_{a}"], ls="--", label=rf"$\tau_{{v,{a}}}$")
    ax[3].plot(t, np.hypot(df["push_fx"], df["push_fy"]), color="k", label="|push force|")
    ax[0].set_ylabel("CoM (m)")
    ax[1].set_ylabel("CoP (m)")
    ax[2].set_ylabel("virtual foot torque (N m)")
    ax[3].set_ylabel("push (N)")
    ax[3].set_xlabel("time (s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
        a.grid(alpha=0.3)
    p = summary["config"]["push"]
    fig.suptitle(
        f"{summary['name']}: {summary['config']['support']} support, "
        f"{p['impulse_Ns']:g} N s at {p['direction_deg']:g} deg -> {summary['status']} "
        f"(margin {summary['margin']:.3f})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def write_outputs(out: Path, summary: dict, df: pd.DataFrame, poly: dict[str, float]) -> None:
    """Write summary.json (strict JSON), trajectory.parquet (units and provenance in its
    metadata) and run.png into ``out`` (atomically each)."""
    out.mkdir(parents=True, exist_ok=True)
    summary = {**summary, "support_polygon_m": poly}
    units = {c: column_unit(c) for c in df.columns}
    _files.write_parquet(
        out / "trajectory.parquet", df, provenance=summary.get("provenance"), units=units
    )
    _atomic_write(out / "run.png", lambda p: plot_run(df, poly, summary, p))
    _files.write_json(out / "summary.json", summary)
