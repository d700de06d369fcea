r"""Build the TORO MJCF (``cam_push/robot/assets/toro.xml``) from the parameter table.

The table is ``../shared/toro/toro_parameters.json`` (numbers read from the public TORO URDF; see
its README). The generated XML is committed so an installed package needs no table; a test
regenerates it and checks that the committed file is what this script writes.

Run from the repository root::

    python -m cam_push.robot.build ../shared/toro/toro_parameters.json \
        cam_push/robot/assets/toro.xml

Modelling decisions (all repeated in the XML header so the model file is self-describing):

* The six virtual floating-base joints are dropped; ``hip_base`` (the paper's "hip", the base
  link) gets a MuJoCo free joint.
* The two hand-plate roll joints are not among the paper's 27 DoF: they are welded (the hand
  bodies keep their place and mass).
* Mass: the table sums to 77.688 kg; the paper gives 79.2 kg. The 1.512 kg are reconciled as
  (a) the 0.1 kg hand plates become 0.5 kg hands (+0.8 kg; TORO carries real hands, the URDF only
  plates), (b) the remaining 0.712 kg go to the trunk, whose inertia is scaled by the same factor
  and whose COM is unchanged (batteries/electronics spread like the trunk's own mass).
* The 0.001 kg sole stubs keep their mass; their 0.001 kg m^2 inertia (inconsistent with 1 g) is
  replaced by the inertia of a 1 g box of the sole's size.
* Feet: a 0.2 x 0.1 x 0.02 m box per sole, centred on the sole frame as in the URDF, so the contact
  surface lies 0.01 m below the sole frame; the ``*_sole`` sites sit on that surface.
  Only sole-floor contacts exist, as explicit contact pairs (friction 1.0); every other geom is
  visual only.
* 27 torque motors (ctrl in N m) limited by the table's efforts.
* Armature (reflected rotor inertia of harmonic-drive joints) and viscous damping are estimates,
  documented per joint group in ``_DRIVE``; the table has none.
* Keyframes ``stand`` (double support) and ``stand_right`` (on the right leg, the left sole
  lifted 0.07 m, flat) hold the soles flat at the table's hip width, the CoM over the support
  centre (both soles, or the right sole) and the pelvis upright; the arms hang at the table's
  calibration angles. Their remaining freedom, the knee bend (and in ``stand_right`` the swing
  sole's lateral place, at least 0.02 m clear of the stance sole), is chosen for room in the
  legs, both ways: the hip strategy rotates the pelvis in any direction while the balancer holds
  the soles and the CoM, and every leg joint follows. The keyframe minimizes Liegeois'
  joint-limit criterion over the 12 leg joints, the mean of ((q - q_mid) / half-range)^2
  (A. Liegeois, IEEE Trans. SMC 1977), on a grid of 0.005 rad of knee and 0.005 m of swing-sole
  place. ``_pelvis_rooms`` reports what this leaves: the pelvis rotation, per axis and sign, at
  which a first leg joint reaches its limit.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

PAPER_MASS_KG = 79.2
HAND_MASS_KG = 0.5

# Actuated joints in MuJoCo order (the URDF's depth-first order), grouped as the paper's 27 DoF.
JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "right_leg": (
        "j_rl_frontal",
        "j_rl_sagittal",
        "j_rl_self_rotation",
        "j_rl_knee",
        "j_rl_ankle_frontal",
        "j_rl_ankle_sagittal",
    ),
    "left_leg": (
        "j_ll_frontal",
        "j_ll_sagittal",
        "j_ll_self_rotation",
        "j_ll_knee",
        "j_ll_ankle_frontal",
        "j_ll_ankle_sagittal",
    ),
    "waist": ("j_waist",),
    "right_arm": (
        "j_ra_sagittal",
        "j_ra_frontal",
        "j_ra_self_rotation",
        "j_ra_elbow",
        "j_ra_wrist_self_rotation",
        "j_ra_wrist_frontal",
    ),
    "left_arm": (
        "j_la_sagittal",
        "j_la_frontal",
        "j_la_self_rotation",
        "j_la_elbow",
        "j_la_wrist_self_rotation",
        "j_la_wrist_frontal",
    ),
    "neck": ("j_neck_self_rotation", "j_neck_sagittal"),
}
WELDED_JOINTS = ("j_rhand_revolute", "j_lhand_revolute", "j_rfoot_fixed", "j_lfoot_fixed")

# (armature kg m^2, damping N m s/rad) per group. Estimates: TORO's joints are harmonic drives
# with ratio ~100-160 and frameless motors of ~1e-5 kg m^2 rotor inertia, i.e. 0.05-0.25 kg m^2
# reflected; we take the lower end, since the table's link inertias already include the drives'
# housings. Damping is the small viscous friction a torque-controlled joint keeps after friction
# compensation; it also damps the 1 kHz integration.
_DRIVE = {
    "right_leg": (0.08, 0.5),
    "left_leg": (0.08, 0.5),
    "waist": (0.08, 0.5),
    "right_arm": (0.03, 0.3),
    "left_arm": (0.03, 0.3),
    "neck": (0.01, 0.1),
}

# Keyframe postures (rad) for the joints not solved by the IK below: arms hang with the table's
# calibration angles (shoulder 15 deg forward/out, elbow 70 deg), neck and waist zero.
_ARM_POSE = {
    "sagittal": math.radians(15.0),
    "frontal": math.radians(15.0),
    "self_rotation": math.radians(-15.0),
    "elbow": math.radians(70.0),
    "wrist_self_rotation": 0.0,
    "wrist_frontal": 0.0,
}
SWING_LIFT_M = 0.07  # swing-sole lift of stand_right (contact surface above the floor)
SOLE_CLEARANCE_M = 0.02  # least lateral gap between the sole boxes in stand_right
# Search grid of the keyframes' free parameters (knee bend rad, swing sole lateral offset m):
# coarse steps, then the final resolution around the best coarse point.
_KNEE_RANGE = (0.25, 1.25)
_COARSE_KNEE, _FINE_KNEE = 0.05, 0.005
_COARSE_Y, _FINE_Y = 0.01, 0.005


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.atleast_1d(v))


def _rpy_to_quat(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw, R = Rz(yaw) Ry(pitch) Rx(roll), as a (w, x, y, z) quat."""
    r, p, y = rpy
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return q / np.linalg.norm(q)


def _box_inertia(mass: float, size) -> list[float]:
    a, b, c = size
    return [
        mass * (b * b + c * c) / 12,
        mass * (a * a + c * c) / 12,
        mass * (a * a + b * b) / 12,
        0.0,
        0.0,
        0.0,
    ]


def _group_of(joint: str) -> str:
    for g, names in JOINT_GROUPS.items():
        if joint in names:
            return g
    raise KeyError(joint)


def build_mjcf(table: dict) -> str:
    """Return the TORO MJCF text for the parameter table ``table`` (the parsed JSON)."""
    links = {l["name"]: l for l in table["links"]}
    joints = [j for j in table["joints"] if not j.get("virtual")]
    children: dict[str, list[dict]] = {}
    for j in joints:
        children.setdefault(j["parent"], []).append(j)
    foot = table["foot"]
    sole_size = (foot["sole_length"], foot["sole_width"], foot["contact_box_thickness"])

    total_table = sum(l["mass"] for l in table["links"] if not l.get("virtual"))
    hand_stub = links["ra_end_effector"]["mass"] + links["la_end_effector"]["mass"]
    trunk_extra = PAPER_MASS_KG - (total_table - hand_stub + 2 * HAND_MASS_KG)
    trunk_scale = (links["trunk"]["mass"] + trunk_extra) / links["trunk"]["mass"]

    def inertial(name: str) -> str:
        l = links[name]
        mass, inertia = l["mass"], list(l["inertia"])
        if name == "trunk":
            mass, inertia = mass * trunk_scale, [v * trunk_scale for v in inertia]
        elif name in ("ra_end_effector", "la_end_effector"):
            mass, inertia = HAND_MASS_KG, _box_inertia(HAND_MASS_KG, (0.1, 0.1, 0.04))
        elif name in ("RL_end_effector", "LL_end_effector"):
            inertia = _box_inertia(mass, sole_size)
        return (
            f'<inertial pos="{_fmt(l["com"])}" mass="{mass:.10g}" fullinertia="{_fmt(inertia)}"/>'
        )

    out: list[str] = []

    def body(name: str, parent_joint: dict | None, depth: int) -> None:
        ind = "  " * depth
        if parent_joint is None:
            out.append(f'{ind}<body name="{name}" pos="0 0 1.1" childclass="toro">')
            out.append(f'{ind}  <freejoint name="root"/>')
        else:
            pos, quat = parent_joint["origin_xyz"], _rpy_to_quat(parent_joint["origin_rpy"])
            out.append(f'{ind}<body name="{name}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">')
            jn = parent_joint["name"]
            if parent_joint["type"] == "revolute" and jn not in WELDED_JOINTS:
                arm, damp = _DRIVE[_group_of(jn)]
                out.append(
                    f'{ind}  <joint name="{jn}" axis="{_fmt(parent_joint["axis"])}" '
                    f'range="{parent_joint["lower"]:.10g} {parent_joint["upper"]:.10g}" '
                    f'armature="{arm:g}" damping="{damp:g}"/>'
                )
        out.append(f"{ind}  {inertial(name)}")
        # Visual capsules from this frame to each child's origin (no mass, no collision).
        for cj in children.get(name, []):
            p = np.asarray(cj["origin_xyz"], float)
            if np.linalg.norm(p) > 1e-3:
                out.append(f'{ind}  <geom class="visual" type="capsule" fromto="0 0 0 {_fmt(p)}"/>')
        if name in ("RL_end_effector", "LL_end_effector"):
            side = "right" if name.startswith("R") else "left"
            half = [s / 2 for s in sole_size]
            out.append(
                f'{ind}  <geom name="{side}_sole" class="sole" type="box" size="{_fmt(half)}"/>'
            )
            out.append(f'{ind}  <site name="{side}_sole" pos="0 0 {-half[2]:.10g}"/>')
        if name == "hip_base":
            # Push point at hip height, on the pelvis centre line (the pelvis COM height).
            out.append(f'{ind}  <site name="push_point" pos="0 0 {links[name]["com"][2]:.10g}"/>')
            out.append(f'{ind}  <site name="hip" pos="0 0 0"/>')
        if name == "neck_link2":
            d = table["derived"]
            top = d["head_top_above_sole_from_head_mesh"] - d["neck_pitch_joint_above_sole"]
            out.append(f'{ind}  <site name="head_top" pos="0 0 {top:.10g}"/>')
            out.append(f'{ind}  <geom class="visual" type="sphere" size="0.1" pos="0 0 0.09"/>')
        for cj in children.get(name, []):
            body(cj["child"], cj, depth + 1)
        out.append(f"{ind}</body>")

    body("hip_base", None, 2)

    effort = {j["name"]: j["effort"] for j in joints}
    velocity = {j["name"]: j["velocity"] for j in joints}
    actuated = [n for g in JOINT_GROUPS.values() for n in g]
    motors = [
        f'    <motor name="{n}" joint="{n}" ctrlrange="{-effort[n]:g} {effort[n]:g}"/>'
        for n in actuated
    ]
    header = __doc__.split("Modelling decisions", 1)[1].split("\n", 1)[1].rstrip()
    return "\n".join(
        [
            "<!-- TORO humanoid for cam_push: generated by cam_push/robot/build.py from",
            "     toro_parameters.json; do not edit by hand. Modelling decisions:",
            header.replace("``", "'").replace("--", "-"),
            f"     Trunk mass scale for the 79.2 kg total: {trunk_scale:.8f}"
            f" (+{trunk_extra:.4f} kg). -->",
            '<mujoco model="toro">',
            '  <compiler angle="radian" autolimits="true"/>',
            # Newton with few iterations: contacts are only sole-floor pairs, which converge in
            # 2-4 Newton steps; implicitfast integrates the joint damping stably at 1 kHz.
            '  <option timestep="0.001" integrator="implicitfast" solver="Newton" iterations="4"'
            ' ls_iterations="8" cone="pyramidal"/>',
            '  <size memory="2M"/>',
            "  <default>",
            '    <default class="toro">',
            '      <geom contype="0" conaffinity="0"/>',
            '      <joint limited="true"/>',
            '      <default class="visual">',
            '        <geom size="0.03" rgba="0.7 0.7 0.75 1" group="1" density="0"/>',
            "      </default>",
            '      <default class="sole">',
            '        <geom rgba="0.2 0.2 0.25 1" group="2" density="0"/>',
            "      </default>",
            "    </default>",
            "  </default>",
            "  <worldbody>",
            '    <light pos="0 0 4" dir="0 0 -1"/>',
            '    <geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="0"'
            ' rgba="0.8 0.8 0.8 1"/>',
            *out,
            "  </worldbody>",
            "  <contact>",
            '    <pair name="right_sole_floor" geom1="floor" geom2="right_sole" condim="3"'
            ' solref="0.005 1" friction="1 1 0.005 0.0001 0.0001"/>',
            '    <pair name="left_sole_floor" geom1="floor" geom2="left_sole" condim="3"'
            ' solref="0.005 1" friction="1 1 0.005 0.0001 0.0001"/>',
            "  </contact>",
            "  <actuator>",
            *motors,
            "  </actuator>",
            "  <custom>",
            # Joint velocity limits (rad/s, motor order) of the table: MuJoCo has no such field;
            # the motion optimization (eq. 17) reads them through toro.velocity_limits.
            f'    <numeric name="velocity_limits" data="{_fmt([velocity[n] for n in actuated])}"/>',
            "  </custom>",
            "</mujoco>",
            "",
        ]
    )


# ---------------------------------------------------------------------------------------------
# Keyframes: a small damped least-squares IK on the MuJoCo model (numpy + mujoco C functions).


def _ik(m, d, tasks, free_dofs, iters: int = 200) -> float:
    """Gauss-Newton on stacked tasks; each task returns (residual (k,), jacobian (k, nv))."""
    import mujoco

    err = np.inf
    for _ in range(iters):
        mujoco.mj_forward(m, d)
        rs, js = zip(*(t(m, d) for t in tasks), strict=True)
        r, J = np.concatenate(rs), np.vstack(js)[:, free_dofs]
        err = float(np.max(np.abs(r)))
        if err < 1e-10:
            break
        dq = np.zeros(m.nv)
        dq[free_dofs] = -np.linalg.solve(J.T @ J + 1e-9 * np.eye(J.shape[1]), J.T @ r)
        dq *= min(1.0, 0.1 / max(np.max(np.abs(dq)), 1e-12))  # trust region: 0.1 rad or m
        mujoco.mj_integratePos(m, d.qpos, dq, 1.0)
    return err


def _site_task(name: str, pos, weight: float = 1.0):
    import mujoco

    mat = np.eye(3)

    def f(m, d):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        R = d.site_xmat[sid].reshape(3, 3)
        # orientation error: vee(log(mat^T R)) ~ 0.5 vee(mat^T R - R^T mat) expressed in world
        E = mat.T @ R
        e_loc = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        r = np.concatenate([d.site_xpos[sid] - pos, mat @ e_loc])
        return weight * r, weight * np.vstack([jp, jr])

    return f


def _com_xy_task(xy):
    import mujoco

    def f(m, d):
        jc = np.zeros((3, m.nv))
        mujoco.mj_jacSubtreeCom(m, d, jc, 0)
        return d.subtree_com[0][:2] - xy, jc[:2]

    return f


def _base_orientation_task():
    def f(m, d):
        R = d.xmat[1].reshape(3, 3)
        e = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        J = np.zeros((3, m.nv))
        J[:, 3:6] = R  # free-joint angular velocity is in the body frame
        return e, J

    return f


def _centering(m, q) -> float:
    """Liegeois' joint-limit criterion of the 12 leg joints at ``q``: the mean of
    ``((q - q_mid) / half-range)^2`` (0: every joint mid-range, 1: as if all at a limit)."""
    legs = [m.joint(n).id for g in ("right_leg", "left_leg") for n in JOINT_GROUPS[g]]
    v = q[[m.jnt_qposadr[j] for j in legs]]
    lo, hi = m.jnt_range[legs, 0], m.jnt_range[legs, 1]
    return float(np.mean(((v - 0.5 * (lo + hi)) / (0.5 * (hi - lo))) ** 2))


def _grid_min(solve, cost, grid_coarse, refine):
    """The grid point of least ``cost(qpos)``: over ``grid_coarse`` (a list of parameter
    tuples), then over ``refine(best)``. ``solve(params)`` returns a posture qpos or None."""
    best, best_cost, best_q = None, np.inf, None
    for grid in (grid_coarse, None):
        for params in grid if grid is not None else refine(best):
            q = solve(params)
            if q is None:
                continue
            c = cost(q)
            if c < best_cost:
                best, best_cost, best_q = params, c, q
    return best, best_q


def solve_keyframes(
    xml: str, fixed: dict[str, tuple] | None = None
) -> dict[str, tuple[tuple, np.ndarray]]:
    """Solve the ``stand`` and ``stand_right`` postures for the model text ``xml`` (the
    criterion is the module docstring's "Keyframes"): ``{name: (params, qpos)}`` with
    ``params`` the free parameters, ``(knee,)`` rad for ``stand`` and ``(knee, swing_y)``
    (rad, m) for ``stand_right``. ``fixed`` maps a name to its parameters to take instead of
    the criterion's (qpos None where the IK finds no such posture)."""
    fixed = {} if fixed is None else fixed
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    jid = {m.joint(i).name: i for i in range(m.njnt)}

    def set_arms(qpos):
        for side in ("ra", "la"):
            for k, v in _ARM_POSE.items():
                qpos[m.jnt_qposadr[jid[f"j_{side}_{k}"]]] = v

    def leg_dofs(*legs):
        out = list(range(6))
        for leg in legs:
            out += [int(m.jnt_dofadr[jid[n]]) for n in JOINT_GROUPS[leg]]
        return out

    def knee_task(name, value):
        def f(m, d):
            J = np.zeros((1, m.nv))
            J[0, m.jnt_dofadr[jid[name]]] = 1.0
            return np.array([d.qpos[m.jnt_qposadr[jid[name]]] - value]), J

        return f

    def start(knee):
        """Initial guess near a solution: knees bent, hip and ankle pitch sharing the bend,
        the soles' contact surfaces on the floor."""
        d.qpos[:] = m.qpos0
        set_arms(d.qpos)
        for leg in ("rl", "ll"):
            d.qpos[m.jnt_qposadr[jid[f"j_{leg}_knee"]]] = knee
            d.qpos[m.jnt_qposadr[jid[f"j_{leg}_sagittal"]]] = -knee / 2
            d.qpos[m.jnt_qposadr[jid[f"j_{leg}_ankle_sagittal"]]] = -knee / 2
        mujoco.mj_forward(m, d)
        d.qpos[2] -= min(d.site("right_sole").xpos[2], d.site("left_sole").xpos[2])
        mujoco.mj_forward(m, d)

    start(0.5)
    half_width = abs(d.site("right_sole").xpos[1] - d.site("left_sole").xpos[1]) / 2
    sole_w = 2 * m.geom("right_sole").size[1]
    x_sole = 0.0

    def solve(tasks, knee):
        start(knee)
        # 18 tasks for the 18 base + leg DoF: an exactly determined system.
        err = _ik(m, d, tasks, leg_dofs("right_leg", "left_leg"))
        return d.qpos.copy() if err <= 1e-6 else None

    def stand(params):
        (knee,) = params
        tasks = [
            _site_task("right_sole", np.array([x_sole, -half_width, 0.0])),
            _site_task("left_sole", np.array([x_sole, half_width, 0.0])),
            _com_xy_task(np.array([x_sole, 0.0])),
            _base_orientation_task(),
            knee_task("j_rl_knee", knee),  # the left knee follows by symmetry
        ]
        return solve(tasks, knee)

    def stand_right(params):
        knee, y = params
        if y - sole_w < -half_width + SOLE_CLEARANCE_M - 1e-12:
            return None  # the swing sole would come closer than the clearance
        tasks = [
            _site_task("right_sole", np.array([x_sole, -half_width, 0.0])),
            _site_task("left_sole", np.array([x_sole, y, SWING_LIFT_M])),
            _com_xy_task(np.array([x_sole, -half_width])),
            _base_orientation_task(),
            knee_task("j_rl_knee", knee),
        ]
        return solve(tasks, knee)

    def cost(q):
        return _centering(m, q)

    def steps(lo, hi, h):
        return [round(lo + i * h, 6) for i in range(round((hi - lo) / h) + 1)]

    knees = steps(*_KNEE_RANGE, _COARSE_KNEE)
    out = {}
    if "stand" in fixed:
        out["stand"] = (fixed["stand"], stand(fixed["stand"]))
    else:
        out["stand"] = _grid_min(
            stand,
            cost,
            [(k,) for k in knees],
            lambda b: [(k,) for k in steps(b[0] - _COARSE_KNEE, b[0] + _COARSE_KNEE, _FINE_KNEE)],
        )
    ys = steps(-half_width + SOLE_CLEARANCE_M + sole_w, half_width + 0.06, _COARSE_Y)
    if "stand_right" in fixed:
        out["stand_right"] = (fixed["stand_right"], stand_right(fixed["stand_right"]))
    else:
        out["stand_right"] = _grid_min(
            stand_right,
            cost,
            [(k, y) for k in knees for y in ys],
            lambda b: [
                (k, y)
                for k in steps(b[0] - _COARSE_KNEE, b[0] + _COARSE_KNEE, _FINE_KNEE)
                for y in steps(b[1] - _COARSE_Y, b[1] + _COARSE_Y, _FINE_Y)
            ],
        )
    for name, (_, q) in out.items():
        if q is None and name not in fixed:
            raise RuntimeError(f"{name} IK did not converge")
    return out


def _settle_depth(xml: str, qpos: np.ndarray) -> float:
    """Static sole penetration (m) of the soft contact model under the robot's weight.

    Measured rather than guessed: the robot is welded at ``qpos`` except for vertical sliding
    (a stiff joint PD holds the pose), and we read the deepest sole-floor contact after 1.5 s
    (not the base's drop: the joints' own static sag under the PD is not in the keyframe).
    """
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    q0 = qpos[7:].copy()
    for _ in range(1500):
        # Hold the joints stiffly and the base horizontally/rotationally (only z is free).
        d.ctrl[:] = -2000.0 * (d.qpos[7:] - q0) - 50.0 * d.qvel[6:]
        d.qpos[:2], d.qpos[3:7] = qpos[:2], qpos[3:7]
        d.qvel[:2], d.qvel[3:6] = 0.0, 0.0
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    return float(max(-d.contact.dist[: d.ncon])) if d.ncon else 0.0


def keyframes_xml(xml: str) -> str:
    """Return ``xml`` with a ``<keyframe>`` section holding ``stand`` and ``stand_right``."""
    keys = solve_keyframes(xml)
    (knee,), _ = keys["stand"]
    (knee_r, swing_y), _ = keys["stand_right"]
    lines = [
        f"  <!-- Keyframe parameters (Liegeois' criterion): stand knee {knee:.3f} rad;",
        f"       stand_right stance knee {knee_r:.3f} rad, swing sole at y = {swing_y:.3f} m. -->",
        "  <keyframe>",
    ]
    for name, (_, q) in keys.items():
        q = q.copy()
        q[2] -= _settle_depth(xml, q)
        lines.append(f'    <key name="{name}" qpos="{_fmt(np.round(q, 9))}"/>')
    lines.append("  </keyframe>")
    return xml.replace("</mujoco>", "\n".join(lines) + "\n</mujoco>")


def build(table_path: str | Path) -> str:
    table = json.loads(Path(table_path).read_text())
    return keyframes_xml(build_mjcf(table))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m cam_push.robot.build TABLE.json OUT.xml", file=sys.stderr)
        return 2
    Path(argv[1]).write_text(build(argv[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
