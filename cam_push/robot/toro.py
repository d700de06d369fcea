"""The TORO humanoid model (27 actuated DoF + free-floating pelvis) and its names.

The MJCF lives in ``cam_push/robot/assets/toro.xml``; it is generated from the TORO parameter table
by ``cam_push.robot.build`` (which documents every modelling decision: mass reconciliation to the
paper's 79.2 kg, welded hand rolls, sole boxes, drive armature). Other modules take names and
index sets from here, never magic offsets.
"""

from __future__ import annotations

import copy
import functools
from importlib import resources

import mujoco
import numpy as np

from cam_push.robot.build import JOINT_GROUPS

__all__ = [
    "ARM_JOINTS",
    "BASE_BODY",
    "FOOT_BODIES",
    "HEAD_SITE",
    "JOINT_GROUPS",
    "KEYFRAMES",
    "LEG_JOINTS",
    "PAPER_HEIGHT_M",
    "PAPER_MASS_KG",
    "PUSH_SITE",
    "SOLE_GEOMS",
    "SOLE_HALF_SIZE",
    "SOLE_SITES",
    "actuated_joints",
    "dof_indices",
    "keyframe_qpos",
    "load_model",
    "model_xml_path",
    "qpos_indices",
    "velocity_limits",
]

PAPER_MASS_KG = 79.2
PAPER_HEIGHT_M = 1.74

BASE_BODY = "hip_base"  # the paper's "hip": the floating base whose orientation R_b is controlled
PUSH_SITE = "push_point"  # on the pelvis at hip height (pelvis COM height); pushes act here
HEAD_SITE = "head_top"
# Ordered (right, left) everywhere in the package, as the paper stacks nu = (nu_r, nu_l).
SOLE_SITES = ("right_sole", "left_sole")  # centre of each sole's contact surface
SOLE_GEOMS = ("right_sole", "left_sole")
FOOT_BODIES = ("RL_end_effector", "LL_end_effector")  # bodies carrying the sole boxes
SOLE_HALF_SIZE = (0.1, 0.05)  # (x, y) m: half length and half width of each sole box
KEYFRAMES = ("stand", "stand_right")

LEG_JOINTS = (*JOINT_GROUPS["right_leg"], *JOINT_GROUPS["left_leg"])
ARM_JOINTS = (*JOINT_GROUPS["right_arm"], *JOINT_GROUPS["left_arm"])


def model_xml_path() -> str:
    """Path of the packaged TORO MJCF."""
    return str(resources.files("cam_push.robot") / "assets" / "toro.xml")


@functools.cache
def _load_cached() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(model_xml_path())


def load_model() -> mujoco.MjModel:
    """Load the TORO ``MjModel`` (a fresh copy each call, so callers may edit it)."""
    return copy.deepcopy(_load_cached())


def actuated_joints() -> tuple[str, ...]:
    """The 27 actuated hinge joints in MuJoCo (and motor) order."""
    return tuple(n for g in JOINT_GROUPS.values() for n in g)


def dof_indices(model: mujoco.MjModel, joints) -> np.ndarray:
    """Indices into ``qvel`` (the dof axis, size nv) of hinge joints given by name."""
    return np.array([model.jnt_dofadr[model.joint(n).id] for n in joints], dtype=np.int32)


def qpos_indices(model: mujoco.MjModel, joints) -> np.ndarray:
    """Indices into ``qpos`` (size nq) of hinge joints given by name."""
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in joints], dtype=np.int32)


def velocity_limits(model: mujoco.MjModel) -> np.ndarray:
    """Joint velocity limits ``(n,)`` rad/s in motor order (the table's, stored as custom data)."""
    return model.numeric("velocity_limits").data.copy()


def keyframe_qpos(model: mujoco.MjModel, name: str) -> np.ndarray:
    """``qpos`` of the keyframe ``name`` (one of ``KEYFRAMES``)."""
    if name not in KEYFRAMES:
        raise ValueError(f"keyframe must be one of {KEYFRAMES}, got {name!r}")
    return model.key(name).qpos.copy()
