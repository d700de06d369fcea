"""Sweep chunks: how a sweep's rollouts are cut into compiled batches, and how one runs.

``plan_chunks`` groups the rollouts of an expansion (``cam_push.studies.sweep_config.expand``) by
their static settings (support, CAM on/off) and cuts each group into chunks; ``ChunkRunner`` builds
the jitted, vmapped closed loop of a group once and runs a chunk of it (sharded over the local
devices), and ``outcome_frame`` turns its metrics into the outcome columns of the results
table. ``runner_for`` keeps one runner per static setting in the process. ``SweepError``
is the sweep's user-facing error, raised by ``sweep`` and ``ray_backend``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pandas as pd

from cam_push.studies.config import AXES

if TYPE_CHECKING:  # annotations only: the module imports jax lazily
    from cam_push.control import motion_opt

__all__ = [
    "Chunk",
    "ChunkRunner",
    "SweepError",
    "outcome_frame",
    "plan_chunks",
    "plant_variation",
    "runner_for",
    "simulated_rollouts",
]


class SweepError(Exception):
    """A user-facing problem with the output directory (e.g. it holds another config's results)."""


def _dtype_name() -> str:
    import jax

    return "float64" if jax.config.jax_enable_x64 else "float32"


class Chunk(NamedTuple):
    """A batch of rollouts with the same static settings."""

    index: int
    support: str
    cam_enabled: bool
    cases: np.ndarray  # (<= batch_size,) int64, rows of the expansion
    batch: int = 0  # rows of its compiled call: len(cases) + padding (0: len(cases))


def plan_chunks(df: pd.DataFrame, batch_size: int, multiple: int = 1) -> list[Chunk]:
    """Group by the static settings (in order of first appearance), then cut each group of
    ``n`` rollouts into ``k = ceil(n / batch_size)`` chunks of nearly equal size (they differ
    by at most one rollout).

    A group compiles one shape: its largest chunk, rounded up to a ``multiple`` (the device
    count, so the batch shards evenly); that is each of its chunks' ``batch``, and the rows
    beyond a chunk's cases are padding (repeats of its last row, discarded). So 2 rollouts with
    ``batch_size: 96`` run a batch of 2, and 100 run two chunks of 50, not 96 and 4 padded to
    96. Which cases a chunk holds depends on ``n`` and ``batch_size`` only, not on
    ``multiple``: a run resumed on another device count finds the same chunks.
    """
    chunks: list[Chunk] = []
    for (support, cam), g in df.groupby(["support", "cam_enabled"], sort=False):
        cases = g["case"].to_numpy()
        parts = np.array_split(cases, -(-len(cases) // batch_size))
        shape = -(-max(len(p) for p in parts) // multiple) * multiple
        for part in parts:
            chunks.append(Chunk(len(chunks), str(support), bool(cam), part, shape))
    return chunks


def simulated_rollouts(batch: int, devices: int = 1, cpu: bool = False) -> int:
    """Rollouts that a compiled call of ``batch`` rows simulates: on the CPU each device runs
    its share in blocks of ``rollout.CPU_BLOCK`` (the last block padded,
    ``rollout.vmap_blocks``), elsewhere the batch as it is."""
    if not cpu:
        return batch
    from cam_push.sim.rollout import CPU_BLOCK

    per = -(-batch // devices)
    if per > CPU_BLOCK:
        per = -(-per // CPU_BLOCK) * CPU_BLOCK
    return per * devices


def plant_variation(df: pd.DataFrame) -> bool:
    """Whether any rollout of ``df`` simulates a robot away from the nominal model (the
    controller keeps the nominal one: ``RolloutConfig.plant_variation``)."""
    return bool(((df["mass_scale"] != 1.0) | (df["friction"] != 1.0)).any())


class ChunkRunner:
    """Builds (once per static group) and runs the jitted, vmapped rollout of a chunk."""

    def __init__(
        self,
        horizon_s: float,
        plant_variation: bool,
        devices=None,
        joint_share: motion_opt.JointLimitShare | None = None,
    ):
        import jax

        self.horizon_s = horizon_s
        self.joint_share = joint_share  # None: the model's full limits (motion_opt.FULL_LIMITS)
        self.plant_variation = plant_variation
        self.devices = list(devices) if devices is not None else jax.local_devices()
        # (support, cam) -> (simulator, jitted chunk function, sharding); the function compiles
        # once per chunk shape, and plan_chunks gives a group one shape
        self._compiled: dict[tuple[str, bool], tuple] = {}

    def shape(self, chunk: Chunk) -> int:
        """Rows of ``chunk``'s compiled call: its planned batch, rounded up to a multiple of
        this runner's device count (so it shards evenly)."""
        n_dev = len(self.devices)
        return -(-max(chunk.batch, len(chunk.cases)) // n_dev) * n_dev

    def _get(self, support: str, cam: bool):
        import jax
        import jax.numpy as jnp

        from cam_push.control import motion_opt
        from cam_push.sim import rollout

        key = (support, cam)
        if key not in self._compiled:
            share = motion_opt.FULL_LIMITS if self.joint_share is None else self.joint_share
            rcfg = rollout.RolloutConfig(
                support=support,
                horizon_s=self.horizon_s,
                cam_enabled=cam,
                motion=motion_opt.MotionOptConfig(support=support, joint_share=share),
                plant_variation=self.plant_variation,
            )
            x64 = jax.config.jax_enable_x64
            sim = rollout.make_simulator(rcfg, dtype=jnp.float64 if x64 else jnp.float32)
            base = rollout.default_params(sim)

            def one(theta, push_p, plant, l_max):
                p = rollout.with_storage_bound(base._replace(push=push_p, plant=plant), l_max)
                res = sim.rollout(rollout.apply_design(sim, p, theta))
                return res.metrics, res.summary

            fn = rollout.vmap_blocks(one)  # blocks of rows on the CPU (see CPU_BLOCK)
            sharding = None
            if len(self.devices) > 1:
                from jax.sharding import Mesh, NamedSharding, PartitionSpec

                mesh = Mesh(np.array(self.devices), ("batch",))
                spec = PartitionSpec("batch")
                sharding = NamedSharding(mesh, spec)
                # shard_map, not the automatic partitioner: each device runs the single-device
                # program on its block of rollouts, with no collectives and nothing
                # re-partitioned. (A row's result still changes at round-off level, ~1e-14,
                # with the batch per device: kernels split their work by size.)
                fn = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
            self._compiled[key] = (sim, jax.jit(fn), sharding)
        return self._compiled[key]

    def run(self, df: pd.DataFrame, chunk: Chunk) -> pd.DataFrame:
        """Outcome columns for the rows ``chunk.cases`` of the expansion ``df``."""
        import jax
        import jax.numpy as jnp

        from cam_push.sim import push, rollout

        sim, fn, sharding = self._get(chunk.support, chunk.cam_enabled)
        rows = df.set_index("case").loc[chunk.cases]
        n = len(rows)
        pad = np.concatenate([np.arange(n), np.full(self.shape(chunk) - n, n - 1)])
        dt = sim.total_mass.dtype

        def col(name):
            return jnp.asarray(rows[name].to_numpy(np.float64)[pad], dt)

        theta = rollout.Design(
            alpha=jnp.stack([col(f"alpha_{a}") for a in AXES], axis=-1),
            beta=jnp.stack([col(f"beta_{a}") for a in AXES], axis=-1),
            kp=col("kp"),
            ql=col("ql"),
            qp=col("qp"),
            ka=col("ka"),
            mu=col("mu"),
        )
        push_p = push.PushParams(
            impulse_Ns=col("impulse_Ns"),
            direction_deg=col("direction_deg"),
            duration_s=col("duration_s"),
            start_s=col("start_s"),
            height_offset_m=col("height_offset_m") + col("push_height_offset_m"),
        )
        plant = rollout.PlantParams(mass_scale=col("mass_scale"), friction=col("friction"))
        l_max = jnp.stack([col(f"l_max_{a}") for a in AXES], axis=-1)  # 0: no bound
        args = (theta, push_p, plant, l_max)
        if sharding is not None:
            args = jax.device_put(args, sharding)
        m, s = jax.tree.map(np.asarray, fn(*args))
        return outcome_frame(m, s, n, chunk.cases, chunk.index)


_STATUS = {0: "recovered", 1: "fell", 2: "diverged", 3: "not_settled"}


def outcome_frame(m, s, n: int, cases: np.ndarray, chunk: int) -> pd.DataFrame:
    """The outcome columns of the first ``n`` rollouts of a batch (metrics ``m``, summary ``s``)."""
    from cam_push.sim.metrics import SLACK_NAMES

    status = m.status[:n].astype(np.int64)
    margin = m.margin[:n].astype(np.float64)
    fall = m.fall_time_s[:n].astype(np.float64)
    # Never count a non-finite rollout as recovered (metrics marks it diverged already; this
    # guards the table against any NaN that slipped past).
    bad = ~np.isfinite(margin)
    status = np.where(bad, 2, status)
    recovered = m.recovered[:n].astype(bool) & ~bad & (status == 0)
    out = {
        "case": cases,
        "recovered": recovered,
        "margin": margin,
        "status": pd.Categorical([_STATUS[int(k)] for k in status], categories=_STATUS.values()),
        # NaN (null in the parquet file) where the robot never fell, as null in summary.json
        "fall_time_s": np.where(np.isfinite(fall), fall, np.nan),
    }
    # Which criterion ended a run, or came closest: each slack's extreme over the horizon
    # (``metrics.slacks``; <= 0 violated), the capture slack and the leg torque reserve.
    for k, name in enumerate(SLACK_NAMES):
        out[f"slack_{name}"] = m.slacks[:n, k].astype(np.float64)
    out["capture_slack"] = m.capture[:n].astype(np.float64)
    out["torque_reserve"] = m.torque_reserve[:n].astype(np.float64)
    for k, a in enumerate(AXES):
        out[f"cam_peak_{a}_Nms"] = s.cam_peak[:n, k].astype(np.float64)
    out["hip_torque_peak_Nm"] = s.hip_torque_peak[:n].astype(np.float64)
    out["cop_margin_min_m"] = s.cop_margin_min[:n].astype(np.float64)
    out["joint_limit_usage_max"] = s.joint_limit_usage_max[:n].astype(np.float64)
    out["joint_speed_usage_max"] = s.joint_speed_usage_max[:n].astype(np.float64)
    out["opt_joint_usage_max"] = s.opt_joint_usage_max[:n].astype(np.float64)
    out["opt_speed_usage_max"] = s.opt_speed_usage_max[:n].astype(np.float64)
    out["chunk"] = np.full(n, chunk, np.int64)
    return pd.DataFrame(out)


# Chunk runners of this process, by (horizon, plant variation, devices, precision, joint
# limits): tracing and lowering the closed loop takes seconds even when the persistent cache
# then has the executable, so repeated sweeps in one process (notebooks, tests) reuse them.
_RUNNERS: dict[tuple, ChunkRunner] = {}


def runner_for(
    horizon_s: float,
    plant_variation: bool,
    devices=None,
    joint_share: motion_opt.JointLimitShare | None = None,
) -> ChunkRunner:
    """The (cached) ``ChunkRunner`` of these static settings; ``joint_share``: the shares of
    the joint limits eq. (17) uses (None: the full limits)."""
    import jax

    devs = tuple(devices) if devices is not None else tuple(jax.local_devices())
    key = (horizon_s, plant_variation, devs, _dtype_name(), joint_share)
    if key not in _RUNNERS:
        _RUNNERS[key] = ChunkRunner(horizon_s, plant_variation, devs, joint_share)
    return _RUNNERS[key]
