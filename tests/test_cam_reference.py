"""CAM reference generator (paper Sec. III-C, eqs. 22-27) driven by synthetic ankle torques.

Every run is ``cam_reference.rollout`` (``lax.scan`` over ``step``) on a fixed (N, 3) shape,
compiled once per transformation (plain, ``vmap`` over params, ``jvp``).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cam_push.control import cam_reference as cr

DT = 0.001  # s
N = 1500  # ticks (1.5 s)
T_GRID = np.arange(N) * DT
# Limits of eq. (22) for f_z = 780 N on the rectangle x in [-0.10, 0.14], y in [-0.12, 0.12] m
# (asymmetric in y, see test_torque_limits_hand_computed), |tau_z| <= 20 N m.
TAU_MIN = np.array([-93.6, -109.2, -20.0])
TAU_MAX = np.array([93.6, 78.0, 20.0])

_run = jax.jit(cr.rollout)
_run_batch = jax.jit(jax.vmap(cr.rollout, in_axes=(0, None, None, None, None)))


def _params(alpha=0.8, beta=0.4) -> cr.CamRefParams:
    return cr.CamRefParams.make(alpha, beta)


def _bump(t0, width, peak, axis, tau=None):
    """Add a half-sine ``peak sin(pi (t - t0) / width)`` on [t0, t0 + width] to axis ``axis``."""
    tau = np.zeros((N, 3)) if tau is None else tau.copy()
    w = (T_GRID >= t0) & (T_GRID <= t0 + width)
    tau[w, axis] += peak * np.sin(np.pi * (T_GRID[w] - t0) / width)
    return tau


def _limit(axis, sign):
    return TAU_MAX[axis] if sign > 0 else TAU_MIN[axis]


def _run_np(params, tau, state=None):
    st, out = _run(params, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT, state)
    return st, jax.tree.map(np.asarray, out)


def _segments(phase):
    """Run-length encoding of a phase sequence: [(phase, first tick, last tick + 1), ...]."""
    edges = np.flatnonzero(np.diff(phase)) + 1
    starts = np.concatenate([[0], edges])
    stops = np.concatenate([edges, [len(phase)]])
    return [(int(phase[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def _cubic_monomial(l2, ldot2, T, s):
    """Eq. (25) in monomial form with the C1 boundary conditions: (l, dl/dt) at s."""
    a0, a1 = l2, ldot2 * T
    a2, a3 = -3.0 * a0 - 2.0 * a1, 2.0 * a0 + a1
    l = a0 + a1 * s + a2 * s**2 + a3 * s**3
    ldot = (a1 + 2.0 * a2 * s + 3.0 * a3 * s**2) / T
    return l, ldot, (a0, a1, a2, a3)


def _check_phase2(out, axis, p1, p2, beta):
    """Eqs. (25)-(27) on the phase-2 segment p2 = (2, a, b) that follows phase-1 segment p1."""
    l, ldot = out.l_ref[:, axis], out.ldot_ref[:, axis]
    k1 = p1[2] - 1  # last phase-1 tick
    l2, ldot2 = l[k1], ldot[k1]
    ldot_max = beta * np.max(np.abs(ldot[p1[1] : p1[2]]))  # eq. (27)
    T = 3.0 * abs(l2) / (2.0 * ldot_max)  # eq. (26)
    n2 = p2[2] - p2[1]
    assert T - 1e-9 <= n2 * DT < T + DT + 1e-9  # duration within one tick
    s = np.minimum(np.arange(1, n2 + 1) * DT / T, 1.0)
    l_ref, ldot_ref, coef = _cubic_monomial(l2, ldot2, T, s)
    scale = abs(l2)
    np.testing.assert_allclose(l[p2[1] : p2[2]], l_ref, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(ldot[p2[1] : p2[2]], ldot_ref, rtol=0, atol=1e-10 * scale / T)
    # Ends exactly at rest.
    assert l[p2[2] - 1] == 0.0 and ldot[p2[2] - 1] == 0.0
    return T, l2, ldot2, ldot_max, coef


@pytest.mark.parametrize(("axis", "sign"), [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1)])
def test_single_push_matches_eqs_23_to_27(axis, sign):
    alpha, beta = 0.8, 0.4
    tau = _bump(0.2, 0.3, 1.25 * _limit(axis, sign), axis)
    st, out = _run_np(_params(alpha, beta), tau)
    phase, l, ldot = out.phase[:, axis], out.l_ref[:, axis], out.ldot_ref[:, axis]

    segs = _segments(phase)
    assert [s[0] for s in segs] == [0, 1, 2, 3]
    p0, p1, p2, p3 = segs

    # Eq. (23): phase 1 exactly while the threshold on the pushed side is exceeded.
    thres = alpha * _limit(axis, sign)
    exceeded = tau[:, axis] > thres if sign > 0 else tau[:, axis] < thres
    np.testing.assert_array_equal(phase == 1, exceeded)
    # Eq. (24) and its explicit-Euler integral (from l_ref = 0 in the idle phase).
    sl = slice(p1[1], p1[2])
    np.testing.assert_allclose(ldot[sl], thres - tau[sl, axis], rtol=1e-14, atol=1e-12)
    assert np.all(np.sign(ldot[sl]) == -sign)
    np.testing.assert_allclose(l[sl], np.cumsum(DT * ldot[sl]), rtol=1e-12, atol=1e-12)
    assert np.all(l[: p0[2]] == 0.0) and np.all(ldot[: p0[2]] == 0.0)

    T, l2, ldot2, _, coef = _check_phase2(out, axis, p1, p2, beta)
    # C1 at t2: the first phase-2 tick continues the last phase-1 value and slope.
    k = p2[1]
    lddot_bound = (2 * abs(coef[2]) + 6 * abs(coef[3])) / T**2
    assert abs(ldot[k] - ldot2) <= DT * lddot_bound
    assert abs(l[k] - (l2 + DT * ldot2)) <= 0.5 * DT**2 * lddot_bound

    # Phase 3 (and the end of phase 2): l_ref = ldot_ref = 0, the state rests there.
    assert np.all(l[p3[1] :] == 0.0) and np.all(ldot[p3[1] :] == 0.0)
    assert int(st.phase[axis]) == 3
    # The other axes never leave idle.
    others = [i for i in range(3) if i != axis]
    assert np.all(out.phase[:, others] == 0)
    assert np.all(out.l_ref[:, others] == 0.0) and np.all(out.ldot_ref[:, others] == 0.0)


def test_phase2_peak_rate_relation_smooth_push():
    """Smooth release: the last phase-1 rate is O(dt), so the phase-2 peak rate ~ ldot_max."""
    beta = 0.4
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    _, out = _run_np(_params(0.8, beta), tau)
    _, p1, p2, _ = _segments(out.phase[:, 0])
    T, l2, ldot2, ldot_max, _ = _check_phase2(out, 0, p1, p2, beta)
    r = ldot2 * T / l2
    assert 0.0 <= r < 0.1  # ~ |dtau/dt| dt T / |l2|
    peak = np.max(np.abs(out.ldot_ref[p2[1] : p2[2], 0]))
    expected = ldot_max * float(cr.phase2_peak_rate_factor(r))
    assert expected * (1 - 1e-4) <= peak <= expected * (1 + 1e-12)
    assert peak == pytest.approx(ldot_max, rel=r / 6 + 1e-3)


def test_c1_with_abrupt_release():
    """A torque that drops at once leaves a large last phase-1 rate: phase 2 starts on it."""
    alpha, beta = 0.8, 0.4
    tau = np.zeros((N, 3))
    tau[(T_GRID >= 0.2) & (T_GRID < 0.3), 1] = 1.2 * TAU_MAX[1]
    _, out = _run_np(_params(alpha, beta), tau)
    segs = _segments(out.phase[:, 1])
    assert [s[0] for s in segs] == [0, 1, 2, 3]
    _, p1, p2, _ = segs
    T, l2, ldot2, ldot_max, coef = _check_phase2(out, 1, p1, p2, beta)
    assert ldot2 == pytest.approx((alpha - 1.2) * TAU_MAX[1], rel=1e-12)
    k = p2[1]
    lddot_bound = (2 * abs(coef[2]) + 6 * abs(coef[3])) / T**2
    jump_tol = DT * lddot_bound
    assert abs(out.ldot_ref[k, 1] - ldot2) <= jump_tol
    assert abs(ldot2) > 20 * jump_tol  # a zero initial slope (C0 only) would fail the check above
    # Peak rates: r = 3 / (2 beta) here, r > 3/sqrt(2): the initial (outward) rate dominates,
    # and the inward peak follows the documented factor.
    r = ldot2 * T / l2
    assert r == pytest.approx(1.5 / beta, rel=1e-9)
    rates = out.ldot_ref[p2[1] : p2[2], 1]
    inward = np.max(-np.sign(l2) * rates)
    expected = ldot_max * float(cr.phase2_peak_rate_factor(r))
    assert expected * (1 - 1e-4) <= inward <= expected * (1 + 1e-12)
    assert np.max(np.abs(rates)) <= abs(ldot2) * (1 + 1e-12)


def test_second_push_during_phase2_restarts_phase1():
    alpha, beta = 0.8, 0.4
    first = _bump(0.1, 0.3, 1.25 * TAU_MAX[0], 0)
    _, out1 = _run_np(_params(alpha, beta), first)
    _, _, p2, _ = _segments(out1.phase[:, 0])
    t_mid = 0.5 * (p2[1] + p2[2]) * DT
    # Second, weaker push: crosses 0.8 tau_max 0.059 s after its start, i.e. mid phase 2.
    both = _bump(t_mid - 0.059, 0.2, 1.0 * TAU_MAX[0], 0, first)
    _, out = _run_np(_params(alpha, beta), both)
    l, ldot = out.l_ref[:, 0], out.ldot_ref[:, 0]
    segs = _segments(out.phase[:, 0])
    assert [s[0] for s in segs] == [0, 1, 2, 1, 2, 3]
    _, p1a, _, p1b, p2b, p3 = segs

    k = p1b[1]  # restart tick: continues from the current (nonzero) l_ref of phase 2
    np.testing.assert_array_equal(l[:k], out1.l_ref[:k, 0])
    assert abs(l[k - 1]) > 0.3 * abs(l[p1a[2] - 1])
    thres = alpha * TAU_MAX[0]
    np.testing.assert_allclose(ldot[p1b[1] : p1b[2]], thres - both[p1b[1] : p1b[2], 0], atol=1e-12)
    np.testing.assert_allclose(
        l[p1b[1] : p1b[2]], l[k - 1] + np.cumsum(DT * ldot[p1b[1] : p1b[2]]), atol=1e-12
    )
    # The second phase 2 uses the peak rate of the second phase 1 only (running max reset).
    T2, l2, *_ = _check_phase2(out, 0, p1b, p2b, beta)
    peak_all = np.max(np.abs(ldot[p1a[1] : p1b[2]]))
    T_no_reset = 1.5 * abs(l2) / (beta * peak_all)
    assert T_no_reset + DT < T2
    assert np.all(l[p3[1] :] == 0.0)


def test_axes_are_independent():
    tau_x = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    tau_all = _bump(0.35, 0.25, 1.3 * TAU_MIN[1], 1, tau_x)
    tau_all = _bump(0.1, 0.2, 1.1 * TAU_MAX[2], 2, tau_all)
    params = cr.CamRefParams(alpha=jnp.array([0.8, 0.7, 0.9]), beta=jnp.array([0.4, 0.3, 0.5]))
    _, out_x = _run_np(params, tau_x)
    _, out = _run_np(params, tau_all)
    assert np.all(out_x.phase[:, 1:] == 0) and np.all(out_x.l_ref[:, 1:] == 0.0)
    for f in ("l_ref", "ldot_ref", "phase"):
        np.testing.assert_array_equal(getattr(out, f)[:, 0], getattr(out_x, f)[:, 0])
    for i in range(3):
        assert [s[0] for s in _segments(out.phase[:, i])] == [0, 1, 2, 3]


def test_larger_alpha_smaller_peak_cam():
    alphas = np.array([0.7, 0.8, 0.9])
    params = cr.CamRefParams(alpha=jnp.repeat(alphas[:, None], 3, 1), beta=jnp.full((3, 3), 0.4))
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    _, out = _run_batch(params, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT)
    peak = np.max(np.abs(np.asarray(out.l_ref[:, :, 0])), axis=1)
    n1 = np.sum(np.asarray(out.phase[:, :, 0]) == 1, axis=1)
    assert np.all(np.diff(peak) < 0) and peak[-1] > 0
    assert np.all(np.diff(n1) < 0)  # later activation, earlier end


def test_larger_beta_shorter_phase2():
    betas = np.array([0.3, 0.4, 0.5])
    params = cr.CamRefParams(alpha=jnp.full((3, 3), 0.8), beta=jnp.repeat(betas[:, None], 3, 1))
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    _, out = _run_batch(params, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT)
    phase = np.asarray(out.phase[:, :, 0])
    n2 = np.sum(phase == 2, axis=1)
    assert np.all(np.diff(n2) < 0)
    # Eq. (26)-(27): T ~ 1 / beta (phase 1 is the same for every beta).
    np.testing.assert_array_equal(phase[0] == 1, phase[2] == 1)
    np.testing.assert_allclose(n2 * betas, n2[0] * betas[0], atol=DT * n2[0] + betas[-1])


def test_vmap_over_params_equals_individual_runs():
    rng = np.random.default_rng(0)
    alpha = rng.uniform(0.6, 0.95, size=(3, 3))
    beta = rng.uniform(0.2, 0.6, size=(3, 3))
    tau = _bump(0.1, 0.3, 1.2 * TAU_MAX[0], 0)
    tau = _bump(0.2, 0.4, 1.3 * TAU_MIN[1], 1, tau)
    tau = _bump(0.5, 0.1, 1.1 * TAU_MAX[2], 2, tau)
    tau = _bump(0.8, 0.2, 1.1 * TAU_MIN[0], 0, tau)
    batch = cr.CamRefParams(alpha=jnp.asarray(alpha), beta=jnp.asarray(beta))
    st_b, out_b = _run_batch(batch, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT)
    assert len(set(map(tuple, np.asarray(out_b.phase).sum(axis=1).tolist()))) == 3  # distinct
    # Two compiled programs (the vmap over params, one run each): no solver, but l_ref is a
    # running sum over the N ticks and phase 2's cubic and duration are computed from it, so
    # the two programs' rounding (fused or not, contracted or not) may drift apart by up to
    # an ulp per tick: N 4 eps |v|_max per field (4 operations a tick). The phases are compared
    # exactly: their switches compare the same input torques with alpha tau_max (one product,
    # rounded alike), and a phase 2 would end a tick earlier or later only if T / dt lay
    # within that drift (~1e-12 relative) of an integer.
    eps = np.finfo(np.float64).eps
    for b in range(3):
        st, out = _run_np(cr.CamRefParams(jnp.asarray(alpha[b]), jnp.asarray(beta[b])), tau)
        for got, want in [(out_b, out), (st_b, st)]:
            for f in want._fields:
                g, w = np.asarray(getattr(got, f)[b]), np.asarray(getattr(want, f))
                np.testing.assert_allclose(
                    g, w, rtol=0, atol=N * 4 * eps * np.abs(w).max(), err_msg=f
                )


def _out_of(alpha, beta, tau):
    _, out = cr.rollout(cr.CamRefParams(alpha, beta), tau, TAU_MIN, TAU_MAX, DT)
    return out


@jax.jit
def _jvp_alpha(alpha, beta, tau, d_alpha):
    return jax.jvp(lambda a: _out_of(a, beta, tau), (alpha,), (d_alpha,))


@jax.jit
def _jvp_beta(alpha, beta, tau, d_beta):
    return jax.jvp(lambda b: _out_of(alpha, b, tau), (beta,), (d_beta,))


@jax.jit
def _jvp_tau(alpha, beta, tau, d_tau):
    return jax.jvp(lambda t: _out_of(alpha, beta, t), (tau,), (d_tau,))


def _fd_check(jvp_fn, fd_fn, x, dx, h):
    """jvp vs central finite differences where no phase switch moves within +-h."""
    out, tan = jvp_fn(x, dx)
    plus, minus = fd_fn(x + h * dx), fd_fn(x - h * dx)
    np.testing.assert_array_equal(np.asarray(plus.phase), np.asarray(out.phase))
    np.testing.assert_array_equal(np.asarray(minus.phase), np.asarray(out.phase))
    for f in ("l_ref", "ldot_ref"):
        t = np.asarray(getattr(tan, f))
        assert np.all(np.isfinite(t))
        fd = (np.asarray(getattr(plus, f)) - np.asarray(getattr(minus, f))) / (2 * h)
        np.testing.assert_allclose(t, fd, rtol=0, atol=1e-6 * np.max(np.abs(t)) + 1e-9)
    return out, tan


def _two_axis_push():
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    return jnp.asarray(_bump(0.3, 0.35, 1.2 * TAU_MIN[1], 1, tau))


def test_jvp_alpha_matches_finite_differences():
    alpha, beta, tau = jnp.array([0.8, 0.75, 0.9]), jnp.array([0.4, 0.35, 0.4]), _two_axis_push()
    d_alpha = jnp.array([1.0, 0.5, 0.0])
    out, tan = _fd_check(
        lambda a, da: _jvp_alpha(a, beta, tau, da),
        lambda a: _out_of(a, beta, tau),
        alpha,
        d_alpha,
        1e-6,
    )
    phase = np.asarray(out.phase)
    t_l = np.asarray(tan.l_ref)
    for i, p in itertools.product((0, 1), (1, 2)):  # nonzero in phases 1 and 2 (through T, l2)
        assert np.max(np.abs(t_l[phase[:, i] == p, i])) > 1e-3
    assert np.all(t_l[:, 2] == 0.0) and np.all(t_l[phase == 3] == 0.0)


def test_jvp_beta_and_tau_finite_and_match_fd():
    alpha, beta, tau = jnp.array([0.8, 0.75, 0.9]), jnp.array([0.4, 0.35, 0.4]), _two_axis_push()
    out, tan = _fd_check(
        lambda b, db: _jvp_beta(alpha, b, tau, db),
        lambda b: _out_of(alpha, b, tau),
        beta,
        jnp.array([1.0, 1.0, 1.0]),
        1e-6,
    )
    t_l, phase = np.asarray(tan.l_ref), np.asarray(out.phase)
    assert np.all(t_l[phase == 1] == 0.0) and np.max(np.abs(t_l[phase == 2])) > 1e-2
    # Tangent of the torque: a smooth bump on the push window (zero at its ends, so no switch
    # moves to first order at t1, t2 for this profile; FD with a small step confirms).
    d_tau = jnp.asarray(_bump(0.2, 0.3, 1.0, 0) + _bump(0.3, 0.35, 1.0, 1))
    _fd_check(
        lambda t, dt_: _jvp_tau(alpha, beta, t, dt_),
        lambda t: _out_of(alpha, beta, t),
        tau,
        d_tau,
        1e-6,
    )


def test_degenerate_phase2_is_finite():
    """l2 = 0 exactly and beta = 0 (ldot_max = 0): T = dt, one phase-2 tick, finite tangents."""
    dt, lim = 0.25, jnp.full(3, 2.0)
    tau = jnp.zeros((4, 3)).at[0].set(3.0)  # alpha = 0.5: ldot = 1 - 3 = -2 on the first tick
    state = cr.init_state()._replace(
        phase=jnp.full(3, 3, jnp.int32), l_ref=jnp.array([0.5, 1.0, 0.5])
    )
    alpha, beta = jnp.full(3, 0.5), jnp.array([0.4, 0.0, 0.4])  # y: beta = 0

    def f(a, b, t):
        return cr.rollout(cr.CamRefParams(a, b), t, -lim, lim, dt, state)[1]

    out = jax.jit(f)(alpha, beta, tau)
    np.testing.assert_array_equal(
        np.asarray(out.phase), [[1, 1, 1], [2, 2, 2], [3, 3, 3], [3, 3, 3]]
    )
    np.testing.assert_array_equal(np.asarray(out.l_ref[0]), [0.0, 0.5, 0.0])  # l2 = 0 on x, z
    assert np.all(np.asarray(out.l_ref[1:]) == 0.0) and np.all(np.asarray(out.ldot_ref[1:]) == 0.0)
    ones = jnp.ones(3)
    for tan in (
        jax.jvp(lambda a: f(a, beta, tau), (alpha,), (ones,))[1],
        jax.jvp(lambda b: f(alpha, b, tau), (beta,), (ones,))[1],
        jax.jvp(lambda t: f(alpha, beta, t), (tau,), (jnp.ones_like(tau),))[1],
    ):
        assert np.all(np.isfinite(np.asarray(tan.l_ref)))
        assert np.all(np.isfinite(np.asarray(tan.ldot_ref)))


def test_torque_limits_hand_computed():
    tau_min, tau_max = cr.torque_limits(
        780.0, jnp.array([-0.10, -0.12]), jnp.array([0.14, 0.12]), 20.0
    )
    # tau_x in [f y_min, f y_max], tau_y in [-f x_max, -f x_min], tau_z in [-20, 20].
    np.testing.assert_allclose(tau_min, [-93.6, -109.2, -20.0], rtol=1e-14)
    np.testing.assert_allclose(tau_max, [93.6, 78.0, 20.0], rtol=1e-14)
    np.testing.assert_allclose(tau_min, TAU_MIN, rtol=1e-14)
    np.testing.assert_allclose(tau_max, TAU_MAX, rtol=1e-14)
    # At the limits the CoP p_v = (-tau_y, tau_x) / f_z of eq. (22) sits on the rectangle edges.
    f = 780.0
    np.testing.assert_allclose([-tau_max[1] / f, -tau_min[1] / f], [-0.10, 0.14], rtol=1e-14)
    np.testing.assert_allclose([tau_min[0] / f, tau_max[0] / f], [-0.12, 0.12], rtol=1e-14)
    # No contact (f_z <= 0): zero xy limits; z limits unchanged. Batched under vmap.
    lo, hi = jax.vmap(cr.torque_limits, in_axes=(0, None, None, None))(
        jnp.array([-50.0, 0.0, 100.0]), jnp.array([-0.1, -0.05]), jnp.array([0.2, 0.05]), 5.0
    )
    np.testing.assert_allclose(lo, [[0, 0, -5], [0, 0, -5], [-5, -20, -5]], atol=1e-12)
    np.testing.assert_allclose(hi, [[0, 0, 5], [0, 0, 5], [5, 10, 5]], atol=1e-12)


def test_init_state_and_params_make():
    st = cr.init_state(jnp.float32)
    assert st.phase.dtype == jnp.int32 and st.l_ref.dtype == jnp.float32
    assert all(x.shape == (3,) for x in st)
    assert np.all(np.asarray(cr.init_state().phase) == 0)
    p = cr.CamRefParams.make(alpha=(0.7, 0.8, 0.9), beta=0.4)
    np.testing.assert_allclose(p.alpha, [0.7, 0.8, 0.9])
    np.testing.assert_allclose(p.beta, [0.4, 0.4, 0.4])


# --------------------------------------------------------------------------------------------
# Smoothed threshold logic (``smoothing`` > 0, for gradients; cam_push.studies.gradients)

_run_smooth = jax.jit(cr.rollout, static_argnames=("smoothing",))


def test_smoothing_zero_is_the_exact_logic_and_small_smoothing_converges():
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    p = _params(0.8, 0.4)
    _, exact = _run_np(p, tau)
    _, zero = _run_smooth(p, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT, None, smoothing=0.0)
    # bits, legitimately: smoothing=0.0 traces the same program as the default (the same
    # computation compiled from the same HLO), not another one
    np.testing.assert_array_equal(np.asarray(zero.l_ref), exact.l_ref)
    errs = []
    for k in (1.0, 0.1, 0.01):
        _, sm = _run_smooth(p, jnp.asarray(tau), TAU_MIN, TAU_MAX, DT, None, smoothing=k)
        errs.append(np.abs(np.asarray(sm.l_ref) - exact.l_ref).max())
    peak = np.abs(exact.l_ref).max()
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-3 * peak, (errs, peak)
    # and the smoothing is not a no-op (a test that cannot fail would not)
    assert errs[0] > 1e-4 * peak


def test_smoothing_makes_l_ref_continuous_in_alpha_at_the_crossing():
    """A bump that just touches alpha tau_max: the exact logic switches phase 1 on at a
    threshold alpha, the smoothed output varies smoothly (its jvp matches central differences)."""
    peak = 0.8 * TAU_MAX[0]
    tau = jnp.asarray(_bump(0.2, 0.3, peak, 0))
    k = 2.0  # N m

    def l_end(a):
        p = cr.CamRefParams(alpha=jnp.array([a, 0.9, 0.9]), beta=jnp.full(3, 0.4))
        _, out = cr.rollout(p, tau, TAU_MIN, TAU_MAX, DT, None, smoothing=k)
        return out.l_ref[400, 0]

    a0 = 0.8  # alpha tau_max = peak: exactly at the crossing
    _, d_ad = jax.jvp(l_end, (a0,), (1.0,))
    h = 1e-5
    d_fd = (l_end(a0 + h) - l_end(a0 - h)) / (2 * h)
    assert np.isfinite(float(d_ad)) and abs(float(d_ad)) > 0
    assert float(d_ad) == pytest.approx(float(d_fd), rel=1e-4)


# --------------------------------------------------------------------------------------------
# Storage bound (``CamRefParams.l_max``; not in the paper, docs/cam.md)


def _long_push_y():
    """On y: 1.2 tau_min for 0.5 s (excess 0.4 |tau_min| = 43.68 N m past alpha = 0.8), then a
    0.1 s repeat at 0.9 s."""
    tau = np.zeros((N, 3))
    tau[(T_GRID >= 0.1) & (T_GRID < 0.6), 1] = 1.2 * TAU_MIN[1]
    tau[(T_GRID >= 0.9) & (T_GRID < 1.0), 1] = 1.2 * TAU_MIN[1]
    return tau


def test_storage_bound_inf_is_the_paper_generator():
    tau = _bump(0.2, 0.3, 1.25 * TAU_MAX[0], 0)
    tau = _bump(0.35, 0.25, 1.3 * TAU_MIN[1], 1, tau)
    _, ref = _run_np(_params(0.8, 0.4), tau)
    _, out = _run_np(cr.CamRefParams.make(0.8, 0.4, l_max=np.inf), tau)
    for name in ("l_ref", "ldot_ref", "phase"):
        np.testing.assert_array_equal(getattr(out, name), getattr(ref, name))


def test_storage_bound_ends_phase1_and_waits_for_the_band():
    alpha, beta, lm = 0.8, 0.4, 2.0
    tau = _long_push_y()
    rate = alpha * TAU_MIN[1] - tau[200, 1]  # eq. (24): 43.68 N m, l_ref rising
    _, paper = _run_np(_params(alpha, beta), tau)
    # The paper's phase 1 lasts the whole push, and its long phase 2 the second push interrupts.
    assert _segments(paper.phase[:, 1])[:4] == [
        (0, 0, 100),
        (1, 100, 600),
        (2, 600, 900),
        (1, 900, 1000),
    ]

    st, out = _run_np(cr.CamRefParams.make(alpha, beta, l_max=(np.inf, lm, np.inf)), tau)
    l, ldot = out.l_ref[:, 1], out.ldot_ref[:, 1]
    segs = _segments(out.phase[:, 1])
    assert [s[0] for s in segs] == [0, 1, 2, 3, 1, 2, 3]
    _, p1a, p2a, p3a, p1b, p2b, _ = segs
    # Phase 1 builds CAM at the rate of eq. (24) until |l_ref| reaches l_max, then ends.
    n1 = int(np.ceil(lm / (rate * DT) - 1e-9))
    assert p1a == (1, 100, 100 + n1)
    np.testing.assert_allclose(ldot[p1a[1] : p1a[2] - 1], rate, rtol=1e-12)
    assert l[p1a[2] - 1] == lm and np.max(np.abs(l[: p1a[2]])) == lm
    assert 0 < ldot[p1a[2] - 1] <= rate  # the rate realized on the last tick: the C1 slope
    # Phase 2 is eqs. (25)-(27) from there, although the ankle torque is still past the
    # threshold; no phase 1 restarts until the torque has been back inside the band.
    T, l2, ldot2, *_ = _check_phase2(out, 1, p1a, p2a, beta)
    # ... whose C1 continuation overshoots the bound by the documented factor
    g = float(cr.phase2_overshoot_factor(ldot2 * T / l2))
    assert 1.1 < g < 1.4
    assert lm * g * (1 - 1e-4) <= np.max(l[p2a[1] : p2a[2]]) <= lm * g * (1 + 1e-12)
    assert p2a[2] < 600 and p3a[2] == 900
    assert np.all(l[p3a[1] : p3a[2]] == 0.0)
    # A new excursion (0.9 s) starts phase 1 again and meets the bound again.
    assert p1b[1] == 900 and l[p1b[2] - 1] == lm
    _check_phase2(out, 1, p1b, p2b, beta)
    assert bool(np.all(np.asarray(st.armed)))  # re-armed once the torque came back
    # The other axes: no torque, nothing happens.
    assert np.all(out.phase[:, [0, 2]] == 0) and np.all(out.l_ref[:, [0, 2]] == 0.0)


def test_storage_bound_under_vmap_and_jvp():
    tau = jnp.asarray(_long_push_y())
    lms = jnp.array([[np.inf, 1.0, np.inf], [np.inf, 3.0, np.inf]])
    batch = cr.CamRefParams(alpha=jnp.full((2, 3), 0.8), beta=jnp.full((2, 3), 0.4), l_max=lms)
    _, out = _run_batch(batch, tau, TAU_MIN, TAU_MAX, DT)
    for b in range(2):
        _, one = _run_np(cr.CamRefParams.make(0.8, 0.4, l_max=lms[b]), tau)
        np.testing.assert_array_equal(np.asarray(out.l_ref[b]), one.l_ref)
        np.testing.assert_array_equal(np.asarray(out.phase[b]), one.phase)
    assert (
        np.abs(np.asarray(out.l_ref[0, :, 1])).max() < np.abs(np.asarray(out.l_ref[1, :, 1])).max()
    )

    def peak_time_integral(lm):
        p = cr.CamRefParams.make(0.8, 0.4, l_max=(np.inf, lm, np.inf))
        return jnp.sum(cr.rollout(p, tau, TAU_MIN, TAU_MAX, DT)[1].l_ref[:, 1]) * DT

    _, d_ad = jax.jvp(peak_time_integral, (2.0,), (1.0,))
    h = 1e-6
    d_fd = (peak_time_integral(2.0 + h) - peak_time_integral(2.0 - h)) / (2 * h)
    assert np.isfinite(float(d_ad)) and float(d_ad) > 0
    assert float(d_ad) == pytest.approx(float(d_fd), rel=1e-3)


def test_storage_bound_no_restart_inside_the_phase2_overshoot():
    """The torque dips into the band just after the bound ended phase 1 and leaves it again
    while phase 2's C1 hump is above l_max: phase 1 must not restart there (it would clip l_ref
    back to l_max in one tick, 0.6 N m s here, and spike its rate). It restarts once |l_ref| is
    back below the bound."""
    alpha, beta, lm = 0.8, 0.4, 2.0
    tau = np.zeros((N, 3))
    n1 = int(np.ceil(lm / ((1.2 - alpha) * -TAU_MIN[1] * DT) - 1e-9))  # ticks to the bound
    on = (T_GRID >= 0.1) & (T_GRID < 0.6)
    tau[on, 1] = 1.2 * TAU_MIN[1]
    dip = 100 + n1 + 40  # 40 ms into phase 2, on the rise of the hump
    tau[dip : dip + 3, 1] = 0.0
    _, out = _run_np(cr.CamRefParams.make(alpha, beta, l_max=(np.inf, lm, np.inf)), tau)
    l, ph = out.l_ref[:, 1], out.phase[:, 1]
    assert np.abs(l[dip + 3]) > lm  # the hump is above the bound when the torque leaves again
    step = np.abs(np.diff(l))
    assert step.max() <= (1.2 - alpha) * -TAU_MIN[1] * DT * (1 + 1e-9), step.max()
    segs = _segments(ph)
    assert [s[0] for s in segs][:4] == [0, 1, 2, 1]  # phase 2 runs on through the hump ...
    p2 = segs[2]
    assert np.abs(l[p2[2] - 1]) < lm <= np.max(np.abs(l[p2[1] : p2[2]]))  # ... until below l_max
