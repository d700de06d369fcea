"""Centroidal dynamics vs MuJoCo's C functions (mj_angmomMat, mj_jacSubtreeCom, mj_jacSite, ...).

Twenty random configurations and velocities, evaluated in one vmapped, jitted call, float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cam_push import dynamics as dyn

N_SAMPLES = 20
RTOL = 1e-9


def _random_states(m, rng):
    """The ``stand`` keyframe at rest, then ``N_SAMPLES`` random configurations and velocities."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    out = [d]
    for _ in range(N_SAMPLES):
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
        d.qpos[:3] += rng.normal(0, 0.1, 3)
        quat = rng.normal(size=4)
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        lo, hi = m.jnt_range[1:].T
        d.qpos[7:] = rng.uniform(lo, hi)
        d.qvel[:] = rng.normal(0, 1.0, m.nv)
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


@pytest.fixture(scope="module")
def samples(toro_model, mjx_model, model_idx):
    m = toro_model
    ds = _random_states(m, np.random.default_rng(1234))
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[mjx.put_data(m, d, impl="jax") for d in ds])

    @jax.jit
    @jax.vmap
    def evaluate(dx):
        dx = mjx.forward(mjx_model, dx)
        frame = dyn.centroidal_frame(mjx_model, dx, model_idx)
        mq = dyn.inertia_matrix(mjx_model, dx)
        pd = dyn.paper_dynamics(frame, mq, model_idx)
        return dict(
            frame=frame,
            paper=pd,
            mq=mq,
            com=dyn.com(mjx_model, dx),
            cam=dyn.cam(mjx_model, dx),  # the (mx, dx) form: mask derived from the model
            cmm=dyn.cam_matrix(mjx_model, dx, model_idx),
            jcom=dyn.com_jacobian(mjx_model, dx, model_idx),
            qvel=dx.qvel,
        )

    return ds, jax.tree.map(np.asarray, evaluate(batch))


def _rel(a, b):
    return np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b)))


def test_cam_matrix_matches_mj_angmomMat(toro_model, samples):
    ds, out = samples
    for k, d in enumerate(ds):
        ref = np.zeros((3, toro_model.nv))
        mujoco.mj_angmomMat(toro_model, d, ref, 1)
        assert _rel(out["cmm"][k], ref) < RTOL
        assert _rel(out["frame"].cmm[k], ref) < RTOL
        assert _rel(out["cam"][k], ref @ d.qvel) < RTOL


def test_com_and_com_jacobian(toro_model, samples):
    ds, out = samples
    for k, d in enumerate(ds):
        assert _rel(out["com"][k], d.subtree_com[1]) < RTOL
        ref = np.zeros((3, toro_model.nv))
        mujoco.mj_jacSubtreeCom(toro_model, d, ref, 1)
        assert _rel(out["jcom"][k], ref) < RTOL
        assert _rel(out["frame"].com_vel[k], ref @ d.qvel) < RTOL


def test_sole_jacobians_match_mj_jacSite(toro_model, model_idx, samples):
    ds, out = samples
    for k, d in enumerate(ds):
        for i, sid in enumerate(model_idx.sole_sites):
            jp, jr = np.zeros((3, toro_model.nv)), np.zeros((3, toro_model.nv))
            mujoco.mj_jacSite(toro_model, d, jp, jr, sid)
            assert _rel(out["frame"].jac_soles[k, i], np.vstack([jp, jr])) < RTOL
            body = np.zeros((3, toro_model.nv)), np.zeros((3, toro_model.nv))
            mujoco.mj_jacBody(toro_model, d, *body, model_idx.sole_bodies[i])
            assert _rel(out["frame"].jac_soles[k, i, 3:], body[1]) < RTOL  # same rigid body


def test_inertia_matrix_matches_mj_fullM(toro_model, samples):
    ds, out = samples
    for k, d in enumerate(ds):
        ref = np.zeros((toro_model.nv, toro_model.nv))
        mujoco.mj_fullM(toro_model, d, ref)
        assert _rel(out["mq"][k], ref) < RTOL


def test_paper_coordinates(toro_model, model_idx, samples):
    ds, out = samples
    rng = np.random.default_rng(7)
    fr, pd = out["frame"], out["paper"]
    for k, d in enumerate(ds):
        v = rng.normal(size=toro_model.nv)
        nu = np.concatenate([fr.jac_com[k] @ v, fr.rot_base[k] @ v[3:6], v[6:]])
        assert _rel(pd.t_inv[k] @ nu, v) < RTOL  # T^-1 is the inverse of T
        # A_bar @ (J @ nu) == A @ qvel (eq. 3)
        xdot = pd.task_jac[k] @ nu
        assert _rel(pd.a_bar[k] @ xdot, fr.cmm[k] @ v) < 1e-8
        assert _rel(xdot, pd.task_jac_qvel[k] @ v) < RTOL
        # kinetic energy is coordinate-free: nu' M_nu nu == qvel' M qvel
        assert nu @ pd.mass_matrix[k] @ nu == pytest.approx(v @ out["mq"][k] @ v, rel=1e-10)
        # sole twists: Ad nu_c + J' qdot, with Ad = [[I, -skew(p - c)], [0, I]]
        for i in range(2):
            off = fr.sole_pos[k, i] - fr.com[k]
            ad = np.block([[np.eye(3), -np.asarray(dyn.skew(off))], [np.zeros((3, 3)), np.eye(3)]])
            assert _rel(pd.adjoint[k, 6 * i : 6 * i + 6], ad) < 1e-8
        # the CoM rows of gravity in nu coordinates are -w_g and nothing else (eq. 1)
        g_qvel = -np.einsum("bij,b->j", _body_jp(toro_model, d), toro_model.body_mass) * (-9.81)
        g_nu = pd.t_inv[k].T @ g_qvel
        assert _rel(g_nu[3:], np.zeros(toro_model.nv - 3)) < 1e-8
        assert g_nu[2] == pytest.approx(toro_model.body_subtreemass[0] * 9.81, rel=1e-9)


def test_task_jac_solve_inverts_eq_2_with_one_factorization(samples):
    """``task_jac_solve`` (``nu = J^-1 xdot`` through the tick's one LU of ``J_x``) against a
    direct solve with J, for one and two right-hand sides; its tangent w.r.t. ``J_x`` (the
    custom linear solve's, which reuses the factors) against central finite differences."""
    _, out = samples
    rng = np.random.default_rng(8)
    for k in (0, 3, 11):
        fr = jax.tree.map(lambda v, k=k: jnp.asarray(v[k]), out["frame"])
        pd = jax.tree.map(lambda v, k=k: jnp.asarray(v[k]), out["paper"])
        b = rng.normal(size=(pd.task_jac.shape[0], 2))
        ref = np.linalg.solve(np.asarray(pd.task_jac), b)
        assert _rel(np.asarray(dyn.task_jac_solve(fr, pd, jnp.asarray(b))), ref) < 1e-9
        assert _rel(np.asarray(dyn.task_jac_solve(fr, pd, jnp.asarray(b[:, 0]))), ref[:, 0]) < 1e-9
        da = rng.normal(size=pd.task_jac_qvel.shape)

        def f(t, fr=fr, pd=pd, b=b, da=da):
            jx = pd.task_jac_qvel + t * da
            lu, piv = jax.scipy.linalg.lu_factor(jax.lax.stop_gradient(jx))
            p = pd._replace(task_jac_qvel=jx, task_jac_lu=lu, task_jac_piv=piv)
            return dyn.task_jac_solve(fr, p, jnp.asarray(b))

        _, tangent = jax.jvp(f, (0.0,), (1.0,))
        h = 1e-6
        fd = (np.asarray(f(h)) - np.asarray(f(-h))) / (2 * h)
        assert np.abs(fd).max() > 1e-3  # the derivative is not trivially zero
        assert _rel(np.asarray(tangent), fd) < 1e-6


def _body_jp(m, d):
    """(nbody, 3, nv) COM Jacobians from mj_jacBodyCom, transposed for the gravity check."""
    out = np.zeros((m.nbody, 3, m.nv))
    for b in range(1, m.nbody):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacBodyCom(m, d, jp, None, b)
        out[b] = jp
    return out


def test_task_jacobian_invertible_near_stand(toro_model, model_idx, samples):
    _, out = samples
    s = np.linalg.svd(out["paper"].task_jac[0], compute_uv=False)  # sample 0 is `stand`
    assert s[-1] > 1e-2 and s[0] / s[-1] < 1e4
    assert out["paper"].task_jac.shape[1:] == (toro_model.nv, toro_model.nv)
    assert len(model_idx.free_dofs) == 27 - 12
