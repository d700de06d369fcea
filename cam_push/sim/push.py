"""The push: a horizontal half-sine force pulse on the pelvis at hip height.

The paper's experiments (Sec. IV) push TORO at hip height, horizontally: 18 N s from behind in
double support (65 N peak), 22.5 N s from the front in single support (75 N peak), and 12 N s from
behind at t = 1 s in the simulated example of Fig. 3. This module models such a push as

    F(t) = F_peak sin(pi (t - t0) / T) * u(theta)    for t0 <= t <= t0 + T,  else 0,
    F_peak = pi I / (2 T),                            so that  int F dt = I u(theta),

with impulse ``I`` (N s), duration ``T`` (s), start ``t0`` (s) and the horizontal unit vector
``u(theta) = (cos theta, sin theta, 0)`` in the world frame. ``theta = 0`` deg is +x, the robot's
forward direction at the keyframes (a push from behind); ``theta = 90`` deg is +y, towards the
robot's left (a push on its right side).

The force acts at the site ``toro.PUSH_SITE`` on ``toro.BASE_BODY`` (hip height), optionally
moved by ``height_offset_m`` along world z. MuJoCo's ``xfrc_applied`` is a wrench at the body's
centre of mass ``xipos``, so the point force is entered as (F, (p - xipos) x F).

Everything is pure ``jnp``: ``PushParams`` is a pytree of arrays, so pushes can be ``vmap``-ed
over (batches of impulses, directions, ...) and differentiated (``jax.jvp`` w.r.t. the impulse).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import mujoco

from cam_push.robot import toro

__all__ = [
    "PushIds",
    "PushParams",
    "apply_push",
    "peak_force",
    "push_force",
    "push_ids",
    "push_point",
]


class PushParams(NamedTuple):
    """One push (every field a scalar array, or a batch of them under ``vmap``).

    Attributes:
        impulse_Ns: () N s, impulse I = int F dt (>= 0).
        direction_deg: () deg, direction theta of the force in the world xy-plane
            (0 = +x = forward, i.e. a push from behind; 90 = +y = towards the robot's left).
        duration_s: () s, pulse duration T (> 0).
        start_s: () s, start time t0.
        height_offset_m: () m, offset of the point of application along world z from the
            push site (0 = hip height).
    """

    impulse_Ns: jnp.ndarray
    direction_deg: jnp.ndarray
    duration_s: jnp.ndarray
    start_s: jnp.ndarray
    height_offset_m: jnp.ndarray

    @classmethod
    def make(
        cls,
        impulse_Ns,
        direction_deg=0.0,
        duration_s=0.1,
        start_s=1.0,
        height_offset_m=0.0,
    ) -> PushParams:
        """Build from numbers or arrays (converted with ``jnp.asarray``, default float dtype)."""
        return cls(
            impulse_Ns=jnp.asarray(impulse_Ns, dtype=float),
            direction_deg=jnp.asarray(direction_deg, dtype=float),
            duration_s=jnp.asarray(duration_s, dtype=float),
            start_s=jnp.asarray(start_s, dtype=float),
            height_offset_m=jnp.asarray(height_offset_m, dtype=float),
        )


class PushIds(NamedTuple):
    """Static MuJoCo ids of the pushed body and the push site (python ints)."""

    body: int
    site: int


def push_ids(m: mujoco.MjModel) -> PushIds:
    """Resolve ``toro.BASE_BODY`` and ``toro.PUSH_SITE`` in ``m`` once (outside ``jit``)."""
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, toro.BASE_BODY)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, toro.PUSH_SITE)
    if body < 0 or site < 0:
        raise ValueError(f"model lacks body {toro.BASE_BODY!r} or site {toro.PUSH_SITE!r}")
    if int(m.site_bodyid[site]) != body:
        raise ValueError(f"site {toro.PUSH_SITE!r} is not on body {toro.BASE_BODY!r}")
    return PushIds(body=int(body), site=int(site))


def peak_force(params: PushParams) -> jnp.ndarray:
    """Peak force F_peak = pi I / (2 T): () N (0 for a zero-duration push, see ``push_force``)."""
    T = params.duration_s
    # Double-where: T = 0 would give inf (and a NaN derivative even where the result is masked),
    # so divide by a harmless 1 there and mask the result.
    T_safe = jnp.where(T > 0, T, 1.0)
    return jnp.where(T > 0, jnp.pi * params.impulse_Ns / (2.0 * T_safe), 0.0)


def push_direction(params: PushParams) -> jnp.ndarray:
    """Unit vector u(theta) = (cos theta, sin theta, 0): (3,), world frame."""
    th = jnp.deg2rad(params.direction_deg)
    return jnp.stack([jnp.cos(th), jnp.sin(th), jnp.zeros_like(th)], axis=-1)


def push_force(params: PushParams, t) -> jnp.ndarray:
    """The push force at time ``t`` (s): (3,) N, world frame.

    Half-sine F_peak sin(pi (t - t0)/T) u(theta) on [t0, t0 + T] (both ends included; the sine
    is 0 there anyway), exactly 0 outside, with F_peak = pi I / (2 T) so that the time integral
    is I u(theta). Differentiable in every parameter inside and outside the window (the
    derivative w.r.t. t0 and T is that of the formula; the kinks at the window ends, where the
    force is 0, are measure-zero).
    """
    t = jnp.asarray(t, dtype=float)
    T = params.duration_s
    # Double-where trick: the phase (t - t0)/T is only meaningful for T > 0. Dividing by T = 0
    # would produce inf/NaN whose derivative poisons jvp/grad even through a masking where, so
    # substitute a safe T inside the arithmetic and mask the result with the same condition.
    T_safe = jnp.where(T > 0, T, 1.0)
    phase = (t - params.start_s) / T_safe
    inside = (T > 0) & (phase >= 0.0) & (phase <= 1.0)
    # sin(pi * phase) is finite for every phase, so the outer where only has to zero the force
    # outside the window; its derivative there is exactly 0 (no NaN can leak through).
    magnitude = jnp.where(inside, peak_force(params) * jnp.sin(jnp.pi * phase), 0.0)
    return magnitude[..., None] * push_direction(params)


def push_point(dx, params: PushParams, site_id: int) -> jnp.ndarray:
    """Point of application: the push site plus ``height_offset_m`` along world z. (3,) m, world.

    ``dx`` is an ``mjx.Data`` whose kinematics (``site_xpos``) are current.
    """
    offset = jnp.stack(
        [
            jnp.zeros_like(params.height_offset_m),
            jnp.zeros_like(params.height_offset_m),
            params.height_offset_m,
        ],
        axis=-1,
    )
    return dx.site_xpos[site_id] + offset


def push_wrench(dx, params: PushParams, t, body_id: int, site_id: int) -> jnp.ndarray:
    """The push as MuJoCo's body-COM wrench (force, torque): (6,) in N and N m, world frame.

    ``xfrc_applied`` acts at the body's centre of mass ``xipos``, so a force F at point p carries
    the moment (p - xipos) x F about it.
    """
    force = push_force(params, t)
    lever = push_point(dx, params, site_id) - dx.xipos[body_id]
    return jnp.concatenate([force, jnp.cross(lever, force)])


def apply_push(mx, dx, params: PushParams, body_id: int, site_id: int):
    """Return ``dx`` with ``xfrc_applied`` holding the push at time ``dx.time``.

    Args:
        mx: ``mjx.Model`` (only its body count is used).
        dx: ``mjx.Data`` after forward kinematics (``site_xpos``, ``xipos`` current).
        params: the push.
        body_id, site_id: static ids from ``push_ids`` (the base body and the push site).

    Returns:
        ``dx.replace(xfrc_applied=...)``: (nbody, 6) with the push wrench in row ``body_id`` and
        zeros elsewhere (any earlier ``xfrc_applied`` is overwritten: the push is the only
        external wrench in this project).
    """
    wrench = push_wrench(dx, params, dx.time, body_id, site_id)
    xfrc = jnp.zeros((mx.nbody, 6), dtype=wrench.dtype).at[body_id].set(wrench)
    return dx.replace(xfrc_applied=xfrc)
