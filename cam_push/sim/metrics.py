"""Fall / recovery detection and a continuous recovery margin, accumulated online.

A batch rollout carries a ``MetricsState`` through its ``lax.scan`` and calls ``update`` once per
step, so no trajectory has to be stored; ``finalize`` turns the state into ``RolloutMetrics``.

What "recovered" means (``RecoveryCriteria``, thresholds with their defaults):

* the pelvis (origin of ``toro.BASE_BODY``, world z) never drops to ``pelvis_min_height_m`` =
  0.75 m or below (the ``stand`` keyframe has it at 1.133 m; a collapse or a tip-over passes
  through 0.75 m long before anything hits the floor);
* no stance sole tilts by ``sole_max_tilt_deg`` = 5 deg or more (angle of the sole's z-axis from
  world z): the paper's failure mode is foot tilting (Sec. II-B, the CoP leaving the support
  area), after which the flat-foot contact model of the controller no longer holds;
* no stance sole slides ``sole_max_slide_m`` = 3 cm or more horizontally from where it started
  (the controller's friction cone was violated);
* nothing but the soles touches the floor. The model has collision geoms only on the soles, so
  this is checked geometrically: every body origin except those of the feet (the subtrees
  distal to the ankle joints, which legitimately sit within 11 cm of the floor), plus the head
  site, stays above ``body_min_clearance_m`` = 5 cm. The lowest such point at ``stand`` is the
  knee at 0.50 m;
* at the end, the whole-body CoM is back within ``final_com_tol_m`` = 5 cm (horizontal
  distance) of a reference the caller passes (e.g. its initial position or the support centre);
* nothing diverged: every position/velocity is finite, |qvel| < ``max_abs_qvel`` = 500 and
  every body within ``max_abs_pos_m`` = 100 m of the origin.

"Stance sole": both soles in double support; only the right sole for ``support =
"single_right"`` (the paper's experiment #2). The swing foot is excluded from the tilt, slide
and clearance checks; a touch-down of the swing sole is therefore not a fall (it is a step).

Status codes (``RolloutMetrics.status``): 0 recovered, 1 fell (one of the first four criteria
violated at some time; ``fall_time_s`` is the first such time), 2 diverged (non-finite or absurd
values: overrides everything), 3 not settled (upright throughout, but the final CoM is not back).

The margin. Each criterion gives a dimensionless slack, positive iff it holds
(``SLACK_NAMES`` order):

    s_pelvis = (min_t z_pelvis - pelvis_min_height_m) / pelvis_scale_m
    s_tilt   = (sole_max_tilt - max_t tilt) / sole_max_tilt
    s_slide  = (sole_max_slide_m - max_t slide) / sole_max_slide_m
    s_clear  = (min_t clearance - body_min_clearance_m) / clearance_scale_m
    s_com    = (final_com_tol_m - |c_xy(T) - c_ref|) / final_com_tol_m

These slacks are a cliff, not a distance: a sole's tilt, the pelvis height and the clearance
barely move until the robot is already failing. What measures how close a rollout came to
falling is its capturability (Pratt et al. 2006, "Capture point: a step toward humanoid push
recovery"; Koolen et al. 2012, "Capturability-based analysis and control of legged
locomotion", part 1): a linear inverted pendulum with CoM height z_0 comes to rest over a CoP
inside the support area without a step iff its instantaneous capture point

    xi = c_xy + c-dot_xy / omega,   omega = sqrt(g / z_0)

lies in that area (0-step capturability). The rollout's capture coordinate is

    u(t) = max_a |xi_a(t) - o_a| / h_a      (a = x, y; ``CaptureArea``: centre o, half-sizes h)

0 at the support centre, 1 on its edge, where h is the CoP rectangle the wrench QP enforces
(the area of eq. 22, ``rollout.Simulator.virtual_foot_box``). The capture slack

    s_cap = 1 - max_t u(t)

falls in proportion to the push's impulse (a short push moves xi by I / (m omega)) from its
value standing to 0 where the capture point reaches the edge, which is where the plain
balancer's recovery ends. The hip strategy recovers beyond it, the centroidal moment moving the
CMP outside the CoP area (the paper's Sec. III), so s_cap < 0 does not mean a fall; the margin
takes it through the soft floor

    c(x) = kappa softplus(x / kappa),      kappa = ``capture_softness``

(c(s_cap) ~ s_cap above kappa, positive and decreasing towards 0 below), so that it keeps
falling, at a smaller scale, up to the hip strategy's own boundary while the sign still comes
from the hard criteria alone.

Capturability assumes what the pendulum assumes: that the legs can put the CoP anywhere in the
area. A torque-controlled robot can only while its leg joints have torque to spare: the
balancer clips every torque at its actuator's limit, and the hip strategy, which carries the
recovery beyond the capture edge, loads the legs further (the front pushes TORO does not
survive end with hip-pitch and knee torques at their limits, docs/cam.md). The leg torque
reserve

    r_tau = (1 - max_t U(t)) / (1 - U_0),     U(t) = max_j |tau_j(t)| / tau_max_j

(j over ``toro.LEG_JOINTS``, the torques applied in tick t; U_0 that of the first tick, the
balancer holding the keyframe) is 1 standing and 0 once a leg joint reaches its limit. It has
the soft floor of the capture slack, and the distance term of the default margin is the product

    d = c(s_cap) c(r_tau)                            (``margin = "reserve"``, the default)

the fraction of the capture area left times the fraction of leg torque left: 1 standing,
falling when either is consumed, near 0 when either is exhausted. A product, not a second
soft-min term: with a min only the smaller reserve would move the margin, and the design's
effect on the leg torques (the hip strategy's threshold alpha, for one) would not show while
the capture term is the smaller (docs/tuning.md measures both). ``margin`` is a smooth,
sign-exact soft-min of the five slacks and d, of the five slacks and c(s_cap)
(``margin = "capture"``), or of the five slacks alone (``margin = "criteria"``): with
temperature tau = ``softmin_temperature``,

    all s_i > 0:  margin = exp(-tau log sum_i exp(-log(s_i)/tau)) = (sum_i s_i^(-1/tau))^(-tau),
    otherwise:    margin = -(sum_{i: s_i < 0} |s_i|^(1/tau))^tau,

i.e. a log-sum-exp soft-min of log-slacks (positive case) and a soft-max of log-violations
(negative case). c(s_cap) > 0 and d > 0 never enter the negative branch: ``margin > 0 <=>
recovered`` holds exactly for every kind. The margin is exactly 0 on the boundary of the hard
criteria (both branches tend to the single slack that crosses zero, with matching
derivatives). Bias: it never exceeds the hard min of its terms, and is no less than n^(-tau)
times it when positive and n^tau times it when negative (n terms: 0.84 and 1.20 for n = 6,
tau = 0.1); it equals the hard min far from ties. Its forward-mode derivative w.r.t. push or
controller parameters flows through the time extremes (the hard min/max over time are
differentiable almost everywhere: the derivative of the extreme is that at its time). A
diverged rollout gets ``diverged_margin`` = -10 (finite, so sweeps can still average and plot
it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cam_push.robot import toro

__all__ = [
    "MARGINS",
    "SLACK_NAMES",
    "STATUS_DIVERGED",
    "STATUS_FELL",
    "STATUS_NOT_SETTLED",
    "STATUS_RECOVERED",
    "SUPPORTS",
    "CaptureArea",
    "MetricIds",
    "MetricsState",
    "RecoveryCriteria",
    "RolloutMetrics",
    "capture_coordinate",
    "finalize",
    "init",
    "leg_torque_usage",
    "metric_ids",
    "slacks",
    "soft_margin",
    "sole_tilt",
    "update",
]

SUPPORTS = ("double", "single_right")
SLACK_NAMES = ("pelvis_height", "sole_tilt", "sole_slide", "body_clearance", "final_com")
# What ``RolloutMetrics.margin`` is the soft-min of (module docstring).
MARGINS = ("reserve", "capture", "criteria")

STATUS_RECOVERED = 0
STATUS_FELL = 1
STATUS_DIVERGED = 2
STATUS_NOT_SETTLED = 3


@dataclasses.dataclass(frozen=True)
class RecoveryCriteria:
    """Thresholds of the recovery test and the margin's normalization (hashable: jit-static).

    Attributes:
        pelvis_min_height_m: m, world z of the pelvis origin must stay above this.
        pelvis_scale_m: m, normalization of the pelvis slack (one unit of margin per 0.2 m).
        sole_max_tilt_deg: deg, stance-sole tilt must stay below this.
        sole_max_slide_m: m, horizontal slide of a stance sole must stay below this.
        body_min_clearance_m: m, non-foot body origins and the head must stay above this.
        clearance_scale_m: m, normalization of the clearance slack.
        final_com_tol_m: m, final horizontal CoM distance from the reference must be below this.
        softmin_temperature: tau of the margin's soft-min of log-slacks (> 0; smaller = closer
            to the hard min, less smooth near ties).
        margin: static, ``"reserve"`` (the five slacks and the product of the capture and
            leg torque reserves: a distance to falling), ``"capture"`` (the five slacks and
            the capture term) or ``"criteria"`` (the five slacks alone: flat until a
            criterion nears its threshold).
        capture_softness: kappa of the capture and torque reserves' soft floor (> 0; the
            scale, in units of the reserve, below which the term is exponentially small).
        max_abs_qvel: |qvel| (rad/s, m/s) at or beyond which the rollout counts as diverged.
        max_abs_pos_m: m, |xpos| at or beyond which the rollout counts as diverged.
        diverged_margin: margin reported for a diverged rollout (finite, negative).
    """

    pelvis_min_height_m: float = 0.75
    pelvis_scale_m: float = 0.2
    sole_max_tilt_deg: float = 5.0
    sole_max_slide_m: float = 0.03
    body_min_clearance_m: float = 0.05
    clearance_scale_m: float = 0.2
    final_com_tol_m: float = 0.05
    softmin_temperature: float = 0.1
    margin: str = "reserve"
    capture_softness: float = 0.1
    max_abs_qvel: float = 500.0
    max_abs_pos_m: float = 100.0
    diverged_margin: float = -10.0

    def __post_init__(self):
        positive = (
            "pelvis_scale_m",
            "sole_max_tilt_deg",
            "sole_max_slide_m",
            "clearance_scale_m",
            "final_com_tol_m",
            "softmin_temperature",
            "capture_softness",
            "max_abs_qvel",
            "max_abs_pos_m",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RecoveryCriteria.{name}: must be a finite number > 0, got {v}")
        if self.margin not in MARGINS:
            raise ValueError(
                f"RecoveryCriteria.margin: must be one of {MARGINS}, got {self.margin!r}"
            )
        if not (math.isfinite(self.diverged_margin) and self.diverged_margin < 0):
            raise ValueError(
                f"RecoveryCriteria.diverged_margin: must be finite and < 0, "
                f"got {self.diverged_margin}"
            )


class CaptureArea(NamedTuple):
    """The support area and pendulum of the capture coordinate (module docstring); traced.

    Attributes:
        center: (2,) m, world xy of the support area's centre o (the virtual stance foot).
        half: (2,) m, half-sizes h of the CoP rectangle about it (world x, y).
        omega: () 1/s, the linear inverted pendulum's natural frequency sqrt(g / z_0), z_0 the
            CoM height above the soles at the start.
    """

    center: jnp.ndarray
    half: jnp.ndarray
    omega: jnp.ndarray


class MetricIds(NamedTuple):
    """Static indices into ``mjx.Data`` arrays that the metrics read (python ints / tuples).

    Attributes:
        base_body: body id of ``toro.BASE_BODY`` (pelvis).
        sole_sites: (right, left) site ids of ``toro.SOLE_SITES``.
        head_site: site id of ``toro.HEAD_SITE``.
        clearance_bodies: body ids checked for floor clearance: all but the world body and the
            feet (subtrees distal to the ankle joints).
    """

    base_body: int
    sole_sites: tuple[int, int]
    head_site: int
    clearance_bodies: tuple[int, ...]


class MetricsState(NamedTuple):
    """Running extremes of one rollout (all jax arrays; a leading batch axis under ``vmap``).

    Attributes:
        stance: (2,) bool, (right, left) soles that count as stance.
        sole_ref_xy: (2, 2) m, world xy of the (right, left) sole sites at ``init``.
        start_s: () s, ``dx.time`` at ``init``.
        pelvis_min_m: () m, min over time of the pelvis origin's world z.
        tilt_max_rad: () rad, max over time and stance soles of the sole tilt.
        slide_max_m: () m, max over time and stance soles of the horizontal slide.
        clearance_min_m: () m, min over time of the world z of non-foot body origins and head.
        diverged: () bool, any non-finite or absurd value seen.
        fall_time_s: () s, first ``t`` passed to ``update`` at which one of the pelvis, tilt,
            slide or clearance criteria was violated (+inf if never).
        area: the ``CaptureArea`` of the capture coordinate.
        capture_max: () max over time of the capture coordinate u (0 centre, 1 edge).
        torque_usage_ref: () the leg torque usage U of the first ``update`` (standing; -1
            before it).
        torque_usage_max: () max over time of U (0 before the first ``update``).
    """

    stance: jnp.ndarray
    sole_ref_xy: jnp.ndarray
    start_s: jnp.ndarray
    pelvis_min_m: jnp.ndarray
    tilt_max_rad: jnp.ndarray
    slide_max_m: jnp.ndarray
    clearance_min_m: jnp.ndarray
    diverged: jnp.ndarray
    fall_time_s: jnp.ndarray
    area: CaptureArea
    capture_max: jnp.ndarray
    torque_usage_ref: jnp.ndarray
    torque_usage_max: jnp.ndarray


class RolloutMetrics(NamedTuple):
    """Verdict of one rollout.

    Attributes:
        recovered: () bool, every criterion held and nothing diverged.
        margin: () float, dimensionless, > 0 iff ``recovered`` (module docstring).
        status: () int32, ``STATUS_*`` code (0 recovered, 1 fell, 2 diverged, 3 not settled).
        fall_time_s: () s, first violation time (+inf if none).
        slacks: (5,) the normalized slacks in ``SLACK_NAMES`` order (NaN-free only if not
            diverged), for diagnostics.
        capture: () the capture slack s_cap = 1 - max_t u (negative: the capture point left
            the CoP area, which only the hip strategy recovers from).
        torque_reserve: () the leg torque reserve r_tau = (1 - max_t U) / (1 - U_0): 1
            standing, 0 when a leg joint's torque reaches its limit.
    """

    recovered: jnp.ndarray
    margin: jnp.ndarray
    status: jnp.ndarray
    fall_time_s: jnp.ndarray
    slacks: jnp.ndarray
    capture: jnp.ndarray
    torque_reserve: jnp.ndarray


# --------------------------------------------------------------------------------------------
# Static ids


def _name(m, adr: int) -> str:
    return m.names[adr:].decode("utf-8").split("\x00", 1)[0]


def metric_ids(m) -> MetricIds:
    """Resolve the ids the metrics need from an ``mjx.Model`` or ``mujoco.MjModel``.

    Works under ``jit``: the name tables and ``body_parentid`` of an ``mjx.Model`` are static
    numpy metadata, so this runs at trace time only.
    """
    body = mjx.name2id(m, mujoco.mjtObj.mjOBJ_BODY, toro.BASE_BODY)
    soles = tuple(mjx.name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in toro.SOLE_SITES)
    head = mjx.name2id(m, mujoco.mjtObj.mjOBJ_SITE, toro.HEAD_SITE)
    if min(body, head, *soles) < 0:
        raise ValueError("model lacks the TORO base body, sole sites or head site")

    parent = np.asarray(m.body_parentid)
    jnt_body = np.asarray(m.jnt_bodyid)
    ankle_joints = {n for n in toro.LEG_JOINTS if "ankle" in n}
    bodies_with_ankle = {
        int(jnt_body[j]) for j in range(m.njnt) if _name(m, int(m.name_jntadr[j])) in ankle_joints
    }
    foot_roots = set()
    for foot in toro.FOOT_BODIES:
        b = mjx.name2id(m, mujoco.mjtObj.mjOBJ_BODY, foot)
        if b < 0:
            raise ValueError(f"model lacks foot body {foot!r}")
        # Walk up while the parent still moves with an ankle joint: the foot's subtree starts
        # at the most proximal ankle link (TORO: RL_ankle / LL_ankle, 11 cm above the sole).
        while int(parent[b]) in bodies_with_ankle:
            b = int(parent[b])
        foot_roots.add(b)

    def in_foot(b: int) -> bool:
        while b > 0:
            if b in foot_roots:
                return True
            b = int(parent[b])
        return False

    clearance = tuple(b for b in range(1, m.nbody) if not in_foot(b))
    return MetricIds(
        base_body=int(body),
        sole_sites=(int(soles[0]), int(soles[1])),
        head_site=int(head),
        clearance_bodies=clearance,
    )


# --------------------------------------------------------------------------------------------
# Geometric measures


def _safe_norm(x: jnp.ndarray) -> jnp.ndarray:
    """Euclidean norm over the last axis with a finite derivative at 0.

    Double-where: d sqrt(u)/du is inf at u = 0 (e.g. zero slide at t = 0), and inf * 0 = NaN
    would leak into jvp/grad even through a where; take the sqrt of a safe 1 there instead.
    """
    sq = jnp.sum(x * x, axis=-1)
    # Test for == 0 (not > 0) so that a NaN input stays NaN and is caught as divergence.
    zero = sq == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def sole_tilt(dx, site_id: int) -> jnp.ndarray:
    """Tilt of a sole: angle between the site's z-axis and world z. () rad, in [0, pi].

    ``dx.site_xmat[site_id]`` is the (3, 3) rotation site -> world; its third column is the sole
    normal in the world frame. atan2(|n_xy|, n_z) is accurate near 0 (arccos(n_z) is not, and
    has an infinite derivative at 0).
    """
    n = dx.site_xmat[site_id][..., :, 2]
    return jnp.arctan2(_safe_norm(n[..., :2]), n[..., 2])


def capture_coordinate(area: CaptureArea, com_xy, com_vel_xy) -> jnp.ndarray:
    """The capture coordinate u of a state: () dimensionless, 0 at the support centre, 1 on the
    CoP rectangle's edge.

    Args:
        area: the support area and pendulum (``CaptureArea``).
        com_xy: (2,) m, world xy of the whole-body CoM.
        com_vel_xy: (2,) m/s, its velocity.

    u = max_a |xi_a - o_a| / h_a with the instantaneous capture point xi = c + c-dot / omega
    (Pratt et al. 2006; module docstring). The max over two axes is differentiable almost
    everywhere (its derivative is that of the larger term).
    """
    xi = com_xy + com_vel_xy / area.omega
    return jnp.max(jnp.abs(xi - area.center) / area.half)


def leg_torque_usage(tau, limit) -> jnp.ndarray:
    """The leg torque usage U of one tick: () max_j |tau_j| / tau_max_j over the leg joints,
    0 at zero torque, 1 when a joint's torque is at its limit (the balancer clips there).

    Args:
        tau: (n_leg,) N m, the torques applied to the leg joints (hips, knees, ankles).
        limit: (n_leg,) N m, their limits (the actuators' control ranges).
    """
    return jnp.max(jnp.abs(tau) / limit)


def _measures(ids: MetricIds, state_stance, sole_ref_xy, dx):
    """Instantaneous (pelvis z, stance tilt, stance slide, clearance) of ``dx``: four () arrays."""
    pelvis = dx.xpos[ids.base_body, 2]
    soles = jnp.array(ids.sole_sites)
    tilts = jnp.stack([sole_tilt(dx, s) for s in ids.sole_sites])
    slides = _safe_norm(dx.site_xpos[soles, :2] - sole_ref_xy)
    # Swing soles contribute 0, the neutral element of the max (tilt and slide are >= 0).
    tilt = jnp.max(jnp.where(state_stance, tilts, 0.0))
    slide = jnp.max(jnp.where(state_stance, slides, 0.0))
    z = jnp.concatenate(
        [dx.xpos[jnp.array(ids.clearance_bodies), 2], dx.site_xpos[ids.head_site, 2][None]]
    )
    return pelvis, tilt, slide, jnp.min(z)


def _diverged_now(criteria: RecoveryCriteria, dx) -> jnp.ndarray:
    arrays = (dx.qpos, dx.qvel, dx.xpos, dx.site_xpos, dx.site_xmat, dx.subtree_com)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in arrays]))
    # NaN compares False, so these only catch large finite values; non-finite ones are above.
    absurd = (jnp.max(jnp.abs(dx.qvel)) >= criteria.max_abs_qvel) | (
        jnp.max(jnp.abs(dx.xpos)) >= criteria.max_abs_pos_m
    )
    return ~finite | absurd


def _violated(criteria: RecoveryCriteria, state: MetricsState) -> jnp.ndarray:
    """Whether any of the four time-accumulated criteria is violated (slack <= 0)."""
    return (
        (state.pelvis_min_m <= criteria.pelvis_min_height_m)
        | (state.tilt_max_rad >= math.radians(criteria.sole_max_tilt_deg))
        | (state.slide_max_m >= criteria.sole_max_slide_m)
        | (state.clearance_min_m <= criteria.body_min_clearance_m)
    )


# --------------------------------------------------------------------------------------------
# Accumulator


def init(mx, dx, support: str, area: CaptureArea, com_vel_xy) -> MetricsState:
    """Start the accumulator from the current data (its kinematics must be current).

    Args:
        mx: ``mjx.Model`` (or ``MjModel``) of TORO.
        dx: ``mjx.Data`` at the rollout's start (after forward kinematics).
        support: static, ``"double"`` or ``"single_right"``: which soles are stance.
        area: the support area and pendulum of the capture coordinate.
        com_vel_xy: (2,) m/s, the whole-body CoM's velocity in ``dx`` (world xy).

    The initial configuration counts as the first sample: the extremes start at its values, so
    a rollout that starts fallen is reported as fallen (``fall_time_s`` = the time of the first
    ``update``, or ``start_s`` if there was none).
    """
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    ids = metric_ids(mx)
    stance = jnp.array([True, support == "double"])
    sole_ref = dx.site_xpos[jnp.array(ids.sole_sites), :2]
    pelvis, tilt, slide, clearance = _measures(ids, stance, sole_ref, dx)
    finite = jnp.all(jnp.isfinite(dx.qpos)) & jnp.all(jnp.isfinite(dx.xpos))
    return MetricsState(
        stance=stance,
        sole_ref_xy=sole_ref,
        start_s=jnp.asarray(dx.time, dtype=pelvis.dtype),
        pelvis_min_m=pelvis,
        tilt_max_rad=tilt,
        slide_max_m=slide,
        clearance_min_m=clearance,
        diverged=~finite,
        fall_time_s=jnp.asarray(jnp.inf, dtype=pelvis.dtype),
        area=area,
        capture_max=capture_coordinate(area, dx.subtree_com[0, :2], com_vel_xy),
        torque_usage_ref=jnp.asarray(-1.0, dtype=pelvis.dtype),
        torque_usage_max=jnp.zeros((), dtype=pelvis.dtype),
    )


def update(
    criteria: RecoveryCriteria, state: MetricsState, mx, dx, t, com_vel_xy, torque_usage
) -> MetricsState:
    """Fold one sample ``dx`` (time ``t``, s; ``com_vel_xy`` (2,) m/s, its whole-body CoM
    velocity, world xy; ``torque_usage`` (), the leg torque usage U of the torques applied in
    this tick, ``leg_torque_usage``) into the running extremes.

    Pure jnp, no control flow on traced values: use it in a ``lax.scan`` carry and under
    ``vmap``. ``criteria`` is static (hashable). NaNs propagate into the extremes on purpose;
    ``diverged`` records them and ``finalize`` then reports status 2.
    """
    ids = metric_ids(mx)
    pelvis, tilt, slide, clearance = _measures(ids, state.stance, state.sole_ref_xy, dx)
    new = state._replace(
        pelvis_min_m=jnp.minimum(state.pelvis_min_m, pelvis),
        tilt_max_rad=jnp.maximum(state.tilt_max_rad, tilt),
        slide_max_m=jnp.maximum(state.slide_max_m, slide),
        clearance_min_m=jnp.minimum(state.clearance_min_m, clearance),
        diverged=state.diverged | _diverged_now(criteria, dx),
        capture_max=jnp.maximum(
            state.capture_max, capture_coordinate(state.area, dx.subtree_com[0, :2], com_vel_xy)
        ),
        torque_usage_ref=jnp.where(
            state.torque_usage_ref < 0, torque_usage, state.torque_usage_ref
        ),
        torque_usage_max=jnp.maximum(state.torque_usage_max, torque_usage),
    )
    t = jnp.asarray(t, dtype=state.fall_time_s.dtype)
    first = jnp.isinf(state.fall_time_s) & _violated(criteria, new)
    return new._replace(fall_time_s=jnp.where(first, t, state.fall_time_s))


# --------------------------------------------------------------------------------------------
# Verdict


def slacks(criteria: RecoveryCriteria, state: MetricsState, com_dist_m) -> jnp.ndarray:
    """The five normalized slacks (``SLACK_NAMES`` order): (5,), dimensionless, > 0 = holds."""
    tilt_max = math.radians(criteria.sole_max_tilt_deg)
    return jnp.stack(
        [
            (state.pelvis_min_m - criteria.pelvis_min_height_m) / criteria.pelvis_scale_m,
            (tilt_max - state.tilt_max_rad) / tilt_max,
            (criteria.sole_max_slide_m - state.slide_max_m) / criteria.sole_max_slide_m,
            (state.clearance_min_m - criteria.body_min_clearance_m) / criteria.clearance_scale_m,
            (criteria.final_com_tol_m - com_dist_m) / criteria.final_com_tol_m,
        ]
    )


def soft_margin(s: jnp.ndarray, temperature: float) -> jnp.ndarray:
    """Sign-exact soft-min of slacks ``s`` (n,): () with ``> 0`` iff every s_i > 0.

    All positive: (sum s_i^(-1/tau))^(-tau) = exp(-tau LSE(-log s / tau)), in
    [n^-tau min s, min s]. Otherwise: -(sum_{s_i<0} |s_i|^(1/tau))^tau, in [n^tau min s, min s].
    Exactly 0 when the smallest slack is 0. Assumes finite ``s``.
    """
    tau = temperature
    pos = s > 0
    all_pos = jnp.all(pos)
    # Double-where throughout: log of a non-positive slack is NaN/-inf in the branch that is
    # not selected, and its derivative would poison jvp/grad; feed harmless 1s instead.
    log_s = jnp.log(jnp.where(pos, s, 1.0))
    g_pos = jnp.exp(-tau * jax.nn.logsumexp(-log_s / tau))
    neg = s < 0
    any_neg = jnp.any(neg)
    log_v = jnp.log(jnp.where(neg, -s, 1.0))
    weights = jnp.where(any_neg, neg, True).astype(s.dtype)  # LSE over the violated slacks only
    g_neg = -jnp.exp(tau * jax.nn.logsumexp(log_v / tau, b=weights))
    return jnp.where(all_pos, g_pos, jnp.where(any_neg, g_neg, 0.0))


def finalize(criteria: RecoveryCriteria, state: MetricsState, dx, com_ref_xy) -> RolloutMetrics:
    """Verdict of a rollout from its accumulated state and its final data.

    Args:
        criteria: thresholds (static).
        state: the accumulator after the last ``update``.
        dx: ``mjx.Data`` at the end (``subtree_com[0]`` = whole-body CoM, world frame).
        com_ref_xy: (2,) m, world xy the CoM should return to.

    Returns:
        ``RolloutMetrics`` (see the module docstring for the definitions).
    """
    com_xy = dx.subtree_com[0, :2]
    com_dist = _safe_norm(com_xy - jnp.asarray(com_ref_xy, dtype=com_xy.dtype))
    s = slacks(criteria, state, com_dist)
    diverged = state.diverged | ~jnp.all(jnp.isfinite(s))
    posture_ok = jnp.all(s[:4] > 0)
    settled = s[4] > 0
    recovered = ~diverged & posture_ok & settled
    status = jnp.where(
        diverged,
        STATUS_DIVERGED,
        jnp.where(~posture_ok, STATUS_FELL, jnp.where(~settled, STATUS_NOT_SETTLED, 0)),
    ).astype(jnp.int32)
    s_safe = jnp.where(jnp.isfinite(s), s, -1.0)  # never selected when diverged (see below)
    capture = 1.0 - state.capture_max
    # U_0 < 1 at any standing posture the balancer holds; the clamp only keeps the division
    # finite for a rollout that started at a torque limit.
    headroom = jnp.maximum(1.0 - state.torque_usage_ref, 1e-3)
    reserve = (1.0 - state.torque_usage_max) / headroom
    terms = s_safe
    if criteria.margin in ("capture", "reserve"):
        kappa = criteria.capture_softness

        def floor(x):
            return kappa * jax.nn.softplus(jnp.where(jnp.isfinite(x), x, 0.0) / kappa)

        c = floor(capture)
        if criteria.margin == "reserve":
            c = c * floor(reserve)
        terms = jnp.concatenate([s_safe, c[None]])
    margin = jnp.where(
        diverged, criteria.diverged_margin, soft_margin(terms, criteria.softmin_temperature)
    )
    # A violation already present at init was never timed by update: it happened at the start.
    fell_untimed = (status == STATUS_FELL) & jnp.isinf(state.fall_time_s)
    fall_time = jnp.where(fell_untimed, state.start_s, state.fall_time_s)
    return RolloutMetrics(
        recovered=recovered,
        margin=margin,
        status=status,
        fall_time_s=fall_time,
        slacks=s,
        capture=capture,
        torque_reserve=reserve,
    )
