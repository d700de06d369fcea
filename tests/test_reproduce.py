"""`cam-push reproduce`: the run configurations are the paper's, phase boundaries are extracted
right, the plots render from Record-like data, and a short exp1-like closed loop goes through
phases 1, 2 and 3 on the y axis."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cam_push import cli
from cam_push.sim import metrics, rollout
from cam_push.studies import reproduce


def test_paper_push_parameters():
    # Sec. III-C: 12 N s from behind at t = 1 s, double support (duration: our 0.1 s choice).
    f = reproduce.FIG3
    assert (f.support, f.impulse_Ns, f.direction_deg, f.start_s) == ("double", 12.0, 0.0, 1.0)
    assert f.duration_s == pytest.approx(0.1)
    # Sec. IV-B: 65 N peak for 18 N s; 75 N peak for 22.5 N s from the front on the right leg.
    e1, e2 = reproduce.EXP1, reproduce.EXP2
    assert (e1.support, e1.direction_deg) == ("double", 0.0)
    assert e1.duration_s == pytest.approx(0.435, abs=5e-4) and e1.peak_N == pytest.approx(65.0)
    assert (e2.support, e2.direction_deg) == ("single_right", 180.0)
    assert e2.duration_s == pytest.approx(0.471, abs=5e-4) and e2.peak_N == pytest.approx(75.0)
    assert reproduce.push_duration(12.0, 12.0 * math.pi / 0.2) == pytest.approx(0.1)
    assert reproduce.FIG3_ALPHAS == (0.7, 0.8, 0.9)
    assert reproduce.FIG3_BETAS == (0.3, 0.4, 0.5)
    s = reproduce.FIG3_QL_SCALES
    assert s[0] > s[1] > s[2] and s[1] == 1.0  # Q_l,1 > Q_l,2 > Q_l,3 around the default


@pytest.fixture(scope="module")
def sim_ds():
    return rollout.make_simulator(
        rollout.RolloutConfig("double", horizon_s=4.0, cam_enabled=True, record=True)
    )


def test_fig3_batch_sets_only_the_y_axis(sim_ds):
    variants = reproduce.fig3_variants()
    assert len(variants) == len(set(variants)) == 7  # base shared by (b), (c), (d)
    p = reproduce.fig3_params(sim_ds, variants)
    base = rollout.default_params(sim_ds)
    alpha, beta = np.asarray(p.cam.alpha), np.asarray(p.cam.beta)
    assert alpha.shape == beta.shape == (7, 3)
    np.testing.assert_allclose(alpha[:, 1], [v.alpha_y for v in variants])
    np.testing.assert_allclose(beta[:, 1], [v.beta_y for v in variants])
    np.testing.assert_allclose(alpha[:, [0, 2]], 0.9)
    np.testing.assert_allclose(beta[:, [0, 2]], 0.4)
    ql = np.asarray(p.motion.ql)
    np.testing.assert_allclose(ql, np.outer([v.ql_scale for v in variants], base.motion.ql))
    pp = jax.tree.map(np.asarray, p.push)
    np.testing.assert_allclose(pp.impulse_Ns, 12.0)
    np.testing.assert_allclose(pp.duration_s, 0.1)
    np.testing.assert_allclose(pp.start_s, 1.0)
    np.testing.assert_allclose(pp.direction_deg, 0.0)


def test_phase_boundaries_and_sequence():
    phase = np.array([0, 0, 1, 1, 1, 2, 2, 3, 3, 0, 0, 1, 2, 3, 3])
    t = np.arange(phase.size) * 0.5
    assert reproduce.phase_boundaries(t, phase) == [
        (1.0, 1),
        (2.5, 2),
        (3.5, 3),
        (5.5, 1),
        (6.0, 2),
        (6.5, 3),
    ]
    assert reproduce.phase_sequence(phase) == [0, 1, 2, 3, 0, 1, 2, 3]
    assert reproduce.phase_boundaries(t, np.zeros_like(phase)) == []
    assert reproduce.phase_sequence(np.zeros(0, int)) == []


def _fake_record(n=400, dt=0.01, k=12):
    t = np.arange(n) * dt
    ph = np.zeros((n, 3), int)
    ph[100:150, 1], ph[150:250, 1], ph[250:350, 1] = 1, 2, 3
    bump = np.exp(-(((t - 1.5) / 0.3) ** 2))
    z3 = np.zeros((n, 3))
    l = z3.copy()
    l[:, 1] = 3 * bump
    tau = z3.copy()
    tau[:, 1] = -60 * bump
    lim = np.ones((n, 3)) * 70
    return SimpleNamespace(
        t=t,
        phase=ph,
        l_ref=l,
        l_cmd=0.9 * l,
        cam=0.8 * l,
        tau_ankle=tau,
        tau_hip=-0.3 * tau,
        tau_v=0.7 * tau,
        tau_min=-lim,
        tau_max=lim,
        cop=np.zeros((n, 2)),
        com=np.zeros((n, 3)),
        xdot_opt=np.zeros((n, k)),
        xdot_lo=-np.ones((n, k)),
        xdot_hi=np.ones((n, k)),
    )


def test_plots_render_from_synthetic_records(tmp_path):
    rec = _fake_record()
    variants = reproduce.fig3_variants()
    recs = {v: rec for v in variants}
    exp = reproduce.FIG3
    reproduce.plot_fig3(rec.t, recs, variants, exp, str(tmp_path / "f3.png"), "title")
    poly = {"x_min": -0.1, "x_max": 0.1, "y_min": -0.2, "y_max": 0.2}
    reproduce.plot_exp(rec.t, rec, reproduce.EXP1, poly, str(tmp_path / "e1.png"), "title")
    series = [
        dict(
            name="hip",
            unit_v="rad/s",
            unit_x="rad",
            v=np.zeros(rec.t.size),
            v_lo=-np.ones(rec.t.size),
            v_hi=np.ones(rec.t.size),
            cmd=np.zeros(rec.t.size),
            meas=np.zeros(rec.t.size),
            lim=(-0.35, 0.35),
        )
    ]
    reproduce.plot_exp_dof(rec.t, series, rec.phase[:, 1], reproduce.EXP1, str(tmp_path / "d.png"))
    for name in ("f3.png", "e1.png", "d.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_cli_rejects_unknown_target(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["reproduce", "fig9", "--out", "x"])
    assert e.value.code == 2


def _posture_error(sim, qpos) -> float:
    """rad: the larger of the hip's orientation error (the angle of q0^-1 q) and the optimized
    joints' largest deviation from the keyframe."""
    q0 = np.asarray(sim.dx0.qpos)
    joints = np.array(sim.idx.joint_qpos)[np.array(sim.layout.joint_slots)]
    hip = 2 * np.arccos(min(1.0, abs(float(np.dot(qpos[3:7], q0[3:7])))))
    return max(hip, float(np.abs(qpos[joints] - q0[joints]).max()))


def _posture_after_phase_3(sim, rec, delay_s: float = 1.5) -> float:
    """The posture error ``delay_s`` after phase 3 starts (y axis)."""
    starts = reproduce.phase_boundaries(rec.t, rec.phase[:, 1])
    t3 = next(t for t, ph in starts if ph == 3)
    k = int(np.searchsorted(rec.t, t3 + delay_s))
    assert k < len(rec.t), "the horizon ends too early"
    return _posture_error(sim, rec.qpos[k])


def test_short_exp1_goes_through_phases_1_2_3(sim_ds):
    """The paper's experiment #1 push (65 N peak, 18 N s from behind), 4 s horizon: phases
    1, 2, 3, and in phase 3 the posture task takes over: 1.5 s after phase 3 starts, the hip
    orientation and the optimized joints are back within 0.02 rad of the reference."""
    p = reproduce.exp_params(sim_ds, reproduce.EXP1)
    res = rollout.to_numpy(jax.jit(sim_ds.rollout)(p))
    seq = reproduce.phase_sequence(res.record.phase[:, 1])
    assert seq[:4] == [0, 1, 2, 3], seq
    starts = reproduce.phase_boundaries(res.record.t, res.record.phase[:, 1])
    t1 = starts[0][0]
    assert 1.0 <= t1 < 1.0 + reproduce.EXP1.duration_s  # phase 1 starts during the push
    s = reproduce.summarize(reproduce.EXP1, res.metrics, res.record)
    assert s["phase_sequence"]["y"] == seq
    assert s["peak_abs_cam_Nms"]["l_ref"]["y"] > 0.5  # asked for CAM (0.78 N m s measured)
    assert _posture_after_phase_3(sim_ds, res.record) <= 0.02
    # The optimized joints' measured peaks (RolloutSummary) against the record; their position
    # and velocity limits are never exceeded.
    slots = np.array(sim_ds.layout.joint_slots)
    lim = jax.tree.map(np.asarray, sim_ds.limits)
    q = res.record.qpos[:, np.array(sim_ds.idx.joint_qpos)[slots]]
    qd = res.record.qvel[:, np.array(sim_ds.idx.joint_dofs)[slots]]
    mid, half = 0.5 * (lim.q_hi + lim.q_lo), 0.5 * (lim.q_hi - lim.q_lo)
    usage = np.abs(q - mid) / half
    speed = np.abs(qd) / lim.qd_max
    # the record holds the state at each step's start; the summary folds the same states
    assert float(res.summary.opt_joint_usage_max) == pytest.approx(usage.max(), rel=1e-9)
    assert float(res.summary.opt_speed_usage_max) == pytest.approx(speed.max(), rel=1e-9)
    assert 0.01 < speed.max() <= 1.0 and usage.max() <= 1.0  # measured 0.027: exp1 moves little


def test_the_hip_strategy_survives_a_push_from_behind_the_balancer_alone_does_not():
    """docs/cam.md: 28 N s (0.1 s) from behind, double support, the paper's generator (alpha
    0.9, beta 0.4, no storage bound): the plain balancer falls (its I* is 26.0 N s), the hip
    strategy recovers (30.0 N s). In the recovered run the knees reach their range (the leg rows
    let them approach it; the impedance tracking carries them 0.3 % of the half-range past it,
    docs/cam.md, "Joint limits in recovered runs")."""
    off, on = (
        rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=2.5, cam_enabled=c))
        for c in (False, True)
    )
    outs = []
    for sim in (off, on):
        base = rollout.default_params(sim)
        p = base._replace(push=base.push._replace(impulse_Ns=jnp.asarray(28.0)))
        outs.append(rollout.to_numpy(jax.jit(sim.rollout)(p)))
    assert int(outs[0].metrics.status) == metrics.STATUS_FELL
    assert bool(outs[1].metrics.recovered)
    assert float(outs[1].summary.cam_peak[1]) > 3.0  # the trunk and arms made CAM
    assert float(outs[1].summary.joint_limit_usage_max) <= 1.01


def test_storage_bound_ends_phase_1_at_the_bound(sim_ds):
    """The storage bound (not in the paper): with ``l_max = 4 N m s`` phase 1 of a 28 N s
    push from behind ends where |l_ref| reaches 4 N m s, and the paper's generator (no bound)
    goes beyond it."""
    base = rollout.default_params(sim_ds)
    p = base._replace(
        push=base.push._replace(impulse_Ns=jnp.asarray(28.0, base.push.start_s.dtype))
    )
    run = jax.jit(sim_ds.rollout)
    paper = rollout.to_numpy(run(p))
    bounded = rollout.to_numpy(run(rollout.with_storage_bound(p, 4.0)))
    in1 = bounded.record.phase[:, 1] == 1
    assert np.abs(bounded.record.l_ref[in1, 1]).max() == pytest.approx(4.0, rel=1e-12)
    assert np.abs(paper.record.l_ref[paper.record.phase[:, 1] == 1, 1]).max() > 4.5
