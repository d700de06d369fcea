"""The push model: half-sine profile, direction convention, wrench about the COM, derivatives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cam_push.robot import toro
from cam_push.sim import push


@pytest.fixture(scope="module")
def stand():
    """TORO at the ``stand`` keyframe: (MjModel, MjData after mj_forward, mjx Model, mjx Data)."""
    m = toro.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    return m, d, mjx.put_model(m), mjx.put_data(m, d)


def _profile(params, ts):
    return jax.vmap(lambda t: push.push_force(params, t))(ts)


@pytest.mark.parametrize(("impulse", "duration"), [(18.0, 0.1), (22.5, 0.3), (12.0, 0.05)])
def test_integral_equals_impulse_and_peak(impulse, duration):
    p = push.PushParams.make(impulse, direction_deg=30.0, duration_s=duration, start_s=1.0)
    # A grid whose nodes include both window ends; the integrand vanishes there, so the
    # trapezoidal rule converges fast (O(h^2) with tiny constant for the sine).
    ts = jnp.linspace(0.9, 1.0 + duration + 0.1, 400_001)
    f = np.asarray(_profile(p, ts))
    integral = np.trapezoid(f, np.asarray(ts), axis=0)
    u = np.array([np.cos(np.deg2rad(30.0)), np.sin(np.deg2rad(30.0)), 0.0])
    np.testing.assert_allclose(integral, impulse * u, rtol=1e-6, atol=1e-9)
    peak = np.pi * impulse / (2 * duration)
    assert float(push.peak_force(p)) == pytest.approx(peak, rel=1e-12)
    mid = push.push_force(p, 1.0 + duration / 2)
    assert float(jnp.linalg.norm(mid)) == pytest.approx(peak, rel=1e-12)
    assert np.max(np.linalg.norm(f, axis=1)) <= peak * (1 + 1e-12)


def test_paper_push_1_peak():
    # Experiment #1 of the paper: 18 N s, 65 N peak -> a half-sine of about 0.435 s.
    p = push.PushParams.make(18.0, duration_s=np.pi * 18.0 / (2 * 65.0))
    assert float(push.peak_force(p)) == pytest.approx(65.0)


@pytest.mark.parametrize(
    ("deg", "expected"),
    [(0.0, (1, 0, 0)), (90.0, (0, 1, 0)), (180.0, (-1, 0, 0)), (-90.0, (0, -1, 0))],
)
def test_direction_convention(deg, expected):
    p = push.PushParams.make(10.0, direction_deg=deg, duration_s=0.2, start_s=0.5)
    f = np.asarray(push.push_force(p, 0.6))
    np.testing.assert_allclose(f / np.linalg.norm(f), expected, atol=1e-12)
    assert f[2] == 0.0


def test_zero_outside_window():
    p = push.PushParams.make(18.0, duration_s=0.1, start_s=1.0)
    for t in (0.0, 0.999999, 1.1000001, 2.0, -1.0):
        assert np.all(np.asarray(push.push_force(p, t)) == 0.0), t
    assert float(jnp.linalg.norm(push.push_force(p, 1.05))) > 0
    # A zero-duration push is no push (and no NaN).
    p0 = p._replace(duration_s=jnp.asarray(0.0))
    assert np.all(np.asarray(push.push_force(p0, 1.0)) == 0.0)
    assert float(push.peak_force(p0)) == 0.0


def test_jvp_wrt_impulse_is_force_over_impulse():
    p = push.PushParams.make(18.0, direction_deg=45.0, duration_s=0.1, start_s=1.0)
    tangent = jax.tree.map(jnp.zeros_like, p)._replace(impulse_Ns=jnp.asarray(1.0))
    for t in (1.03, 1.07, 0.5, 1.2):
        f, df = jax.jvp(lambda q, t=t: push.push_force(q, t), (p,), (tangent,))
        np.testing.assert_allclose(df, f / 18.0, rtol=1e-12, atol=1e-15)
        assert np.all(np.isfinite(np.asarray(df)))
    # Gradient through the masked branch of a zero-duration push stays finite.
    g = jax.grad(lambda q: jnp.sum(push.push_force(q, 1.0)))(
        p._replace(duration_s=jnp.asarray(0.0))
    )
    assert all(np.isfinite(np.asarray(v)) for v in g)


def test_vmap_over_pushes():
    ps = push.PushParams.make(
        jnp.array([6.0, 12.0, 18.0]), jnp.array([0.0, 90.0, 180.0]), 0.1, 1.0, 0.0
    )
    axes = push.PushParams(0, 0, None, None, None)  # batch impulse and direction only
    f = jax.vmap(push.push_force, in_axes=(axes, None))(ps, 1.05)
    assert f.shape == (3, 3)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), np.pi * ps.impulse_Ns / 0.2)


def test_push_ids_resolve_base_and_site(stand):
    m, *_ = stand
    ids = push.push_ids(m)
    assert m.body(ids.body).name == toro.BASE_BODY
    assert m.site(ids.site).name == toro.PUSH_SITE
    assert isinstance(ids.body, int) and isinstance(ids.site, int)


@pytest.mark.parametrize("dz", [0.0, 0.15])
def test_xfrc_matches_point_force_at_site(stand, dz):
    """MuJoCo's own accumulation of our xfrc_applied equals mj_applyFT of the point force."""
    m, d, mx, dx = stand
    ids = push.push_ids(m)
    p = push.PushParams.make(
        18.0, direction_deg=30.0, duration_s=0.1, start_s=0.0, height_offset_m=dz
    )
    dx = dx.replace(time=jnp.asarray(0.03))
    dxp = jax.jit(push.apply_push, static_argnums=(3, 4))(mx, dx, p, ids.body, ids.site)
    xfrc = np.asarray(dxp.xfrc_applied)
    assert xfrc.shape == (m.nbody, 6)
    assert np.all(np.delete(xfrc, ids.body, axis=0) == 0.0)
    force = np.asarray(push.push_force(p, 0.03))
    np.testing.assert_allclose(xfrc[ids.body, :3], force)

    # Reference: the point force at the site (+ dz), mapped to joint space by MuJoCo.
    point = d.site_xpos[ids.site] + np.array([0.0, 0.0, dz])
    qfrc_ref = np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, force, np.zeros(3), point, ids.body, qfrc_ref)
    assert np.linalg.norm(qfrc_ref[3:6]) > 1.0  # the moment arm matters: a real check

    # (a) C MuJoCo: qfrc_smooth includes the xfrc_applied contribution (mj_xfrcAccumulate is
    # not exposed in the Python bindings, so take the difference of two forward passes).
    d2 = mujoco.MjData(m)
    d2.qpos[:] = d.qpos
    mujoco.mj_forward(m, d2)
    base = d2.qfrc_smooth.copy()
    d2.xfrc_applied[:] = xfrc
    mujoco.mj_forward(m, d2)
    np.testing.assert_allclose(d2.qfrc_smooth - base, qfrc_ref, rtol=1e-9, atol=1e-9)

    # (b) MJX's accumulation (what the batched rollout uses) agrees too.
    qfrc_mjx = np.asarray(jax.jit(mjx.xfrc_accumulate)(mx, dxp))
    np.testing.assert_allclose(qfrc_mjx, qfrc_ref, rtol=1e-9, atol=1e-9)
