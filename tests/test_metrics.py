"""Recovery metrics on the real TORO model: standing, a passive fall, divergence, the margin."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cam_push.robot import toro
from cam_push.sim import metrics

CRIT = metrics.RecoveryCriteria()
CAPTURE = metrics.RecoveryCriteria(margin="capture")
Z2 = np.zeros(2)  # a CoM at rest (m/s)
# A capture area about the ``stand`` keyframe's CoM (tests/test_metrics.py's own numbers: the
# area a rollout uses comes from rollout.Simulator.capture_area, tested in tests/test_rollout.py).
AREA = metrics.CaptureArea(
    center=jnp.array([0.0, 0.0]), half=jnp.array([0.1, 0.2]), omega=jnp.asarray(3.2)
)
# The fields of mjx.Data that metrics.update reads; snapshots of a C MuJoCo run fill only these.
_FIELDS = ("qpos", "qvel", "xpos", "site_xpos", "site_xmat", "subtree_com", "time")


@pytest.fixture(scope="module")
def model():
    m = toro.load_model()
    return m, mjx.put_model(m)


def _keyframe(m, name):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(name).id)
    mujoco.mj_forward(m, d)
    return d


def _snapshot(m, d) -> dict:
    return {
        "qpos": d.qpos.copy(),
        "qvel": d.qvel.copy(),
        "xpos": d.xpos.copy(),
        "site_xpos": d.site_xpos.copy(),
        "site_xmat": d.site_xmat.reshape(m.nsite, 3, 3).copy(),
        "subtree_com": d.subtree_com.copy(),
        "time": np.asarray(d.time),
        "com_vel": d.subtree_linvel[0, :2].copy(),  # after mj_subtreeVel
    }


@functools.cache
def _scan_fn(criteria):
    """Jitted accumulation over stacked snapshots, exactly as a rollout's lax.scan would do."""

    @jax.jit
    def run(mx, template, state, xs):
        def body(st, x):
            dx = template.replace(**{k: v for k, v in x.items() if k != "com_vel"})
            return metrics.update(criteria, st, mx, dx, dx.time, x["com_vel"], 0.0), None

        return jax.lax.scan(body, state, xs)[0]

    return run


_finalize = jax.jit(metrics.finalize, static_argnums=0)
_update = jax.jit(metrics.update, static_argnums=0)


@pytest.fixture(scope="module")
def stand(model):
    m, mx = model
    d = _keyframe(m, "stand")
    dx = mjx.put_data(m, d)
    return d, dx, metrics.init(mx, dx, "double", AREA, Z2)


@pytest.fixture(scope="module")
def passive_fall(model):
    """1.5 s with zero motor torque from ``stand`` (C MuJoCo), metrics accumulated in a scan."""
    m, mx = model
    d = _keyframe(m, "stand")
    template = mjx.put_data(m, d)
    state0 = metrics.init(mx, template, "double", AREA, Z2)
    com_ref = d.subtree_com[0, :2].copy()
    every = 5
    snaps = []
    d.ctrl[:] = 0.0
    for i in range(1500):
        mujoco.mj_step(m, d)
        if (i + 1) % every == 0:
            mujoco.mj_forward(m, d)  # kinematics of the current qpos (mj_step's lag one step)
            mujoco.mj_subtreeVel(m, d)
            snaps.append(_snapshot(m, d))
    xs = {k: np.stack([s[k] for s in snaps]) for k in (*_FIELDS, "com_vel")}
    state = _scan_fn(CRIT)(mx, template, state0, xs)
    final = template.replace(**{k: v[-1] for k, v in xs.items() if k != "com_vel"})
    return xs, state, _finalize(CRIT, state, final, com_ref)


def test_metric_ids_exclude_exactly_the_feet(model):
    m, mx = model
    ids = metrics.metric_ids(mx)
    assert metrics.metric_ids(m) == ids  # the same from MjModel and mjx.Model
    names = {m.body(b).name for b in ids.clearance_bodies}
    feet = {f"{s}_{p}" for s in ("RL", "LL") for p in ("ankle", "foot", "end_effector")}
    assert names.isdisjoint(feet)
    assert names | feet == {m.body(b).name for b in range(1, m.nbody)}
    assert m.body(ids.base_body).name == toro.BASE_BODY
    assert tuple(m.site(s).name for s in ids.sole_sites) == toro.SOLE_SITES


def test_stand_keyframe_is_recovered(model, stand):
    _m, mx = model
    d, dx, state = stand
    # the keyframe's pelvis height (the settled stance, 1.09 m)
    assert float(state.pelvis_min_m) == pytest.approx(float(d.qpos[2]), abs=1e-3)
    assert 1.0 < float(state.pelvis_min_m) < 1.15
    assert float(state.tilt_max_rad) == pytest.approx(0.0, abs=1e-9)
    assert 0.45 < float(state.clearance_min_m) < 0.55  # the knees
    state = _update(CRIT, state, mx, dx, 0.0, Z2, 0.0)
    out = _finalize(CRIT, state, dx, d.subtree_com[0, :2])
    assert bool(out.recovered)
    assert int(out.status) == metrics.STATUS_RECOVERED
    assert float(out.margin) > 0.5
    assert math.isinf(float(out.fall_time_s))
    assert float(out.margin) <= float(jnp.min(out.slacks))


def test_stand_not_settled_when_com_reference_is_far(model, stand):
    d, dx, state = stand
    out = _finalize(CRIT, state, dx, d.subtree_com[0, :2] + np.array([0.1, 0.0]))
    assert int(out.status) == metrics.STATUS_NOT_SETTLED
    assert not bool(out.recovered)
    assert float(out.margin) < 0
    assert float(out.slacks[4]) == pytest.approx(-1.0, abs=1e-9)


def test_passive_rollout_falls(model, passive_fall):
    xs, state, out = passive_fall
    assert int(out.status) == metrics.STATUS_FELL
    assert not bool(out.recovered)
    assert float(out.margin) < 0
    # The reported fall time is the first snapshot at which any criterion was violated,
    # recomputed here independently from the stored trajectory with numpy.
    tilt_lim = math.radians(CRIT.sole_max_tilt_deg)
    sole = np.array([2, 3])  # right_sole, left_sole site ids
    normal = xs["site_xmat"][:, sole][..., 2]  # (time, sole, xyz)
    tilt = np.arctan2(np.linalg.norm(normal[..., :2], axis=-1), normal[..., 2]).max(axis=1)
    ref = _keyframe(model[0], "stand").site_xpos[sole, :2]
    slide = np.linalg.norm(xs["site_xpos"][:, sole, :2] - ref, axis=-1).max(axis=1)
    body_z = np.delete(xs["xpos"][:, :, 2], [0, 6, 7, 8, 13, 14, 15], axis=1)  # world, feet
    clearance = np.minimum(body_z.min(axis=1), xs["site_xpos"][:, 4, 2])  # + head_top
    bad = (
        (xs["xpos"][:, 1, 2] <= CRIT.pelvis_min_height_m)
        | (tilt >= tilt_lim)
        | (slide >= CRIT.sole_max_slide_m)
        | (clearance <= CRIT.body_min_clearance_m)
    )
    first = xs["time"][np.argmax(bad)]
    assert bad.any()
    assert float(out.fall_time_s) == pytest.approx(first, abs=1e-12)
    assert 0.1 < float(out.fall_time_s) < 1.0
    assert float(state.pelvis_min_m) < 0.5  # it really went down


@pytest.mark.parametrize(
    "poison",
    [
        lambda dx: dx.replace(qpos=dx.qpos.at[3].set(jnp.nan)),
        lambda dx: dx.replace(xpos=dx.xpos.at[5, 2].set(jnp.nan)),
        lambda dx: dx.replace(qvel=dx.qvel.at[10].set(jnp.inf)),
        lambda dx: dx.replace(qvel=dx.qvel.at[10].set(1e4)),  # finite but absurd
    ],
)
def test_nan_data_is_diverged(model, stand, poison):
    _m, mx = model
    d, dx, state = stand
    bad = poison(dx)
    st = _update(CRIT, state, mx, bad, 0.5, Z2, 0.0)
    st = _update(CRIT, st, mx, dx, 0.6, Z2, 0.0)  # a later clean sample does not heal it
    out = _finalize(CRIT, st, dx, d.subtree_com[0, :2])
    assert int(out.status) == metrics.STATUS_DIVERGED
    assert not bool(out.recovered)
    assert float(out.margin) == CRIT.diverged_margin


def test_nan_final_com_is_diverged(stand):
    d, dx, state = stand
    bad = dx.replace(subtree_com=dx.subtree_com.at[0, 0].set(jnp.nan))
    out = _finalize(CRIT, state, bad, d.subtree_com[0, :2])
    assert int(out.status) == metrics.STATUS_DIVERGED
    assert float(out.margin) == CRIT.diverged_margin


def test_margin_monotone_in_pelvis_degradation(stand):
    d, dx, state = stand
    heights = jnp.linspace(1.2, 0.4, 161)
    states = jax.vmap(lambda h: state._replace(pelvis_min_m=h))(heights)
    out = jax.vmap(lambda s: _finalize(CRIT, s, dx, d.subtree_com[0, :2]))(states)
    margin = np.asarray(out.margin)
    assert np.all(np.diff(margin) < 0)  # strictly: every slack enters both branches
    np.testing.assert_array_equal(margin > 0, np.asarray(out.recovered))
    np.testing.assert_array_equal(np.asarray(out.recovered), np.asarray(heights) > 0.75)
    fell = np.asarray(heights) <= 0.75
    np.testing.assert_array_equal(np.asarray(out.status)[fell], metrics.STATUS_FELL)


def test_margin_differentiable_through_update(model, stand):
    """jvp of the margin w.r.t. the pelvis height of a sample equals a finite difference."""
    _m, mx = model
    d, dx, state = stand
    com_ref = d.subtree_com[0, :2]

    @jax.jit
    def margin_of(dz):
        low = dx.replace(xpos=dx.xpos.at[1, 2].add(dz))
        st = metrics.update(CRIT, state, mx, low, 0.1, Z2, 0.0)
        return metrics.finalize(CRIT, st, dx, com_ref).margin

    for dz in (-0.3, -0.5):  # recovered (pelvis 0.83 m) and fallen (0.63 m)
        val, tan = jax.jvp(margin_of, (dz,), (1.0,))
        h = 1e-6
        fd = (margin_of(dz + h) - margin_of(dz - h)) / (2 * h)
        assert np.isfinite(float(tan)) and float(tan) > 0
        assert float(tan) == pytest.approx(float(fd), rel=1e-5)
        assert (float(val) > 0) == (dz == -0.3)
    # At the undisturbed stand (zero slide, zero tilt) the derivative is finite, not NaN.
    assert np.isfinite(float(jax.jvp(margin_of, (0.0,), (1.0,))[1]))


def test_soft_margin_sign_exact_and_bounded():
    rng = np.random.default_rng(0)
    tau = CRIT.softmin_temperature
    s = rng.normal(0.3, 0.5, size=(4000, 5))
    s[:100] = np.abs(s[:100]) + 1e-9  # all positive ...
    s[:50, 2] = 0.0  # ... but for one exact zero: not recovered, margin exactly 0
    g = np.asarray(jax.jit(jax.vmap(lambda x: metrics.soft_margin(x, tau)))(s))
    hard = s.min(axis=1)
    np.testing.assert_array_equal(g > 0, np.all(s > 0, axis=1))
    assert np.all(g <= hard + 1e-12)
    pos = hard > 0
    assert np.all(g[pos] >= 5 ** (-tau) * hard[pos] * (1 - 1e-12))
    assert np.all(g[~pos] >= 5**tau * hard[~pos] * (1 + 1e-12))
    assert np.all(g[:50] == 0.0)
    # Continuity across the boundary and far from ties it is the hard min.
    x = jnp.array([1e-8, 2.0, 3.0, 1.0, 4.0])
    assert float(metrics.soft_margin(x, tau)) == pytest.approx(1e-8, rel=1e-6)
    assert float(metrics.soft_margin(-x, tau)) < 0
    assert float(metrics.soft_margin(jnp.array([-1e-8, 2.0, 3, 1, 4]), tau)) == pytest.approx(
        -1e-8, rel=1e-9
    )


def test_single_support_ignores_swing_foot(model):
    m, mx = model
    d = _keyframe(m, "stand_right")
    dx = mjx.put_data(m, d)
    left = 3  # left_sole site
    moved = dx.replace(site_xpos=dx.site_xpos.at[left, 0].add(0.1))
    tilted = moved.replace(
        site_xmat=moved.site_xmat.at[left].set(
            jnp.array([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]])
        )
    )
    com_ref = d.subtree_com[0, :2]
    verdicts = {}
    for support in metrics.SUPPORTS:
        st = metrics.init(mx, dx, support, AREA, Z2)
        st = _update(CRIT, st, mx, tilted, 0.2, Z2, 0.0)
        verdicts[support] = _finalize(CRIT, st, dx, com_ref)
    assert int(verdicts["single_right"].status) == metrics.STATUS_RECOVERED
    assert int(verdicts["double"].status) == metrics.STATUS_FELL
    assert float(verdicts["double"].fall_time_s) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="support"):
        metrics.init(mx, dx, "single_left", AREA, Z2)


def test_vmap_over_a_batch_of_rollouts(model, stand):
    """update/finalize batch over rollouts (leading axis on data and state), model shared."""
    _, mx = model
    d, dx, state = stand
    dz = jnp.array([0.0, -0.2, -0.5])  # pelvis at 1.13, 0.93, 0.63 m
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (3, *jnp.shape(x))), state)

    @jax.jit
    def run(states, dz):
        def one(s, z):
            s = metrics.update(CRIT, s, mx, dx.replace(xpos=dx.xpos.at[1, 2].add(z)), 0.3, Z2, 0.0)
            return metrics.finalize(CRIT, s, dx, d.subtree_com[0, :2])

        return jax.vmap(one)(states, dz)

    out = run(states, dz)
    np.testing.assert_array_equal(np.asarray(out.status), [0, 0, metrics.STATUS_FELL])
    np.testing.assert_array_equal(np.asarray(out.fall_time_s), [np.inf, np.inf, 0.3])
    assert float(out.margin[0]) > float(out.margin[1]) > 0 > float(out.margin[2])


def test_sole_tilt_angle(stand):
    _, dx, _ = stand
    a = 0.3
    rot = jnp.array([[1.0, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    assert float(metrics.sole_tilt(dx.replace(site_xmat=dx.site_xmat.at[2].set(rot)), 2)) == (
        pytest.approx(a, abs=1e-12)
    )


def test_criteria_validated_and_hashable():
    assert hash(metrics.RecoveryCriteria()) == hash(metrics.RecoveryCriteria())
    with pytest.raises(ValueError, match="softmin_temperature"):
        metrics.RecoveryCriteria(softmin_temperature=0.0)
    with pytest.raises(ValueError, match="diverged_margin"):
        metrics.RecoveryCriteria(diverged_margin=1.0)
    with pytest.raises(ValueError, match="margin"):
        metrics.RecoveryCriteria(margin="distance")
    with pytest.raises(ValueError, match="capture_softness"):
        metrics.RecoveryCriteria(capture_softness=0.0)


def test_capture_coordinate_is_the_capture_points_box_distance():
    """u = max_a |c_a + v_a / omega - o_a| / h_a (Pratt et al. 2006), by hand."""
    com, vel = jnp.array([0.03, -0.05]), jnp.array([0.32, 0.16])
    xi = np.array([0.03 + 0.32 / 3.2, -0.05 + 0.16 / 3.2])  # (0.13, 0.0)
    u = float(metrics.capture_coordinate(AREA, com, vel))
    assert u == pytest.approx(max(abs(xi[0]) / 0.1, abs(xi[1]) / 0.2), rel=1e-12)
    assert u == pytest.approx(1.3, rel=1e-12)  # beyond the edge in x


def test_capture_term_lowers_the_margin_and_keeps_its_sign(model, stand):
    """The capture term: margin falls strictly as the CoM's velocity moves the capture point
    out, below the slacks-only margin, and crosses no sign; ``margin="criteria"`` ignores it."""
    _m, mx = model
    d, dx, state = stand
    com_ref = d.subtree_com[0, :2]
    only = metrics.RecoveryCriteria(margin="criteria")

    @jax.jit
    def verdicts(v):
        st = metrics.update(CAPTURE, state, mx, dx, 0.1, jnp.array([v, 0.0]), 0.0)
        return (
            metrics.finalize(CAPTURE, st, dx, com_ref),
            metrics.finalize(only, st, dx, com_ref),
        )

    speeds = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.6])  # m/s; xi beyond the edge from ~0.3
    cap, crit = jax.vmap(verdicts)(jnp.asarray(speeds))
    margin = np.asarray(cap.margin)
    assert np.all(np.diff(margin) < 0), margin
    assert np.all(np.asarray(cap.recovered)) and np.all(margin > 0)
    np.testing.assert_allclose(np.asarray(crit.margin), float(crit.margin[0]), rtol=1e-14)
    assert np.all(margin <= np.asarray(crit.margin))
    # The capture slack itself, and the term the soft-min takes (its soft floor).
    c0 = float(metrics.capture_coordinate(AREA, dx.subtree_com[0, :2], Z2))
    u = np.maximum(c0, np.abs(np.asarray(d.subtree_com[0, 0]) + speeds / 3.2) / 0.1)
    np.testing.assert_allclose(np.asarray(cap.capture), 1.0 - u, rtol=1e-12)
    k = CRIT.capture_softness
    term = k * np.logaddexp(0.0, (1.0 - u) / k)
    expect = [
        float(metrics.soft_margin(jnp.append(s, t), CRIT.softmin_temperature))
        for s, t in zip(np.asarray(cap.slacks), term, strict=True)
    ]
    np.testing.assert_allclose(margin, expect, rtol=1e-12)


def test_capture_term_does_not_rescue_a_fall(model, stand):
    """A fallen rollout's margin is the violated slacks' (the capture term is > 0)."""
    _m, mx = model
    d, dx, state = stand
    low = dx.replace(xpos=dx.xpos.at[1, 2].add(-0.5))  # pelvis at 0.63 m
    st = _update(CRIT, state, mx, low, 0.1, Z2, 0.0)
    out = _finalize(CRIT, st, dx, d.subtree_com[0, :2])
    only = _finalize(metrics.RecoveryCriteria(margin="criteria"), st, dx, d.subtree_com[0, :2])
    assert int(out.status) == metrics.STATUS_FELL
    assert float(out.margin) == float(only.margin) < 0


def test_leg_torque_usage_is_the_largest_share_of_a_limit():
    tau = jnp.array([10.0, -90.0, 20.0])
    limit = jnp.array([100.0, 100.0, 40.0])
    assert float(metrics.leg_torque_usage(tau, limit)) == pytest.approx(0.9, rel=1e-15)


def test_torque_reserve_scales_the_capture_term(model, stand):
    """``margin="reserve"``: the distance term is c(s_cap) c(r_tau) with r_tau = (1 - max_t U)
    / (1 - U_0), U_0 the first tick's usage; the margin falls strictly as a leg torque nears
    its limit, stays positive (the hard criteria hold), and equals the soft-min by hand."""
    _m, mx = model
    d, dx, state = stand
    com_ref = d.subtree_com[0, :2]
    vel = jnp.array([0.2, 0.0])  # m/s: s_cap about 0.37

    @jax.jit
    def verdict(u):
        st = metrics.update(CRIT, state, mx, dx, 0.0, vel, 0.3)  # standing: U_0 = 0.3
        st = metrics.update(CRIT, st, mx, dx, 0.1, vel, u)
        return metrics.finalize(CRIT, st, dx, com_ref), metrics.finalize(CAPTURE, st, dx, com_ref)

    usage = np.array([0.0, 0.3, 0.5, 0.8, 0.95, 1.0])
    res, cap = jax.vmap(verdict)(jnp.asarray(usage))
    margin = np.asarray(res.margin)
    reserve = (1.0 - np.maximum(usage, 0.3)) / 0.7
    np.testing.assert_allclose(np.asarray(res.torque_reserve), reserve, rtol=1e-12, atol=1e-15)
    assert np.all(np.diff(margin[1:]) < 0) and margin[0] == margin[1], margin
    assert np.all(np.asarray(res.recovered)) and np.all(margin > 0)
    assert np.all(margin <= np.asarray(cap.margin) * (1 + 1e-4))
    k = CRIT.capture_softness

    def floor(x):
        return k * np.logaddexp(0.0, x / k)

    term = floor(np.asarray(res.capture)) * floor(reserve)
    expect = [
        float(metrics.soft_margin(jnp.append(s, t), CRIT.softmin_temperature))
        for s, t in zip(np.asarray(res.slacks), term, strict=True)
    ]
    np.testing.assert_allclose(margin, expect, rtol=1e-12)
    # At the limit the term is the capture term times the floor's value at 0, k log 2.
    assert term[-1] == pytest.approx(floor(float(res.capture[-1])) * k * math.log(2.0), rel=1e-12)
