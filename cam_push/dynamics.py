"""Centroidal dynamics of the floating-base humanoid in JAX (paper Sec. II-A, eqs. 1-3).

Every function is pure in ``(mx, dx)``: an ``mjx.Model`` and an ``mjx.Data`` on which forward
kinematics and ``com_pos`` have run (``mjx.forward`` or ``mjx.kinematics`` + ``mjx.com_pos``).
All vectors are in world-aligned axes unless stated otherwise.

Coordinates. MuJoCo's generalized velocity is ``qvel = (v_b, w_b^B, qdot)``: the pelvis origin's
linear velocity in world axes, the pelvis angular velocity **in the pelvis (body) frame**, and the
``n`` joint rates. The paper uses ``nu_c = (xdot_c, w_b, qdot)`` with the CoM velocity and the
pelvis angular velocity in **world** axes (eq. 1). The two are related by ``nu = T qvel``::

        [ J_com          ]          J_com: (3, nv), CoM Jacobian; its first 3 columns are I
    T = [ 0   R_b   0    ]          R_b: pelvis rotation (body -> world)
        [ 0   0     I_n  ]

Generalized forces transform covariantly (``f_nu = T^-T f_qvel``), so joint torques are the same
numbers in both coordinates and gravity acts only on the CoM rows in ``nu`` coordinates, as -w_g
in eq. (1). The task coordinates of eq. (2) are
``xdot = (xdot_c, w_b, nu_r, nu_l, qdot_f)`` with the sole twists ``nu_i = (v_i, w_i)`` (world
axes, at each sole site) and the joints not in the legs, ``qdot_f``. We build the task Jacobian in
qvel coordinates, ``J_x = d xdot / d qvel``, and the paper's ``J = J_x T^-1``.

Single support uses the same ``J``: both soles stay task coordinates (the swing sole is held by a
Cartesian impedance, ref. [22]; its translational velocity is an optimized DoF of the motion
optimization), and only the contact set of the wrench distribution changes (``wbc``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.linalg import lu_factor, lu_solve
from mujoco import mjx
from mujoco.mjx._src import smooth as mjx_smooth
from mujoco.mjx._src.types import DisableBit

from cam_push.robot import toro

__all__ = [
    "CentroidalFrame",
    "CommandedMotion",
    "ModelIndex",
    "PaperDynamics",
    "body_jacobians",
    "cam",
    "cam_matrix",
    "centroidal_frame",
    "com",
    "com_jacobian",
    "commanded_motion",
    "inertia_matrix",
    "model_index",
    "nu_to_qvel",
    "paper_dynamics",
    "qvel_to_nu",
    "site_jacobian",
    "skew",
    "task_jac_solve",
    "task_jac_solve_qvel",
    "task_jacobian_mj",
    "task_jacobian_qvel",
    "velocity_products",
]


@dataclasses.dataclass(frozen=True)
class ModelIndex:
    """Static index sets of the TORO model (hashable: may be a jit static argument).

    Derived from the ``MjModel`` once by ``model_index``; nothing elsewhere hard-codes offsets.
    """

    nv: int
    nbody: int
    base_body: int  # body id of the pelvis ("hip" in the paper)
    sole_sites: tuple[int, int]  # (right, left) site ids on the sole contact surfaces
    sole_bodies: tuple[int, int]
    push_site: int
    joint_dofs: tuple[int, ...]  # dof (qvel) index of each of the n actuated joints, motor order
    joint_qpos: tuple[int, ...]  # qpos index of the same joints
    leg_dofs: tuple[int, ...]  # the 12 leg joints (right then left), dof indices
    free_dofs: tuple[int, ...]  # the n - 12 joints of q_f (waist, arms, neck), dof indices
    # body_dof_mask[b][j]: dof j moves body b (dof j belongs to b or one of b's ancestors)
    body_dof_mask: tuple[tuple[bool, ...], ...]

    @property
    def n(self) -> int:
        return len(self.joint_dofs)

    @property
    def free_qpos(self) -> np.ndarray:
        """qpos indices of the free joints q_f, in ``free_dofs`` order."""
        return np.array([self.joint_qpos[i] for i in self.joint_slot(self.free_dofs)], np.int32)

    def joint_slot(self, dofs) -> np.ndarray:
        """Positions in the joint vector (0..n-1) of the given dof indices."""
        where = {d: i for i, d in enumerate(self.joint_dofs)}
        return np.array([where[d] for d in dofs], dtype=np.int32)


def model_index(m: mujoco.MjModel) -> ModelIndex:
    """Build the ``ModelIndex`` of the (TORO) ``MjModel`` ``m``."""
    if m.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE or m.jnt_dofadr[0] != 0:
        raise ValueError("model must start with a free joint on the base body")
    act_joints = [int(m.actuator_trnid[i, 0]) for i in range(m.nu)]
    joint_dofs = tuple(int(m.jnt_dofadr[j]) for j in act_joints)
    joint_qpos = tuple(int(m.jnt_qposadr[j]) for j in act_joints)
    leg = tuple(int(i) for i in toro.dof_indices(m, toro.LEG_JOINTS))
    free = tuple(d for d in joint_dofs if d not in leg)
    mask = np.zeros((m.nbody, m.nv), dtype=bool)
    for b in range(m.nbody):
        a = b
        while a > 0:
            mask[b, m.dof_bodyid == a] = True
            a = m.body_parentid[a]

    def sid(name):
        return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name))

    sole_sites = (sid(toro.SOLE_SITES[0]), sid(toro.SOLE_SITES[1]))
    return ModelIndex(
        nv=int(m.nv),
        nbody=int(m.nbody),
        base_body=int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, toro.BASE_BODY)),
        sole_sites=sole_sites,
        sole_bodies=tuple(int(m.site_bodyid[s]) for s in sole_sites),
        push_site=sid(toro.PUSH_SITE),
        joint_dofs=joint_dofs,
        joint_qpos=joint_qpos,
        leg_dofs=leg,
        free_dofs=free,
        body_dof_mask=tuple(tuple(bool(v) for v in row) for row in mask),
    )


def skew(v: jax.Array) -> jax.Array:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``. ``v: (..., 3) -> (..., 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def com(mx: mjx.Model, dx: mjx.Data) -> jax.Array:
    """Whole-body CoM ``x_c: (3,)`` m, world frame (mass-weighted body COMs ``xipos``)."""
    mass = mx.body_mass
    return jnp.einsum("b,bi->i", mass, dx.xipos) / jnp.sum(mass)


def _body_dof_mask(mx: mjx.Model, idx: ModelIndex | None) -> np.ndarray:
    """``(nbody, nv)`` ancestor mask: from ``idx`` if given, else from the model's (static, numpy)
    tree arrays."""
    if idx is not None:
        return np.array(idx.body_dof_mask, dtype=np.float64)
    parent, dof_body = np.asarray(mx.body_parentid), np.asarray(mx.dof_bodyid)
    mask = np.zeros((len(parent), len(dof_body)))
    for b in range(len(parent)):
        a = b
        while a > 0:
            mask[b, dof_body == a] = 1.0
            a = parent[a]
    return mask


def body_jacobians(
    mx: mjx.Model, dx: mjx.Data, idx: ModelIndex | None = None
) -> tuple[jax.Array, jax.Array]:
    """Jacobians of every body's COM point: ``(jp, jr)``, each ``(nbody, 3, nv)``.

    ``jp[b] @ qvel`` is the world linear velocity of ``xipos[b]``; ``jr[b] @ qvel`` the body's world
    angular velocity. Built from MuJoCo's ``cdof`` (motion axes at the root subtree COM) and the
    static ancestor mask (precomputed in ``idx`` if given), which is what ``mj_jacBody`` does one
    body at a time.
    """
    mask = jnp.asarray(_body_dof_mask(mx, idx), dtype=dx.cdof.dtype)
    ref = dx.subtree_com[mx.body_rootid]  # (nbody, 3) reference point of cdof per body
    ang, lin = dx.cdof[:, :3], dx.cdof[:, 3:]  # (nv, 3)
    off = dx.xipos - ref  # (nbody, 3)
    # v_point = v_ref + w x (p - ref)  =>  column j: lin_j + ang_j x off_b = lin_j - off_b x ang_j
    jp = lin.T[None] - jnp.einsum("bik,kj->bij", skew(off), ang.T)
    jp = jp * mask[:, None, :]
    jr = ang.T[None] * mask[:, None, :]
    return jp, jr


def com_jacobian(mx: mjx.Model, dx: mjx.Data, idx: ModelIndex | None = None) -> jax.Array:
    """CoM Jacobian ``J_com: (3, nv)``: ``xdot_c = J_com @ qvel`` (m/s, world)."""
    jp, _ = body_jacobians(mx, dx, idx)
    mass = mx.body_mass
    return jnp.einsum("b,bij->ij", mass, jp) / jnp.sum(mass)


def cam_matrix(mx: mjx.Model, dx: mjx.Data, idx: ModelIndex | None = None) -> jax.Array:
    """Rotational part of the centroidal momentum matrix ``A: (3, nv)`` (eq. 3), qvel coords.

    ``cam = A @ qvel`` is the angular momentum about the whole-body CoM, world-aligned axes,
    N m s. Equals MuJoCo's ``mj_angmomMat(m, d, A, root_body)``.
    """
    jp, jr = body_jacobians(mx, dx, idx)
    c = com(mx, dx)
    mass = mx.body_mass
    # Body inertia in world axes about its COM: R I R^T, with R = ximat (principal axes).
    rot = dx.ximat  # (nbody, 3, 3)
    iw = jnp.einsum("bij,bj,bkj->bik", rot, mx.body_inertia, rot)
    lin_part = jnp.einsum("b,bik,bkj->bij", mass, skew(dx.xipos - c), jp)
    ang_part = jnp.einsum("bik,bkj->bij", iw, jr)
    return jnp.sum(lin_part + ang_part, axis=0)


def cam(mx: mjx.Model, dx: mjx.Data, idx: ModelIndex | None = None) -> jax.Array:
    """Centroidal angular momentum ``l_c: (3,)`` N m s about the CoM, world axes (eq. 3)."""
    return cam_matrix(mx, dx, idx) @ dx.qvel


def site_jacobian(mx: mjx.Model, dx: mjx.Data, site_id: int) -> jax.Array:
    """Twist Jacobian of a site: ``(6, nv)``, rows (linear; angular), world axes, at the site."""
    jp, jr = mjx._src.support.jac(mx, dx, dx.site_xpos[site_id], mx.site_bodyid[site_id])
    return jnp.concatenate([jp.T, jr.T], axis=0)


def inertia_matrix(mx: mjx.Model, dx: mjx.Data) -> jax.Array:
    """Dense joint-space inertia ``M: (nv, nv)`` in qvel coordinates (with armature)."""
    return mjx._src.support.full_m(mx, dx)


# ---------------------------------------------------------------------------------------------
# The paper's coordinates.


class CentroidalFrame(NamedTuple):
    """Kinematic quantities of one tick, qvel coordinates (shapes for nv = n + 6)."""

    com: jax.Array  # (3,) m, world
    com_vel: jax.Array  # (3,) m/s, world
    jac_com: jax.Array  # (3, nv)
    rot_base: jax.Array  # (3, 3) pelvis rotation R_b, body -> world
    omega_base: jax.Array  # (3,) rad/s, world axes
    cmm: jax.Array  # (3, nv) rotational CMM A in qvel coordinates
    cam: jax.Array  # (3,) N m s about the CoM, world axes
    sole_pos: jax.Array  # (2, 3) m, (right, left) sole contact-surface centres, world
    sole_rot: jax.Array  # (2, 3, 3) sole frames, site -> world
    jac_soles: jax.Array  # (2, 6, nv) sole twist Jacobians (linear; angular), world axes


def centroidal_frame(mx: mjx.Model, dx: mjx.Data, idx: ModelIndex) -> CentroidalFrame:
    """Evaluate the CoM, CMM and sole Jacobians once, for reuse by the controller."""
    jp, jr = body_jacobians(mx, dx, idx)
    mass = mx.body_mass
    total = jnp.sum(mass)
    c = jnp.einsum("b,bi->i", mass, dx.xipos) / total
    jac_com = jnp.einsum("b,bij->ij", mass, jp) / total
    rot = dx.ximat
    iw = jnp.einsum("bij,bj,bkj->bik", rot, mx.body_inertia, rot)
    cmm = jnp.sum(
        jnp.einsum("b,bik,bkj->bij", mass, skew(dx.xipos - c), jp)
        + jnp.einsum("bik,bkj->bij", iw, jr),
        axis=0,
    )
    sites = np.array(idx.sole_sites)
    jac_soles = jnp.stack([site_jacobian(mx, dx, int(s)) for s in sites])
    rb = dx.xmat[idx.base_body]
    return CentroidalFrame(
        com=c,
        com_vel=jac_com @ dx.qvel,
        jac_com=jac_com,
        rot_base=rb,
        omega_base=rb @ dx.qvel[3:6],
        cmm=cmm,
        cam=cmm @ dx.qvel,
        sole_pos=dx.site_xpos[sites],
        sole_rot=dx.site_xmat[sites],
        jac_soles=jac_soles,
    )


def _t_inv(frame: CentroidalFrame, n: int) -> jax.Array:
    """``T^-1: (nv, nv)`` with qvel = T^-1 nu (closed form; J_com's first block is I)."""
    jc, rb = frame.jac_com, frame.rot_base
    nv = n + 6
    ti = jnp.zeros((nv, nv), dtype=jc.dtype)
    ti = ti.at[0:3, 0:3].set(jnp.eye(3, dtype=jc.dtype))
    ti = ti.at[0:3, 3:6].set(-jc[:, 3:6] @ rb.T)
    ti = ti.at[0:3, 6:].set(-jc[:, 6:])
    ti = ti.at[3:6, 3:6].set(rb.T)
    return ti.at[6:, 6:].set(jnp.eye(n, dtype=jc.dtype))


def qvel_to_nu(frame: CentroidalFrame, qvel: jax.Array) -> jax.Array:
    """``nu = (xdot_c, w_b (world), qdot): (nv,)`` from MuJoCo's ``qvel: (nv,)``."""
    return jnp.concatenate([frame.jac_com @ qvel, frame.rot_base @ qvel[3:6], qvel[6:]])


def nu_to_qvel(frame: CentroidalFrame, nu: jax.Array) -> jax.Array:
    """Inverse of ``qvel_to_nu``."""
    return _t_inv(frame, nu.shape[0] - 6) @ nu


class PaperDynamics(NamedTuple):
    """The quantities of eqs. (1)-(3), (8)-(9) in the paper's coordinates (nbar = nv = n + 6)."""

    t_inv: jax.Array  # (nbar, nbar): qvel = T^-1 nu
    task_jac: jax.Array  # (nbar, nbar): J of eq. (2), xdot = J nu
    task_jac_qvel: jax.Array  # (nbar, nbar): J_x, xdot = J_x qvel
    # (nbar, nbar) and (nbar,) int32: LU factors and pivots of stop_gradient(J_x)
    # (jax.scipy.linalg.lu_factor), shared by every solve with J_x or J (task_jac_solve)
    task_jac_lu: jax.Array
    task_jac_piv: jax.Array
    a_bar: jax.Array  # (3, nbar): A J^-1 of eq. (3), cam = a_bar @ xdot
    mass_matrix: jax.Array  # (nbar, nbar): M of eq. (1) in nu coordinates, T^-T M_qvel T^-1
    mass_matrix_qvel: jax.Array  # (nv, nv): M_qvel, MuJoCo's inertia (armature included)
    adjoint: jax.Array  # (12, 6): Ad, sole twists' dependence on nu_c = (xdot_c, w_b)
    leg_jac: jax.Array  # (12, n): J', sole twists' dependence on qdot (eq. 9)


def task_jacobian_qvel(frame: CentroidalFrame, idx: ModelIndex) -> jax.Array:
    """``J_x: (nbar, nv)`` mapping qvel to the task velocities xdot of eq. (2)."""
    nv = idx.nv
    dt = frame.jac_com.dtype
    base_rot = jnp.zeros((3, nv), dt).at[:, 3:6].set(frame.rot_base)
    sel = (
        jnp.zeros((len(idx.free_dofs), nv), dt)
        .at[jnp.arange(len(idx.free_dofs)), jnp.array(idx.free_dofs)]
        .set(1.0)
    )
    return jnp.concatenate(
        [frame.jac_com, base_rot, frame.jac_soles[0], frame.jac_soles[1], sel], axis=0
    )


def _lu_solve(a, lu, piv, b, transpose=False):
    """``a^-1 b`` (or ``a^-T b``) for ``b: (k,)`` or ``(k, r)``, with ``(lu, piv)`` the LU factors
    of ``stop_gradient(a)``, as ``jnp.linalg.solve`` does it: ``lax.custom_linear_solve``
    differentiates through ``a``'s matvec, so a tangent costs two triangular solves with the same
    factors (``dx = a^-1 (db - da x)``), never a derivative of the factorization."""
    mat = a.T if transpose else a
    fwd, back = (1, 0) if transpose else (0, 1)

    def one(v):
        return jax.lax.custom_linear_solve(
            lambda x: mat @ x,
            v,
            solve=lambda _, x: lu_solve((lu, piv), x, trans=fwd),
            transpose_solve=lambda _, x: lu_solve((lu, piv), x, trans=back),
        )

    return one(b) if b.ndim == 1 else jax.vmap(one, in_axes=1, out_axes=1)(b)


def task_jac_solve_qvel(pd: PaperDynamics, xdot: jax.Array) -> jax.Array:
    """``qvel = J_x^-1 xdot``: ``xdot: (nbar,)`` or ``(nbar, r)`` task velocities (eq. 2 order),
    ``qvel`` in MuJoCo's coordinates, same shape (the tick's LU of ``J_x``)."""
    return _lu_solve(pd.task_jac_qvel, pd.task_jac_lu, pd.task_jac_piv, xdot)


def task_jacobian_mj(m: mujoco.MjModel, d: mujoco.MjData, idx: ModelIndex) -> np.ndarray:
    """``J_x: (nbar, nv)`` of eq. (2) from MuJoCo's C functions (numpy; ``d`` after
    ``mj_forward`` or ``mj_kinematics`` + ``mj_comPos``): the rows of ``task_jacobian_qvel``,
    for set-up code and as an independent reference."""
    jc = np.zeros((3, m.nv))
    mujoco.mj_jacSubtreeCom(m, d, jc, 0)
    rb = np.zeros((3, m.nv))
    rb[:, 3:6] = d.xmat[idx.base_body].reshape(3, 3)
    rows = [jc, rb]
    for s in idx.sole_sites:
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, s)
        rows += [jp, jr]
    sel = np.zeros((len(idx.free_dofs), m.nv))
    sel[np.arange(len(idx.free_dofs)), np.array(idx.free_dofs)] = 1.0
    return np.vstack([*rows, sel])


def task_jac_solve(frame: CentroidalFrame, pd: PaperDynamics, xdot: jax.Array) -> jax.Array:
    """``nu = J^-1 xdot`` of eq. (2): ``xdot: (nbar,)`` or ``(nbar, r)`` task velocities (or
    accelerations), ``nu`` in the paper's coordinates (``qvel_to_nu``), same shape. Solved as
    ``T (J_x^-1 xdot)`` with the tick's one LU of ``J_x`` (``PaperDynamics.task_jac_lu``)."""
    qv = _lu_solve(pd.task_jac_qvel, pd.task_jac_lu, pd.task_jac_piv, xdot)
    if qv.ndim == 1:
        return qvel_to_nu(frame, qv)
    return jax.vmap(lambda v: qvel_to_nu(frame, v), in_axes=1, out_axes=1)(qv)


def paper_dynamics(frame: CentroidalFrame, m_qvel: jax.Array, idx: ModelIndex) -> PaperDynamics:
    """Transform the dynamics into the paper's coordinates.

    Args:
      frame: this tick's ``CentroidalFrame``.
      m_qvel: ``(nv, nv)`` inertia in qvel coordinates (``inertia_matrix``).
      idx: the model's ``ModelIndex``.
    """
    n = idx.n
    ti = _t_inv(frame, n)
    jx = task_jacobian_qvel(frame, idx)
    j = jx @ ti
    # One factorization of J_x per tick serves A_bar here and the balancer's commanded
    # velocities (wbc.balance): J^-1 = T J_x^-1, with T in closed form (qvel_to_nu).
    lu, piv = lu_factor(jax.lax.stop_gradient(jx))
    # A_bar = A J^-1 = A T^-1 (J_x T^-1)^-1 = A J_x^-1, i.e. A_bar' = J_x^-T A'.
    a_bar = _lu_solve(jx, lu, piv, frame.cmm.T, transpose=True).T
    m_nu = ti.T @ m_qvel @ ti
    return PaperDynamics(
        t_inv=ti,
        task_jac=j,
        task_jac_qvel=jx,
        task_jac_lu=lu,
        task_jac_piv=piv,
        a_bar=a_bar,
        mass_matrix=0.5 * (m_nu + m_nu.T),
        mass_matrix_qvel=m_qvel,
        adjoint=j[6:18, 0:6],
        leg_jac=j[6:18, 6:],
    )


# ---------------------------------------------------------------------------------------------
# The commanded motion and its feedforward (eqs. 5, 8, 9, 20).


class VelocityProducts(NamedTuple):
    """The velocity-product terms of a motion with velocity ``v`` at the configuration of ``dx``
    (qvel coordinates; both vanish at ``v = 0``)."""

    jdot_v: jax.Array  # (nbar,) Jdot_x v: the task acceleration of eq. (2) at zero qacc
    coriolis: jax.Array  # (nv,) C(q, v) v: MuJoCo's qfrc_bias at velocity v without gravity


def velocity_products(
    mx: mjx.Model, dx: mjx.Data, idx: ModelIndex, v: jax.Array
) -> VelocityProducts:
    """``Jdot_x v`` and ``C(q, v) v`` at the configuration of ``dx`` for the velocity ``v: (nv,)``.

    ``dx`` needs the position stages (``mjx.fwd_position``); its own ``qvel`` is not used. The
    spatial velocities and the motion axes' derivatives at ``v`` come from ``mjx.com_vel``
    (MuJoCo's ``mj_comVel``: ``cvel``, ``cdof_dot``); ``C(q, v) v`` is ``mjx``'s recursive
    Newton-Euler pass on them with gravity disabled (MuJoCo's ``mj_rne`` with ``flg_acc = 0``).

    ``Jdot_x v`` row by row (eq. 2 order): a body's spatial acceleration at zero ``qacc`` is
    ``cacc_b = sum_j cdof_dot_j v_j`` over the dofs that move it (the forward pass of
    ``mj_rne``), and a point ``p`` of the body accelerates by
    ``a_p = cacc_lin + cacc_ang x (p - c) + w_b x v_p`` (spatial to classical acceleration, as
    ``mj_objectAcceleration``; ``c`` the subtree CoM the spatial vectors refer to, ``v_p`` the
    point's velocity). The CoM rows are the mass-weighted ``a_p`` of the body COMs, the sole rows
    ``(a_p, cacc_ang)`` of the sole sites. The base rows ``R_b w_b^B`` have
    ``d/dt R_b w_b^B = w_b x w_b = 0`` at fixed ``qvel``, and the joint rows are constant.
    """
    dv = mjx_smooth.com_vel(mx, dx.replace(qvel=v))
    no_gravity = mx.replace(
        opt=mx.opt.replace(disableflags=mx.opt.disableflags | DisableBit.GRAVITY)
    )
    coriolis = mjx_smooth.rne(no_gravity, dv).qfrc_bias
    dt = v.dtype
    mask = jnp.asarray(np.array(idx.body_dof_mask, dtype=np.float64), dt)
    cacc = mask @ (dv.cdof_dot * v[:, None])  # (nbody, 6): (angular; linear) at the root CoM
    ref = dx.subtree_com[np.asarray(mx.body_rootid)]  # (nbody, 3)
    w, lin = dv.cvel[:, :3], dv.cvel[:, 3:]

    def point_acc(p, b):
        r = p - ref[b]
        vp = lin[b] + jnp.cross(w[b], r)
        return cacc[b, 3:] + jnp.cross(cacc[b, :3], r) + jnp.cross(w[b], vp)

    bodies = np.arange(idx.nbody)
    a_bodies = jax.vmap(point_acc)(dx.xipos, bodies)
    mass = mx.body_mass
    a_com = jnp.einsum("b,bi->i", mass, a_bodies) / jnp.sum(mass)
    soles = []
    for site, body in zip(idx.sole_sites, idx.sole_bodies, strict=True):
        soles += [point_acc(dx.site_xpos[site], body), cacc[body, :3]]
    z3 = jnp.zeros(3, dt)
    jdot_v = jnp.concatenate([a_com, z3, *soles, jnp.zeros(len(idx.free_dofs), dt)])
    return VelocityProducts(jdot_v=jdot_v, coriolis=coriolis)


class CommandedMotion(NamedTuple):
    """The balancer's commanded motion (eq. 5) and the generalized force that realizes it.

    ``J_x`` maps qvel to the task velocities of eq. (2); ``T`` maps qvel to ``nu``.
    """

    qvel: jax.Array  # (nv,) J_x^-1 xdot_cmd
    qacc: jax.Array  # (nv,) J_x^-1 (xddot_cmd - Jdot_x qvel_cmd)
    nu: jax.Array  # (nbar,) nu_cmd = T qvel_cmd = J^-1 xdot_cmd (eq. 5)
    # (nbar,) M nudot_cmd + C nu_cmd in nu coordinates (the feedforward of eqs. 8, 9, 20),
    # = T^-T (M_qvel qacc_cmd + C(q, qvel_cmd) qvel_cmd): rows 0:6 are w_ff = (f_ff, tau_ff_b),
    # rows 6: the joints' part of eq. (9).
    force: jax.Array


def commanded_motion(
    mx: mjx.Model,
    dx: mjx.Data,
    frame: CentroidalFrame,
    pd: PaperDynamics,
    idx: ModelIndex,
    xdot: jax.Array,
    xddot: jax.Array,
) -> CommandedMotion:
    """The commanded motion of the task velocities ``xdot: (nbar,)`` and accelerations
    ``xddot: (nbar,)`` (eq. 2 order) and its feedforward, eqs. (5) and (20) complete.

    ``nudot_cmd = J^-1 (xddot_cmd - Jdot nu_cmd)`` and the Coriolis term ``C nu_cmd`` of eq. (20)
    are evaluated in qvel coordinates, where MuJoCo's recursive Newton-Euler gives them
    (``velocity_products``), and mapped to the paper's coordinates by ``T^-T``: for
    ``nu = T qvel`` the equations of motion transform as
    ``M_nu nudot + C_nu nu = T^-T (M qacc + C(q, qvel) qvel)``. Along a commanded motion with
    ``xddot_c = xdot_c = 0`` the CoM rows of the force vanish and its rows 3:6 are the rate of
    change of the commanded CAM (eq. 21).
    """
    qvel = _lu_solve(pd.task_jac_qvel, pd.task_jac_lu, pd.task_jac_piv, xdot)
    vp = velocity_products(mx, dx, idx, qvel)
    qacc = _lu_solve(pd.task_jac_qvel, pd.task_jac_lu, pd.task_jac_piv, xddot - vp.jdot_v)
    force = pd.t_inv.T @ (pd.mass_matrix_qvel @ qacc + vp.coriolis)
    return CommandedMotion(qvel=qvel, qacc=qacc, nu=qvel_to_nu(frame, qvel), force=force)
