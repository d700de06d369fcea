"""MJX's constraint solve with implicit forward-mode tangents.

``solve(mx, dx)`` is ``mjx.solve(mx, dx)`` in the primal: the same function, the same result
bit for bit. Only its tangents differ. ``jax.jvp`` of ``mjx.solve`` itself differentiates
every Newton iteration the solver ran: each iteration's Cholesky factorization of the
``(nv, nv)`` Hessian (whose tangent costs two triangular solves with ``(nv, nv)`` right-hand
sides, per tangent), its line search (up to ``opt.ls_iterations`` steps of 3 trial points;
TORO: 8) and the two warm-start contexts. Here the tangent of the solution is that of the
exact minimizer instead, from its optimality condition (the implicit function theorem), at
the primal solution's active set:

    minimize over a:  1/2 (a - a_s)' M (a - a_s) + 1/2 sum_i D_i (J_i a - r_i)^2 [J_i a < r_i]
    gradient:         g(a) = M a - f_s - J' f(a),   f(a) = -D (J a - r) [active]
    tangent:          H da = -dg|_a,                H = M + J' diag(D [active]) J

with ``a`` (nv,) the joint accelerations ``qacc``, ``a_s = qacc_smooth = M^-1 f_s``,
``f_s = qfrc_smooth`` (nv,), ``J = efc_J`` (nefc, nv), ``D = efc_D``, ``r = efc_aref`` (nefc,)
and ``f = efc_force`` (nefc,) the constraint forces in constraint space (MuJoCo's soft
constraint model with pyramidal friction cones; equality rows are always active). ``dg|_a``
is the gradient's tangent at fixed ``a`` and fixed active set: one jvp of ``g``, so a tangent
costs one Cholesky solve with a vector right-hand side (the factor depends on the primal
only, so under ``vmap`` over tangents it is computed once) instead of the Newton iterations'
matrix ones.

The two tangents agree where the solver converged (the solution does not depend on the warm
start there, so the warm start's tangent drops out); where the iteration budget
(``opt.iterations``) stopped it first, this is the tangent of the converged solution, not of
the truncated iteration. ``tests/test_contact_solve.py`` measures both against central
differences of a converged solve.

Only pyramidal cones without friction loss are supported (TORO's sole-floor contacts);
``supported(mx)`` says whether a model is, and ``solve`` falls back to ``mjx.solve``'s own
tangents for any other model.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from mujoco import mjx
from mujoco.mjx._src.types import ConeType, DisableBit

CONTACT_TANGENTS = ("implicit", "unrolled")


class _SolveInputs(NamedTuple):
    """What ``mjx.solve`` reads of ``Data`` that can carry a tangent."""

    M: jax.Array  # (nv, nv) joint-space inertia (dense)
    qfrc_smooth: jax.Array  # (nv,) N or N m, every force but the constraints'
    qacc_smooth: jax.Array  # (nv,) unconstrained accelerations, M^-1 qfrc_smooth
    qacc_warmstart: jax.Array  # (nv,) the last step's qacc (the solver's start)
    efc_J: jax.Array  # (nefc, nv) constraint Jacobian
    efc_D: jax.Array  # (nefc,) constraint stiffness (inverse regularizer)
    efc_aref: jax.Array  # (nefc,) reference constraint accelerations


class _SolveOutputs(NamedTuple):
    """What ``mjx.solve`` writes."""

    qacc: jax.Array  # (nv,) joint accelerations
    qfrc_constraint: jax.Array  # (nv,) J' efc_force
    efc_force: jax.Array  # (nefc,) constraint forces, constraint space


def supported(mx: mjx.Model) -> bool:
    """Whether ``solve`` gives ``mx`` implicit tangents: pyramidal cones, no DoF or tendon
    friction loss (whose linear cost zones this module does not model), dense inertia."""
    from mujoco.mjx._src import support

    impl = mx._impl
    floss = bool(np.any(impl.dof_hasfrictionloss)) or bool(np.any(impl.tendon_hasfrictionloss))
    floss = floss and not (mx.opt.disableflags & DisableBit.FRICTIONLOSS)
    return mx.opt.cone == ConeType.PYRAMIDAL and not floss and not support.is_sparse(mx)


def _inputs(dx: mjx.Data) -> _SolveInputs:
    impl = dx._impl
    return _SolveInputs(
        M=impl.M,
        qfrc_smooth=dx.qfrc_smooth,
        qacc_smooth=dx.qacc_smooth,
        qacc_warmstart=dx.qacc_warmstart,
        efc_J=impl.efc_J,
        efc_D=impl.efc_D,
        efc_aref=impl.efc_aref,
    )


def _with_inputs(dx: mjx.Data, inp: _SolveInputs) -> mjx.Data:
    dx = dx.replace(
        qfrc_smooth=inp.qfrc_smooth, qacc_smooth=inp.qacc_smooth, qacc_warmstart=inp.qacc_warmstart
    )
    return dx.tree_replace(
        {"_impl.M": inp.M, "_impl.efc_J": inp.efc_J, "_impl.efc_D": inp.efc_D,
         "_impl.efc_aref": inp.efc_aref}
    )  # fmt: skip


def _active(dx: mjx.Data, inp: _SolveInputs, qacc: jax.Array) -> jax.Array:
    """(nefc,) bool: the rows whose cost is quadratic at ``qacc`` (MJX's ``_update_constraint``:
    ``J a - r < 0``, and every equality and friction-loss row)."""
    impl = dx._impl
    rows = np.arange(impl.nefc)
    # Recomputed from qacc rather than taken from the solver, whose Jaref is updated
    # incrementally: the two can disagree only on rows with J a - r ~ 0, whose force is ~0
    # either way.
    return (inp.efc_J @ qacc - inp.efc_aref < 0) | (rows < impl.ne + impl.nf)


def _forces(inp: _SolveInputs, qacc: jax.Array, active: jax.Array):
    """``(qfrc_constraint (nv,), efc_force (nefc,))`` at ``qacc`` with the active set fixed."""
    f = -inp.efc_D * (inp.efc_J @ qacc - inp.efc_aref) * active
    return inp.efc_J.T @ f, f


def solve(mx: mjx.Model, dx: mjx.Data, tangents: str = "implicit") -> mjx.Data:
    """``mjx.solve(mx, dx)`` (the constraint forces and ``qacc`` of this step) whose
    forward-mode tangents are the implicit ones of the module doc (``tangents="implicit"``)
    or ``mjx.solve``'s own (``"unrolled"``: every solver iteration differentiated). The primal
    is ``mjx.solve``'s either way. ``mx`` must not carry a tangent into the solve (only its
    static options are read there; the masses enter through ``dx``'s inertia)."""
    if tangents not in CONTACT_TANGENTS:
        raise ValueError(f"tangents must be one of {CONTACT_TANGENTS}, got {tangents!r}")
    if tangents == "unrolled" or dx._impl.nefc == 0 or not supported(mx):
        return mjx.solve(mx, dx)

    def primal(inp: _SolveInputs) -> _SolveOutputs:
        d = mjx.solve(mx, _with_inputs(dx, inp))
        return _SolveOutputs(d.qacc, d.qfrc_constraint, d._impl.efc_force)

    implicit = jax.custom_jvp(primal)

    @implicit.defjvp
    def _jvp(primals, tangents_in):
        (inp,), (dinp,) = primals, tangents_in
        out = primal(inp)
        a = out.qacc
        active = _active(dx, inp, a)

        def gradient(i: _SolveInputs) -> jax.Array:
            """g(a) of the module doc at the primal solution, as a function of the inputs."""
            return i.M @ a - i.qfrc_smooth - _forces(i, a, active)[0]

        _, dg = jax.jvp(gradient, (inp,), (dinp,))
        # The Newton Hessian at the solution: SPD (M is, the constraint term is PSD), so a
        # Cholesky factor exists; symmetrized as MJX does before factoring it.
        w = inp.efc_D * active
        h = inp.M + (inp.efc_J.T * w) @ inp.efc_J
        factor = jax.scipy.linalg.cho_factor(0.5 * (h + h.T))
        da = -jax.scipy.linalg.cho_solve(factor, dg)
        _, (dqfrc, dforce) = jax.jvp(lambda q, i: _forces(i, q, active), (a, inp), (da, dinp))
        return out, _SolveOutputs(qacc=da, qfrc_constraint=dqfrc, efc_force=dforce)

    out = implicit(_inputs(dx))
    d = dx.replace(qacc=out.qacc, qfrc_constraint=out.qfrc_constraint)
    return d.tree_replace({"_impl.efc_force": out.efc_force})


__all__ = ["CONTACT_TANGENTS", "solve", "supported"]
