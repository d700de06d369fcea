"""Unit tests of the CAM motion optimization ``motion_opt.step`` (paper Sec. III-A, eqs. 13-17).

Inputs come from the real TORO model at the ``stand`` keyframe, built the way
``rollout.make_simulator`` builds them. One jitted ``step`` and one jitted multi-tick scan (both
module-scoped, fixed shapes) serve every test; the expected values are computed independently in
numpy from ``PaperDynamics.a_bar`` and the parameters.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cam_push import dynamics
from cam_push.control import motion_opt
from cam_push.robot import toro
from cam_push.sim import rollout

DT = 1e-3
QPOS = jnp.asarray(toro.keyframe_qpos(toro.load_model(), "stand"))  # the measured state: stand
N_HOLD = 1500  # ticks of constant large l_ref in the scan, then as many with l_ref = 0
L_SMALL = np.array([0.01, -0.02, 0.015])  # N m s: keeps every bound of the box inactive
L_LARGE = np.array([30.0, 30.0, 30.0])  # N m s: far beyond what the adjusted DoF can produce


class Setup(NamedTuple):
    sim: rollout.Simulator
    m: mujoco.MjModel
    pd: dynamics.PaperDynamics
    cfg: motion_opt.MotionOptConfig
    params: motion_opt.MotionOptParams
    state0: motion_opt.MotionOptState


@pytest.fixture(scope="module")
def setup() -> Setup:
    # The paper's box QP (15), (17): these tests check eq. (13)-(17) themselves; the leg rows
    # (17') have their own tests below.
    cfg = motion_opt.MotionOptConfig("double", leg_limits=False)
    sim = rollout.make_simulator(rollout.RolloutConfig("double", horizon_s=0.01, motion=cfg))
    frame = dynamics.centroidal_frame(sim.mx, sim.dx0, sim.idx)
    pd = dynamics.paper_dynamics(frame, dynamics.inertia_matrix(sim.mx, sim.dx0), sim.idx)
    return Setup(
        sim=sim,
        m=toro.load_model(),
        pd=pd,
        cfg=cfg,
        params=motion_opt.default_params(sim.layout),
        state0=motion_opt.init_state(sim.cmd, sim.layout, cfg),
    )


@pytest.fixture(scope="module")
def jstep(setup):
    """``step`` with the static inputs closed over: ``(params, state, l_ref) -> (state, cmd, out)``.

    The pd and reference at ``stand`` are constants of the compiled function."""
    s = setup

    def f(params, state, l_ref):
        return motion_opt.step(
            params, s.cfg, s.sim.layout, s.sim.limits, state, s.pd, s.sim.cmd, l_ref, DT, QPOS
        )

    f_jit = jax.jit(f)
    dev = jax.devices()[0]

    def call(params, state, l_ref):
        # Commit every input to one device: a mix of committed (from the simulator) and
        # uncommitted arrays would be a new sharding signature, i.e. a recompile.
        return f_jit(*jax.device_put((params, state, l_ref), dev))

    return call


# --- independent numpy references --------------------------------------------------------------


def _np(x):
    return np.asarray(x, dtype=np.float64)


def _orientation_error(rot, rot_ref):
    e = rot_ref.T @ rot
    return rot_ref @ (0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]]))


def _posture_deviation(s: Setup, state) -> np.ndarray:
    """``x_a^ref - x_a^opt`` of eq. (16): hip orientation error (world) and joint offsets."""
    lay = s.sim.layout
    q_ref = _np(s.sim.cmd.q_free)[np.array(lay.joint_free_slots)]
    e_hip = _orientation_error(_np(state.rot_base), _np(s.sim.cmd.rot_base))
    return np.concatenate([-e_hip, q_ref - _np(state.q_joints)])


def _closed_form(s: Setup, params, state, l_ref) -> np.ndarray:
    """Unconstrained minimizer of eq. (13):
    ``x = (A_a' Q_l A_a + Q_p)^-1 (A_a' Q_l (l_ref - A_u xdot_u^ref) + Q_p xdot_d)``."""
    lay = s.sim.layout
    a_bar = _np(s.pd.a_bar)
    a_a, a_u = a_bar[:, list(lay.task)], a_bar[:, list(lay.unchanged)]
    xdot_ref = _np(s.sim.cmd.xdot)
    ql, qp = np.diag(_np(params.ql)), np.diag(_np(params.qp))
    xdot_d = xdot_ref[list(lay.task)] + _np(params.kp) * _posture_deviation(s, state)
    target = np.asarray(l_ref) - a_u @ xdot_ref[list(lay.unchanged)]
    return np.linalg.solve(a_a.T @ ql @ a_a + qp, a_a.T @ ql @ target + qp @ xdot_d)


def _v_max(s: Setup) -> np.ndarray:
    return np.concatenate([_np(s.sim.limits.hip_rate), _np(s.sim.limits.qd_max)])


def _acc_max(s: Setup) -> np.ndarray:
    nj = len(s.sim.layout.joint_slots)
    return np.concatenate([np.full(3, s.cfg.hip_accel_max), np.full(nj, s.cfg.joint_accel_max)])


def _offset_state(s: Setup) -> motion_opt.MotionOptState:
    """Posture slightly off the reference (hip rotated, joints offset), at rest."""
    rot = Rotation.from_rotvec([0.004, -0.003, 0.002]).as_matrix() @ _np(s.sim.cmd.rot_base)
    dq = 0.004 * np.sin(np.arange(len(s.sim.layout.joint_slots)) + 1.0)
    return s.state0._replace(
        rot_base=jnp.asarray(rot), q_joints=s.state0.q_joints + jnp.asarray(dq)
    )


def _varied_params(s: Setup) -> motion_opt.MotionOptParams:
    k = len(s.sim.layout.task)
    return s.params._replace(kp=jnp.asarray(1.5 + 0.1 * np.arange(k)))


# --- layout -------------------------------------------------------------------------------------


@pytest.mark.parametrize("support", ["double", "single_right"])
def test_layout_maps_adjusted_dof_to_eq2_positions(setup, support):
    s, m = setup, setup.m
    idx = s.sim.idx
    lay = motion_opt.layout(m, idx, support)
    names = (
        *toro.JOINT_GROUPS["waist"],
        *toro.JOINT_GROUPS["right_arm"][:4],
        *toro.JOINT_GROUPS["left_arm"][:4],
    )
    n_swing = 3 if support == "single_right" else 0
    assert len(lay.task) == 12 + n_swing == (12 if support == "double" else 15)
    assert lay.n_hip == 3 and lay.n_swing == n_swing
    assert sorted(lay.task + lay.unchanged) == list(range(idx.nv))
    assert list(lay.unchanged) == sorted(lay.unchanged)
    # eq. (2): xdot = (xdot_c 0:3, w_b 3:6, nu_r 6:12, nu_l 12:18, qdot_f 18:)
    assert lay.task[:3] == (3, 4, 5)
    dofs = [int(m.jnt_dofadr[m.joint(n).id]) for n in names]
    assert list(lay.task[3:12]) == [18 + idx.free_dofs.index(d) for d in dofs]
    if n_swing:
        assert lay.task[12:] == (12, 13, 14)  # translational part of nu_l
    # the motor slots drive exactly these joints
    act_joint = [m.joint(int(m.actuator_trnid[a, 0])).name for a in lay.joint_slots]
    assert tuple(act_joint) == names
    assert np.array_equal(np.array(idx.free_dofs)[list(lay.joint_free_slots)], dofs)

    # The task Jacobian J_x (xdot = J_x qvel) confirms what each position measures.
    jx = _np(s.pd.task_jac_qvel)
    rb = _np(s.sim.cmd.rot_base)
    np.testing.assert_allclose(jx[3:6, 3:6], rb, atol=1e-12)  # w_b = R_b w_b^B
    assert np.abs(np.delete(jx[3:6], [3, 4, 5], axis=1)).max() == 0.0
    for pos, d in zip(lay.task[3:12], dofs, strict=True):
        np.testing.assert_array_equal(jx[pos], np.eye(idx.nv)[d])
    if n_swing:
        left = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, toro.SOLE_SITES[1])
        assert idx.sole_sites[1] == left
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
        mujoco.mj_forward(m, d)
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, left)
        np.testing.assert_allclose(jx[list(lay.task[12:])], jp, atol=1e-10)

    # Joint limits of the adjusted joints, model order.
    lim = motion_opt.motion_limits(m, lay, motion_opt.MotionOptConfig(support))
    ids = [m.joint(n).id for n in names]
    np.testing.assert_array_equal(_np(lim.q_lo), m.jnt_range[ids, 0])
    np.testing.assert_array_equal(_np(lim.q_hi), m.jnt_range[ids, 1])
    np.testing.assert_array_equal(_np(lim.qd_max), toro.velocity_limits(m)[list(lay.joint_slots)])


# --- one tick -----------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["at_reference", "offset_posture"])
def test_inactive_box_equals_closed_form_least_squares(setup, jstep, case):
    s = setup
    if case == "at_reference":
        params, state = s.params, s.state0
    else:
        params, state = _varied_params(s), _offset_state(s)
    _, cmd, out = jstep(params, state, jnp.asarray(L_SMALL))
    x = _np(out.xdot_opt)
    lo, hi = _np(out.xdot_lo), _np(out.xdot_hi)
    assert int(out.qp_status) == 0
    # the box really is inactive (a clipped answer would not test eq. 13)
    assert np.all(lo + 1e-3 < x) and np.all(x < hi - 1e-3), (lo, x, hi)
    expected = _closed_form(s, params, state, L_SMALL)
    assert np.abs(expected).max() > 1e-3  # not trivially zero
    rel = np.linalg.norm(x - expected) / np.linalg.norm(expected)
    assert rel <= 1e-6, rel
    # commanded CAM (eq. 12): l_cmd = A_a xdot_a + A_u xdot_u^ref (the latter is 0 here)
    a_a = _np(s.pd.a_bar)[:, list(s.sim.layout.task)]
    np.testing.assert_allclose(_np(out.l_cmd), a_a @ x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(_np(out.l_cmd), a_a @ expected, rtol=1e-6, atol=0)
    # the command carries the optimized velocities at the task positions, zeros elsewhere
    xd = _np(cmd.xdot)
    np.testing.assert_array_equal(xd[list(s.sim.layout.task)], x)
    assert np.all(xd[list(s.sim.layout.unchanged)] == 0.0)


def _moving_state(s: Setup) -> motion_opt.MotionOptState:
    """Already moving (the acceleration box is centred on this xdot), near some joint limits."""
    lim = s.sim.limits
    q = s.state0.q_joints.at[4].set(lim.q_hi[4] - 0.02).at[2].set(lim.q_lo[2] + 0.01)
    # (the joints at slots 4 and 2 sit at task positions 7 and 5, moving towards their limits)
    xdot = jnp.asarray([1.0, -0.5, 0.8, 0.3, -0.2, -0.1, 0.4, 0.2, 0.2, -0.3, 0.1, -0.25])
    return s.state0._replace(q_joints=q, xdot=xdot)


@pytest.mark.parametrize("case", ["at_rest", "moving"])
def test_large_l_ref_respects_box_velocity_and_acceleration_limits(setup, jstep, case):
    s = setup
    state = s.state0 if case == "at_rest" else _moving_state(s)
    _, _, out = jstep(s.params, state, jnp.asarray(L_LARGE))
    x, lo, hi = _np(out.xdot_opt), _np(out.xdot_lo), _np(out.xdot_hi)
    assert np.all(lo <= x) and np.all(x <= hi)
    assert np.all(np.abs(x) <= _v_max(s) + 1e-12)
    assert np.all(np.abs(x - _np(state.xdot)) <= _acc_max(s) * DT + 1e-12)
    # The bounds are eq. (17) intersected with the acceleration box, recomputed here.
    lim = s.sim.limits
    ka = _np(s.params.ka)
    e_hip = _orientation_error(_np(state.rot_base), _np(s.sim.cmd.rot_base))
    q = _np(state.q_joints)
    lo17 = np.maximum(ka * np.r_[_np(lim.hip_lo) - e_hip, _np(lim.q_lo) - q], -_v_max(s))
    hi17 = np.minimum(ka * np.r_[_np(lim.hip_hi) - e_hip, _np(lim.q_hi) - q], _v_max(s))
    lo17 = np.minimum(lo17, hi17)
    a_lo, a_hi = _np(state.xdot) - _acc_max(s) * DT, _np(state.xdot) + _acc_max(s) * DT
    np.testing.assert_allclose(lo, np.clip(lo17, a_lo, a_hi), rtol=0, atol=1e-14)
    np.testing.assert_allclose(hi, np.clip(hi17, a_lo, a_hi), rtol=0, atol=1e-14)
    # the CAM demand is out of reach: the QP hits its box somewhere
    assert np.any(np.isclose(x, lo, rtol=0, atol=1e-9) | np.isclose(x, hi, rtol=0, atol=1e-9))
    if case == "moving":  # near a limit, the K_a term of eq. (17) sets the box edge
        assert hi[3 + 4] == pytest.approx(ka[3 + 4] * 0.02, abs=1e-12)
        assert lo[3 + 2] == pytest.approx(-ka[3 + 2] * 0.01, abs=1e-12)


def test_integration_of_positions_and_hip_rotation(setup, jstep):
    s = setup
    state = _moving_state(s)
    new, cmd, out = jstep(s.params, state, jnp.asarray(L_LARGE))
    x = _np(out.xdot_opt)
    w = x[:3]
    assert np.linalg.norm(w) > 0.5  # a rotation that is not vanishingly small
    lay = s.sim.layout
    np.testing.assert_allclose(
        _np(new.q_joints), _np(state.q_joints) + DT * x[3:], rtol=0, atol=1e-15
    )
    r0, r1 = _np(state.rot_base), _np(new.rot_base)
    np.testing.assert_allclose(r1 @ r1.T, np.eye(3), rtol=0, atol=1e-12)
    assert np.linalg.det(r1) == pytest.approx(1.0, abs=1e-12)
    rel_rot = Rotation.from_matrix(r1 @ r0.T)
    assert rel_rot.magnitude() == pytest.approx(np.linalg.norm(w) * DT, rel=1e-9)
    # world-frame angular velocity: R1 = exp(skew(w dt)) R0
    np.testing.assert_allclose(rel_rot.as_rotvec(), w * DT, rtol=1e-9, atol=1e-15)
    # the command: integrated positions, optimized velocities, numerical accelerations
    np.testing.assert_array_equal(_np(new.xdot), x)
    np.testing.assert_array_equal(_np(cmd.rot_base), r1)
    np.testing.assert_array_equal(_np(cmd.q_free)[list(lay.joint_free_slots)], _np(new.q_joints))
    np.testing.assert_allclose(
        _np(cmd.xddot)[list(lay.task)], (x - _np(state.xdot)) / DT, rtol=1e-12, atol=1e-9
    )


def test_jvp_wrt_kp_matches_finite_difference(setup, jstep):
    s = setup
    params, state = _varied_params(s), _offset_state(s)
    l_ref = jnp.asarray(L_SMALL)

    def xdot_of(kp):
        return jstep(params._replace(kp=kp), state, l_ref)[2].xdot_opt

    kp = params.kp
    dkp = jnp.asarray(np.cos(np.arange(kp.shape[0]) * 0.7))
    _, jv = jax.jvp(xdot_of, (kp,), (dkp,))
    jv = _np(jv)
    assert np.all(np.isfinite(jv)) and np.linalg.norm(jv) > 1e-4
    h = 1e-4
    fd = (_np(xdot_of(kp + h * dkp)) - _np(xdot_of(kp - h * dkp))) / (2 * h)
    assert np.linalg.norm(jv - fd) <= 1e-4 * np.linalg.norm(fd), (jv, fd)
    # analytic: d x / d kp = (A_a' Q_l A_a + Q_p)^-1 Q_p diag(x_ref - x_opt) dkp
    a_a = _np(s.pd.a_bar)[:, list(s.sim.layout.task)]
    big_p = a_a.T @ np.diag(_np(params.ql)) @ a_a + np.diag(_np(params.qp))
    dev = _posture_deviation(s, state)
    analytic = np.linalg.solve(big_p, _np(params.qp) * dev * _np(dkp))
    np.testing.assert_allclose(jv, analytic, rtol=1e-6, atol=1e-6 * np.abs(analytic).max())


# --- many ticks ---------------------------------------------------------------------------------


class Trace(NamedTuple):
    q: np.ndarray  # (T, k_j) joint positions after each tick
    e_hip: np.ndarray  # (T, 3) hip orientation error after each tick
    xdot: np.ndarray  # (T, k)
    xdot_prev: np.ndarray  # (T, k) the state's xdot before the tick
    lo: np.ndarray  # (T, k)
    hi: np.ndarray  # (T, k)
    status: np.ndarray  # (T,)


def _cam_dominated(s: Setup) -> motion_opt.MotionOptParams:
    """The default weights with ``Q_l = 1`` (100 x the default): the CAM task dominates the
    posture task, so that a large ``l_ref`` drives the joints into their limits."""
    return s.params._replace(ql=jnp.ones(3))


@pytest.fixture(scope="module")
def trace(setup) -> Trace:
    """``N_HOLD`` ticks of ``L_LARGE``, then ``N_HOLD`` of l_ref = 0 (pd held at stand), with
    ``_cam_dominated`` weights."""
    s = setup
    l_refs = np.zeros((2 * N_HOLD, 3))
    l_refs[:N_HOLD] = L_LARGE

    @jax.jit
    def run(params, state0, l_refs):
        def body(state, l_ref):
            new, _, out = motion_opt.step(
                params, s.cfg, s.sim.layout, s.sim.limits, state, s.pd, s.sim.cmd, l_ref, DT, QPOS
            )
            e = motion_opt.orientation_error(new.rot_base, s.sim.cmd.rot_base)
            ys = (new.q_joints, e, out.xdot_opt, state.xdot, out.xdot_lo, out.xdot_hi)
            return new, (*ys, out.qp_status)

        return jax.lax.scan(body, state0, l_refs)[1]

    return Trace(*(np.asarray(v) for v in run(_cam_dominated(s), s.state0, jnp.asarray(l_refs))))


def test_scan_stays_within_position_velocity_and_acceleration_limits(setup, trace):
    s, tr = setup, trace
    lim = s.sim.limits
    q_lo, q_hi = _np(lim.q_lo), _np(lim.q_hi)
    assert np.all(tr.status == 0)
    assert np.all(tr.lo <= tr.xdot) and np.all(tr.xdot <= tr.hi)
    assert np.all(np.abs(tr.xdot) <= _v_max(s) + 1e-12)
    assert np.all(np.abs(tr.xdot - tr.xdot_prev) <= _acc_max(s) * DT + 1e-12)
    # K_a (x_hi - x) with K_a dt < 1 can only approach a limit: never past it, at any tick.
    assert np.all(q_lo <= tr.q) and np.all(tr.q <= q_hi)
    # The hip "position" is the orientation error e = R_ref vee(skew(R_ref' R)), whose rate is not
    # exactly w at large rotations, so eq. (17) lets it overshoot its box slightly.
    hip_lo, hip_hi = _np(lim.hip_lo), _np(lim.hip_hi)
    assert np.all(tr.e_hip >= hip_lo - 1e-3) and np.all(tr.e_hip <= hip_hi + 1e-3)
    # ... and the large l_ref does drive joints (and the hip) up against their limits, through
    # the velocity limits on the way (not a vacuous check).
    q_end = tr.q[N_HOLD - 1]
    gap = np.minimum(q_end - q_lo, q_hi - q_end)
    assert np.sum(gap < 0.02) >= 3, gap
    assert np.abs(tr.e_hip[N_HOLD - 1]).min() > 0.3  # the hip turned far on every axis
    assert np.any(np.isclose(np.abs(tr.xdot[:N_HOLD]), _v_max(s), rtol=0, atol=1e-9))


def test_joint_limit_share_shrinks_the_velocity_and_position_bounds(setup):
    """``JointLimitShare`` (docs/cam.md: the measured overshoot of the limits) scales the
    joints' velocity bounds of eq. (17) and shrinks their position ranges about the middle, and
    nothing else; the large l_ref then runs the joints at the reduced rate into the reduced
    range."""
    s = setup
    share = motion_opt.JointLimitShare(rate=0.5, range=0.8)  # stand: 0.69 at most
    cfg = dataclasses.replace(s.cfg, joint_share=share)

    @jax.jit
    def run(params, state0, l_ref):
        def body(state, _):
            new, _, out = motion_opt.step(
                params, cfg, s.sim.layout, s.sim.limits, state, s.pd, s.sim.cmd, l_ref, DT, QPOS
            )
            return new, (out.xdot_opt, new.q_joints)

        return jax.lax.scan(body, state0, None, length=N_HOLD)[1]

    xdot, q = (np.asarray(v) for v in run(_cam_dominated(s), s.state0, jnp.asarray(L_LARGE)))
    qd = _np(s.sim.limits.qd_max)
    assert np.all(np.abs(xdot[:, 3:]) <= 0.5 * qd + 1e-12)
    assert np.any(np.isclose(np.abs(xdot[:, 3:]), 0.5 * qd, rtol=0, atol=1e-9))
    hip_rate = _np(s.sim.limits.hip_rate)
    assert np.any(np.abs(xdot[:, :3]) > 0.5 * hip_rate)  # the hip keeps its own limit
    q_lo, q_hi = _np(s.sim.limits.q_lo), _np(s.sim.limits.q_hi)
    mid, half = 0.5 * (q_lo + q_hi), 0.5 * (q_hi - q_lo)
    usage = np.abs(q - mid) / half  # 1: at the model's limit
    assert usage.max() <= 0.8 + 1e-9, usage.max()
    assert np.sum(usage[-1] > 0.8 - 0.02) >= 3, usage[-1]  # the reduced range is reached


def test_scan_posture_task_returns_to_reference(setup, trace):
    s, tr = setup, trace
    q_ref = _np(s.sim.cmd.q_free)[np.array(s.sim.layout.joint_free_slots)]
    dist = np.linalg.norm(tr.q - q_ref, axis=1)
    d_switch, d_end = dist[N_HOLD - 1], dist[-1]
    assert d_switch > 0.5  # the first phase moved the posture far away (measured 5.65 rad)
    # The distance to the reference never grows past its value at the switch ...
    assert dist[N_HOLD - 1 :].max() <= d_switch + 1e-9
    # ... but slowly: with Q_l >> Q_p (the _cam_dominated weights: 1 vs 0.02) the QP returns the
    # posture mostly in the null space of A_a; motion that changes the CAM is weighted down by
    # about Q_p / (Q_p + sigma(A_a)^2), so the CAM task holds the posture that phases 1 and 2
    # left (docs/cam.md, "Weights"; test_default_weights_return_the_posture below).
    assert d_end < 0.85 * d_switch, (d_switch, d_end)
    # the posture task's weighted deviation |x_ref - x_opt|^2_{Q_p} decreases too
    qp = _np(s.params.qp)
    dev = np.concatenate([-tr.e_hip, q_ref - tr.q], axis=1)
    v = np.sum(qp * dev**2, axis=1)[N_HOLD - 1 :]
    assert v.max() <= v[0] + 1e-9 and v[-1] < 0.8 * v[0], (v[0], v[-1])


def test_default_weights_return_the_posture(setup):
    """With the default weights the posture task takes over once l_ref is back to 0 (phase 3):
    after 0.5 s of a sagittal CAM demand of a hard push (10 N m s about y, the peak of phase 1
    at about 28 N s from behind) has moved the posture, every optimized joint and the hip are
    back within 0.02 rad of the reference 1.5 s later (docs/cam.md, "Weights")."""
    s = setup
    n_push, n_back = 500, 1500
    l_refs = np.zeros((n_push + n_back, 3))
    l_refs[:n_push, 1] = 10.0

    @jax.jit
    def run(params, state0, l_refs):
        def body(state, l_ref):
            new, _, _ = motion_opt.step(
                params, s.cfg, s.sim.layout, s.sim.limits, state, s.pd, s.sim.cmd, l_ref, DT, QPOS
            )
            e = motion_opt.orientation_error(new.rot_base, s.sim.cmd.rot_base)
            return new, (new.q_joints, e)

        return jax.lax.scan(body, state0, l_refs)[1]

    q, e_hip = (np.asarray(v) for v in run(s.params, s.state0, jnp.asarray(l_refs)))
    q_ref = _np(s.sim.cmd.q_free)[np.array(s.sim.layout.joint_free_slots)]
    dev = np.maximum(np.abs(q - q_ref).max(axis=1), np.abs(e_hip).max(axis=1))
    assert dev[n_push - 1] > 0.2, dev[n_push - 1]  # the CAM demand moved the posture
    assert dev[-1] <= 0.02, dev[-1]


# --- limits from the model and the leg rows (17') -----------------------------------------------


def _leg_rates(m, key: str) -> np.ndarray:
    """Leg joint rates per unit task velocity at the keyframe: the leg rows of ``J_x^-1``
    (MuJoCo's Jacobians), ``(12, nbar)``."""
    idx = dynamics.model_index(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(key).id)
    mujoco.mj_forward(m, d)
    return np.linalg.inv(dynamics.task_jacobian_mj(m, d, idx))[list(idx.leg_dofs)]


@pytest.mark.parametrize("support", ["double", "single_right"])
def test_hip_and_swing_limits_are_the_legs(setup, support):
    """The hip's limits are where a first leg joint reaches its range or velocity limit when the
    pelvis turns alone (soles and CoM held), linearized at the keyframe; the swing sole's the
    same for the sole moving alone, with the floor clearance and the gap to the stance sole."""
    m = setup.m
    cfg = motion_opt.MotionOptConfig(support)
    idx = dynamics.model_index(m)
    lay = motion_opt.layout(m, idx, support)
    lim = motion_opt.motion_limits(m, lay, cfg)
    g = _leg_rates(m, cfg.keyframe)
    q = toro.keyframe_qpos(m, cfg.keyframe)[list(lay.leg_qpos)]
    ids = [m.joint(n).id for n in toro.LEG_JOINTS]
    lo, hi = m.jnt_range[ids, 0], m.jnt_range[ids, 1]
    rate = toro.velocity_limits(m)[idx.joint_slot(idx.leg_dofs)]
    for axis in range(3):
        col = g[:, 3 + axis]
        for bound in (_np(lim.hip_hi)[axis], _np(lim.hip_lo)[axis]):
            after = q + col * bound
            # at the bound a first leg joint is exactly at a limit, none past it
            assert np.all(after >= lo - 1e-9) and np.all(after <= hi + 1e-9)
            assert np.min(np.minimum(after - lo, hi - after)) == pytest.approx(0.0, abs=1e-9)
        assert np.max(np.abs(col) * _np(lim.hip_rate)[axis] / rate) == pytest.approx(1.0)
    if support == "double":
        assert np.all(_np(lim.swing_lo) == 0) and np.all(_np(lim.swing_hi) == 0)
        return
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand_right").id)
    mujoco.mj_kinematics(m, d)
    left, right = d.site(toro.SOLE_SITES[1]).xpos, d.site(toro.SOLE_SITES[0]).xpos
    # the sole comes no closer than the clearance to the floor and to the stance sole
    assert left[2] + _np(lim.swing_lo)[2] >= cfg.swing_clearance_m - 1e-9
    gap = left[1] - right[1] - 2 * toro.SOLE_HALF_SIZE[1]
    assert gap + _np(lim.swing_lo)[1] >= cfg.swing_clearance_m - 1e-9
    for axis in range(3):
        col = g[6:, 12 + axis]  # the left leg follows the swing sole
        after = q[6:] + col * _np(lim.swing_hi)[axis]
        assert np.all(after >= lo[6:] - 1e-9) and np.all(after <= hi[6:] + 1e-9)
        assert np.max(np.abs(col) * _np(lim.swing_rate)[axis] / rate[6:]) == pytest.approx(1.0)
    # Q_p of the swing sole: the joints' per (rad/s)^2 times (leg rad/s per sole m/s)^2
    w = motion_opt.default_params(lay)
    scale = np.linalg.norm(g[:, 12:15], axis=0)
    np.testing.assert_allclose(lay.swing_rad_per_m, scale, rtol=1e-9)
    np.testing.assert_allclose(_np(w.qp)[-3:], _np(w.qp)[3] * scale**2, rtol=1e-9)


def test_leg_rows_bound_the_leg_joint_rates(setup):
    """With the knees near their lower limit (0.03 rad above it), already straightening at
    nearly the rate K_a,leg (q - q_lo) allows, and a CAM demand that asks for more of the same
    motion, the QP with the leg rows (17') holds G xdot_a at that bound, matches quadprog on the
    same QP, and differs from the box QP alone, which drives the knees past the bound."""
    from helpers import assert_matches_reference

    s = setup
    cfg = motion_opt.MotionOptConfig("double")
    m = s.m
    lay = s.sim.layout
    lim = motion_opt.motion_limits(m, lay, cfg)
    qpos = np.array(QPOS)
    knees = [m.jnt_qposadr[m.joint(n).id] for n in ("j_rl_knee", "j_ll_knee")]
    qpos[knees] = m.jnt_range[m.joint("j_rl_knee").id, 0] + 0.03
    knee_rows = [list(toro.LEG_JOINTS).index(n) for n in ("j_rl_knee", "j_ll_knee")]
    state = motion_opt.init_state(s.sim.cmd, lay, cfg)
    prob = motion_opt.motion_problem(
        s.params, cfg, lay, lim, state, s.pd, s.sim.cmd, jnp.zeros(3), DT, jnp.asarray(qpos)
    )
    g_knee = _np(prob.G)[knee_rows[0]]
    v_max = _v_max(s)
    direction = -np.sign(g_knee) * v_max  # every adjusted DoF straightening the right knee
    bound = 0.03 * float(_np(s.params.ka_leg)[knee_rows[0]])
    state = state._replace(xdot=jnp.asarray(direction * 0.97 * bound / (np.abs(g_knee) @ v_max)))
    a_a = _np(s.pd.a_bar)[:, list(lay.task)]
    l_ref = a_a @ direction
    l_ref = jnp.asarray(30.0 * l_ref / np.linalg.norm(l_ref))
    args = (s.params, cfg, lay, lim, state, s.pd, s.sim.cmd, l_ref, DT, jnp.asarray(qpos))
    prob = motion_opt.motion_problem(*args)
    _, _, out = motion_opt.step(*args)
    G, leg_lo, leg_hi = (_np(v) for v in (prob.G, prob.leg_lo, prob.leg_hi))
    x = _np(out.xdot_opt)
    assert leg_lo[knee_rows[0]] == pytest.approx(-bound, rel=1e-9)  # (17'), not relaxed
    assert np.all(G @ x >= leg_lo - 1e-6) and np.all(G @ x <= leg_hi + 1e-6)
    assert (G @ x)[knee_rows[0]] == pytest.approx(-bound, abs=1e-6)  # the row is active
    A = np.vstack([np.eye(len(x)), G])
    lo_all = np.r_[_np(prob.lo), leg_lo]
    hi_all = np.r_[_np(prob.hi), leg_hi]
    # writable copies: quadprog rejects the read-only buffers of device arrays
    P, q = np.array(prob.P), np.array(prob.q)
    assert_matches_reference(P, q, A, lo_all, hi_all, x=x, tol=1e-6, references=("quadprog",))
    # the box QP alone straightens the knee faster than the row allows
    box = motion_opt.solve_problem(prob, s.cfg, motion_opt.init_state(s.sim.cmd, lay, s.cfg).qp)
    assert (G @ _np(box.x))[knee_rows[0]] < -bound - 1e-3
