"""Closed-loop balancer acceptance (issue: balancer, push, rollout) on the CPU.

One compiled, vmapped 10 s rollout of three pushes in double support (0, 5 and 90 N s from
behind) serves every test here; a second one checks single support at rest.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog
from tolerances import FALL_TIME_ATOL, UPRIGHT_ATOL, UPRIGHT_RTOL, VERDICT_MARGIN

from cam_push import dynamics
from cam_push.control import wbc
from cam_push.robot import toro
from cam_push.sim import metrics, rollout
from cam_push.studies import simulate

IMPULSES = (0.0, 5.0, 90.0)


def _batch(sim, impulses):
    base = rollout.default_params(sim)
    b = len(impulses)
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), base)
    return params._replace(push=params.push._replace(impulse_Ns=jnp.asarray(impulses)))


@pytest.fixture(scope="module")
def double_support():
    sim = rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=10.0, record=True))
    res = rollout.batched(sim)(_batch(sim, IMPULSES))
    return sim, rollout.to_numpy(res)


def test_no_push_10s_recovered_without_drift(double_support):
    sim, res = double_support
    assert bool(res.metrics.recovered[0]) and res.metrics.status[0] == metrics.STATUS_RECOVERED
    com = res.record.com[0]
    drift = np.linalg.norm(com - com[0], axis=1).max()
    assert drift < 5e-3, drift
    # CoP of the measured contact forces inside the support area at every step
    poly = simulate.support_polygon(sim)
    cop = res.record.cop[0]
    # (from the first controlled tick: tick 0's contact forces are the keyframe's forward pass
    # with zero torques, before the controller has acted)
    assert np.all(res.record.contact_fz[0, 1:] > 0.5 * toro.PAPER_MASS_KG * 9.81)
    assert poly["x_min"] < cop[:, 0].min() and cop[:, 0].max() < poly["x_max"]
    assert poly["y_min"] < cop[:, 1].min() and cop[:, 1].max() < poly["y_max"]
    # the wrench QP converged at every tick
    assert np.all(res.record.qp_status[0] == 0)


def test_small_push_recovered_by_ankle_strategy(double_support):
    _, res = double_support
    assert bool(res.metrics.recovered[1]) and res.metrics.margin[1] > 0
    # the push did move the robot (a test that cannot fail would not)
    com_x = res.record.com[1, :, 0]
    assert com_x.max() - com_x[0] > 2e-3


def test_large_push_falls_with_lower_margin(double_support):
    _, res = double_support
    m = res.metrics
    assert not bool(m.recovered[2]) and m.status[2] == metrics.STATUS_FELL
    assert m.margin[2] < 0 < m.margin[1] < m.margin[0]
    assert 1.0 < m.fall_time_s[2] < 3.0  # the push starts at 1 s


def test_torque_reserve_is_that_of_the_leg_joints_recorded_torques(double_support):
    """metrics' leg torque reserve, from the applied torques of the recorded run: the actuators
    of toro.LEG_JOINTS found by name here, U_0 the first tick's usage."""
    import mujoco

    sim, res = double_support
    m = toro.load_model()
    joint_of = [
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(m.actuator_trnid[i, 0]))
        for i in range(m.nu)
    ]
    legs = [joint_of.index(n) for n in toro.LEG_JOINTS]
    assert tuple(legs) == sim.leg_actuators
    lim = m.actuator_ctrlrange[legs, 1]
    for k in (0, 1):
        tau = np.clip(res.record.tau[k][:, legs], -lim, lim)
        usage = np.max(np.abs(tau) / lim, axis=1)
        expect = (1.0 - usage.max()) / (1.0 - usage[0])
        assert res.metrics.torque_reserve[k] == pytest.approx(expect, rel=1e-9)
    assert 0.0 < res.metrics.torque_reserve[1] < res.metrics.torque_reserve[0] <= 1.0


def test_virtual_foot_torque_split(double_support):
    """Without commanded motion tau_hip = 0 and tau_v = tau_ankle (eqs. 19, 21)."""
    _, res = double_support
    assert np.abs(res.record.tau_hip).max() < 1e-9
    np.testing.assert_allclose(res.record.tau_v, res.record.tau_ankle, atol=1e-9)
    # a push from behind (+x) makes the ankle torque about y negative (CoP moves forward)
    assert res.record.tau_ankle[1, :, 1].min() < -10.0


def test_single_support_holds_stand_right():
    sim = rollout.make_simulator(rollout.RolloutConfig("single_right", horizon_s=2.0))
    res = rollout.to_numpy(jax.jit(sim.rollout)(rollout.default_params(sim)))
    assert bool(res.metrics.recovered) and res.metrics.margin > 0.5


def test_every_matmul_is_traced_at_full_precision():
    """On GPUs JAX would run float32 matmuls in TF32 by default (too coarse: rollouts fell on an
    H100 that recover on a CPU); the rollout traces every dot at HIGHEST precision."""
    sim = rollout.make_simulator(rollout.RolloutConfig(horizon_s=0.002, cam_enabled=True))
    text = jax.jit(sim.rollout).lower(rollout.default_params(sim)).as_text()
    n_dots = text.count("stablehlo.dot_general")
    assert n_dots > 50
    assert text.count("precision = [HIGHEST, HIGHEST]") == n_dots


def test_plant_variation_changes_the_physics_not_the_controller():
    """RolloutConfig.plant_variation: a slippery floor lets the same push slide the soles, a
    heavier robot sags under the nominal controller's gravity compensation; nominal PlantParams
    reproduce the run without plant variation."""
    cfg = rollout.RolloutConfig(horizon_s=0.6, plant_variation=True)
    sim = rollout.make_simulator(cfg)
    base = rollout.default_params(sim)
    push = base.push._replace(
        impulse_Ns=jnp.asarray(10.0), start_s=jnp.asarray(0.1), duration_s=jnp.asarray(0.1)
    )
    plants = rollout.PlantParams(
        mass_scale=jnp.asarray([1.0, 1.0, 1.5]), friction=jnp.asarray([1.0, 0.05, 1.0])
    )
    params = jax.vmap(lambda pl: base._replace(push=push, plant=pl))(plants)
    res = rollout.to_numpy(jax.jit(jax.vmap(sim.rollout))(params))
    slack = dict(zip(metrics.SLACK_NAMES, res.metrics.slacks.T, strict=True))
    nominal, slippery, heavy = 0, 1, 2
    assert bool(res.metrics.recovered[nominal])
    assert slack["sole_slide"][slippery] < slack["sole_slide"][nominal] - 0.3
    assert slack["pelvis_height"][heavy] < slack["pelvis_height"][nominal]
    # Without plant variation the same (nominal) run gives the same margin: another compiled
    # program (no plant model, no batch) of a push the robot rides out, so to round-off as
    # tests/tolerances.py bounds it.
    sim0 = rollout.make_simulator(rollout.RolloutConfig(horizon_s=0.6))
    p0 = rollout.default_params(sim0)._replace(push=push)
    m0 = rollout.to_numpy(jax.jit(sim0.rollout)(p0)).metrics.margin
    np.testing.assert_allclose(
        res.metrics.margin[nominal], m0, rtol=UPRIGHT_RTOL, atol=UPRIGHT_ATOL
    )


def test_vmap_blocks_matches_vmap():
    """Blocks of rows (the CPU's guard against the LAPACK-pool deadlock) change nothing."""

    def fn(x, t):
        return {"a": jnp.sin(x) * t[0], "b": x.sum() + t[1]}

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((7, 3)))
    t = (jnp.asarray(rng.standard_normal(7)), jnp.asarray(rng.standard_normal(7)))
    ref = jax.vmap(fn)(x, t)
    # Other programs than ref's (one jitted scan over blocks against op-by-op dispatch): sin
    # and the 3-term sum may round differently (fused or not, another summation order), by a
    # few eps of the terms' sizes (|x| < 4 here): 1e-14. A row in the wrong block or place is
    # off by O(1).
    for block in (None, 1, 3, 7, 16):
        out = jax.jit(rollout.vmap_blocks(fn, block))(x, t)
        np.testing.assert_allclose(out["a"], ref["a"], rtol=0, atol=1e-14)
        np.testing.assert_allclose(out["b"], ref["b"], rtol=0, atol=1e-14)
    # on the CPU backend the default runs blocks of CPU_BLOCK rows one after another
    big = jnp.zeros((3 * rollout.CPU_BLOCK + 1, 3))
    tb = (jnp.zeros(len(big)), jnp.zeros(len(big)))
    blocked = str(jax.make_jaxpr(rollout.vmap_blocks(fn))(big, tb))
    assert ("scan" in blocked) == (jax.default_backend() == "cpu")
    assert "scan" not in str(jax.make_jaxpr(rollout.vmap_blocks(fn))(x, t))


def test_make_simulator_float32_builds_without_truncation_warnings():
    """Under CAM_PUSH_PRECISION=float32 (JAX without x64) the default dtype is float32, with no
    "float64 ... will be truncated" warning per array (a fresh process: x64 is process-wide)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    code = (
        "import warnings; warnings.simplefilter('error', UserWarning)\n"
        "import jax; jax.config.update('jax_enable_x64', False)\n"
        # the persistent cache, as every command enables it: the float32 programs of the
        # simulator's set-up load instead of compiling
        "from cam_push._cache import enable_compilation_cache; enable_compilation_cache()\n"
        "from cam_push.sim import rollout\n"
        "sim = rollout.make_simulator(rollout.RolloutConfig())\n"
        "print(sim.total_mass.dtype, sim.limits.q_lo.dtype, sim.support_box.dtype)\n"
        # the design defaults and the tuner's final design (written to tuned.yaml every
        # iteration) ask for float64 too
        "import numpy as np; from cam_push.studies import tune\n"
        "d = rollout.default_design()\n"
        f"cfg = tune.load_tune_config({str(root / 'configs' / 'tune_quick.yaml')!r})\n"
        "theta = tune.final_theta(cfg, np.zeros(11))\n"
        "print(d.mu.dtype, theta.shape)\n"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_ENABLE_X64="0")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines()[-2].split() == ["float32", "float32", "float32"]
    assert out.stdout.splitlines()[-1].split() == ["float32", "(11,)"]


def test_freeze_qps_after_fall_keeps_the_verdict():
    """``freeze_qps_after_fall``: the same verdicts; every tick the same up to the fall; after it
    both QPs of the fallen rollout are ``SKIPPED`` (0 iterations) while the other keeps solving
    (CAM on, float64, a 5 and a 90 N s push at 0.05 s, 0.6 s)."""
    from cam_push import qp

    res = {}
    for freeze in (False, True):
        cfg = rollout.RolloutConfig(
            "double", horizon_s=0.6, cam_enabled=True, record=True, freeze_qps_after_fall=freeze
        )
        sim = rollout.make_simulator(cfg)
        p = _batch(sim, (5.0, 90.0))
        p = p._replace(push=p.push._replace(start_s=jnp.full(2, 0.05)))
        res[freeze] = rollout.to_numpy(rollout.batched(sim)(p))
    a, b = res[False], res[True]
    # Two compiled programs (the flag is traced into the QPs' ``active``), so what
    # tests/tolerances.py promises: the verdicts where the margins are far from 0, the fall
    # time to a tick, the ridden-out rollout to round-off. The fallen one's round-off grows
    # exponentially while it falls (a 4-ulp nudge of the push: 2e-6 m at the fall), so before
    # the fall it is compared to 1e-4, 50x that (measured, not derived: a fall has no bound);
    # after the fall the frozen QPs move it by far more (measured 0.4 m).
    fall = b.metrics.fall_time_s[1]
    assert a.metrics.status[1] == metrics.STATUS_FELL and fall < 0.5  # measured 0.40 s
    assert not np.isfinite(a.metrics.fall_time_s[0])
    assert np.all(np.abs(a.metrics.margin) > VERDICT_MARGIN), a.metrics.margin
    for name in ("recovered", "status"):
        np.testing.assert_array_equal(getattr(b.metrics, name), getattr(a.metrics, name))
    np.testing.assert_allclose(
        b.metrics.fall_time_s[1], a.metrics.fall_time_s[1], rtol=0, atol=FALL_TIME_ATOL
    )
    assert not np.isfinite(b.metrics.fall_time_s[0])
    np.testing.assert_allclose(
        b.record.qpos[0], a.record.qpos[0], rtol=UPRIGHT_RTOL, atol=UPRIGHT_ATOL
    )
    t = b.record.t[1]
    dt = float(sim.mx.opt.timestep)
    # the frozen program's own fall time: the flag acts one tick later
    before, after = t <= fall + 0.5 * dt, t > fall + 0.5 * dt
    np.testing.assert_allclose(b.record.qpos[1][before], a.record.qpos[1][before], atol=1e-4)
    assert after.sum() >= 50
    assert np.all(b.record.qp_status[1][after] == qp.SKIPPED)
    assert np.all(b.record.qp_iterations[1][after] == 0)
    assert np.all(b.record.motion_qp_iterations[1][after] == 0)
    assert not np.any(b.record.qp_status[1][before] == qp.SKIPPED)
    assert not np.any(b.record.qp_status[0] == qp.SKIPPED)
    # without it the fallen robot's wrench QP works hard after the fall (why the option exists)
    assert a.record.qp_iterations[1][after].max() > 25
    assert np.abs(b.record.qpos[1][after] - a.record.qpos[1][after]).max() > 1e-2


@pytest.fixture(scope="module")
def standing():
    """The double-support simulator and its keyframe's centroidal frame."""
    sim = rollout.make_simulator(rollout.RolloutConfig("double"))
    return sim, dynamics.centroidal_frame(sim.mx, sim.dx0, sim.idx)


def _contact_lp(frame, bal, objective, eq_row, eq_value):
    """The largest ``objective @ w`` over the 12 sole-wrench variables that the wrench QP's
    double-support contact rows allow (``wbc._constraint_rows``, two-sided rows split) with
    ``eq_row @ w = eq_value``; scipy's linprog."""
    A, lo, hi = (np.asarray(a) for a in wbc._constraint_rows(frame, bal, (True, True)))
    fin = np.isfinite(lo)
    lp = linprog(
        -objective,
        A_ub=np.vstack([A, -A[fin]]),
        b_ub=np.concatenate([hi, -lo[fin]]),
        A_eq=eq_row[None, :],
        b_eq=[eq_value],
        bounds=[(None, None)] * 12,
    )
    assert lp.status == 0
    return -lp.fun


@pytest.mark.parametrize("fz_min", [10.0, 38.9, 150.0])
def test_virtual_foot_box_is_the_wrench_qps_reach(standing, fz_min):
    """Eq. (22)'s lateral CoP limit (``Simulator.virtual_foot_box``) is the largest roll torque
    per newton that the wrench QP's contact rows allow with ``f_vz`` in all: a linear program
    over the 12 sole-wrench variables, maximizing ``tau_x`` about the virtual foot."""
    sim, frame = standing
    bal = rollout.default_params(sim).balancer._replace(fz_min=jnp.asarray(fz_min))
    soles = np.asarray(frame.sole_pos)
    dy = soles[:, 1] - soles.mean(axis=0)[1]
    f_vz = float(sim.weight)
    # tau_x about the virtual foot = sum_i t_x,i + dy_i f_z,i (the soles lie in its plane)
    c = np.zeros(12)
    for i in range(2):
        c[6 * i + 3], c[6 * i + 2] = 1.0, dy[i]
    eq = np.zeros(12)
    eq[2] = eq[8] = 1.0
    tau_x = _contact_lp(frame, bal, c, eq, f_vz)
    box = np.asarray(sim.virtual_foot_box(bal, jnp.asarray(f_vz)))
    np.testing.assert_allclose(box[1, 1] * f_vz, tau_x, rtol=1e-6)
    np.testing.assert_allclose(box[0, 1], -box[1, 1])


@pytest.mark.parametrize("mu", [0.5, 1.2])
def test_wrench_qps_friction_rows_lie_inside_coulombs_cone(standing, mu):
    """Every sole force the wrench QP's rows allow obeys Coulomb's law with its ``mu``,
    ``|f_t| <= mu f_z``, and the pyramid touches the cone (on its edges): the largest tangential
    force along each horizontal direction, a linear program at a fixed normal force."""
    sim, frame = standing
    bal = rollout.default_params(sim).balancer._replace(mu=jnp.asarray(mu))
    rot = np.asarray(frame.sole_rot[0])
    fz = 300.0
    eq = np.zeros(12)
    eq[:3] = rot[:, 2]  # the right sole's normal force (sole z-axis)
    reach = []
    for phi in np.radians(np.arange(0.0, 360.0, 15.0)):
        c = np.zeros(12)
        c[:3] = rot @ np.array([np.cos(phi), np.sin(phi), 0.0])  # a tangential direction, world
        reach.append(_contact_lp(frame, bal, c, eq, fz))
    reach = np.asarray(reach)
    assert reach.max() <= mu * fz * (1 + 1e-9)
    np.testing.assert_allclose(reach.max(), mu * fz, rtol=1e-9)  # on the pyramid's edges
    np.testing.assert_allclose(reach.min(), mu * fz / np.sqrt(2.0), rtol=1e-9)  # along its faces
