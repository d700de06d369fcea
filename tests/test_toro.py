"""Model facts of the packaged TORO MJCF (issue: foundation)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from cam_push.robot import build as _model_build
from cam_push.robot import toro

TABLE = Path(__file__).resolve().parents[2] / "shared" / "toro" / "toro_parameters.json"


def test_structure(toro_model):
    m = toro_model
    types = list(m.jnt_type)
    assert types.count(mujoco.mjtJoint.mjJNT_FREE) == 1 and types[0] == mujoco.mjtJoint.mjJNT_FREE
    assert types.count(mujoco.mjtJoint.mjJNT_HINGE) == 27 and m.njnt == 28
    assert m.nq == 34 and m.nv == 33 and m.nu == 27
    assert m.opt.timestep == pytest.approx(0.001)
    # one motor per hinge, in joint order, limited by the table's efforts
    assert [int(j) for j in m.actuator_trnid[:, 0]] == list(range(1, 28))
    assert [m.actuator(i).name for i in range(m.nu)] == list(toro.actuated_joints())
    assert np.all(m.actuator_ctrllimited) and np.all(m.actuator_ctrlrange[:, 1] > 0)
    assert m.actuator("j_rl_knee").ctrlrange[1] == pytest.approx(165.0)
    assert m.actuator("j_neck_sagittal").ctrlrange[1] == pytest.approx(8.4)
    assert sum(len(g) for g in toro.JOINT_GROUPS.values()) == 27


def test_mass_and_height(toro_model):
    m = toro_model
    assert m.body_subtreemass[0] == pytest.approx(toro.PAPER_MASS_KG, abs=1e-9)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    # knees bent in `stand` (0.8 rad); straight legs (zero pose) give the table's 1.742 m
    assert 1.62 < d.site(toro.HEAD_SITE).xpos[2] < 1.74
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    sole_z = d.site("right_sole").xpos[2]
    assert d.site(toro.HEAD_SITE).xpos[2] - sole_z == pytest.approx(1.742, abs=0.005)


def test_only_sole_floor_contacts(toro_model):
    m = toro_model
    assert m.npair == 2
    names = {m.geom(int(g)).name for g in np.r_[m.pair_geom1, m.pair_geom2]}
    assert names == {"floor", *toro.SOLE_GEOMS}
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert np.allclose(m.pair_friction[:, 0], 1.0)
    for g in toro.SOLE_GEOMS:
        assert np.allclose(m.geom(g).size[:2], toro.SOLE_HALF_SIZE)


@pytest.mark.parametrize(("key", "n_contacts"), [("stand", 8), ("stand_right", 4)])
def test_keyframes_at_rest_in_contact(toro_model, key, n_contacts):
    m = toro_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(key).id)
    mujoco.mj_forward(m, d)
    assert np.all(d.qvel == 0)
    assert d.ncon == n_contacts
    stance = [0, 1] if key == "stand" else [0]
    soles = [d.site(s) for s in toro.SOLE_SITES]
    for i in stance:
        assert abs(soles[i].xpos[2]) < 0.01  # on the floor, within the soft-contact depth
        assert soles[i].xmat.reshape(3, 3)[2, 2] == pytest.approx(1.0, abs=1e-9)  # flat
    com = d.subtree_com[1]
    centre = np.mean([soles[i].xpos[:2] for i in stance], axis=0)
    assert np.allclose(com[:2], centre, atol=1e-6)
    if key == "stand_right":
        assert 0.05 <= soles[1].xpos[2] <= 0.10  # swing sole lifted 5-10 cm
        gap = soles[1].xpos[1] - soles[0].xpos[1] - 2 * toro.SOLE_HALF_SIZE[1]
        assert gap >= _model_build.SOLE_CLEARANCE_M - 1e-6  # clear of the stance sole
    # joints within their ranges
    for j in range(1, m.njnt):
        q = d.qpos[m.jnt_qposadr[j]]
        assert m.jnt_range[j, 0] <= q <= m.jnt_range[j, 1], m.joint(j).name


def _run(m, key, seconds, pd: bool):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(key).id)
    q0 = d.qpos[7:].copy()
    lo, hi = m.actuator_ctrlrange.T
    heights = []
    for _ in range(int(seconds / m.opt.timestep)):
        if pd:
            d.ctrl[:] = np.clip(-800.0 * (d.qpos[7:] - q0) - 20.0 * d.qvel[6:], lo, hi)
        mujoco.mj_step(m, d)
        heights.append(d.qpos[2])
    return d, np.array(heights)


def test_passive_model_falls(toro_model):
    _, z = _run(toro_model, "stand", 2.0, pd=False)
    assert z.min() < 0.6  # the pelvis (1.09 m at rest) collapses


def test_joint_pd_holds_stand(toro_model):
    d, z = _run(toro_model, "stand", 2.0, pd=True)
    assert z.min() > z[0] - 0.02 and np.isfinite(d.qpos).all()
    # the PD's static deflection under the stance's knee torque: about 1.2 cm
    assert abs(d.qpos[2] - z[0]) < 0.02
    assert d.ncon == 8


@pytest.mark.skipif(not TABLE.exists(), reason="parameter table not beside the checkout")
def test_committed_mjcf_is_generated_from_table():
    assert _model_build.build(TABLE) == Path(toro.model_xml_path()).read_text()


@pytest.mark.skipif(not TABLE.exists(), reason="parameter table not beside the checkout")
def test_keyframes_minimize_the_joint_limit_criterion():
    """The keyframes' free parameters minimize Liegeois' criterion on the leg joints: moving the
    knee (and in stand_right the swing sole) one coarse step either way centres the leg joints
    less; and the stance keeps every leg joint well inside its range."""
    import json

    xml = _model_build.build_mjcf(json.loads(TABLE.read_text()))
    m = mujoco.MjModel.from_xml_string(xml)
    keys = _model_build.solve_keyframes(xml)
    dk, dy = _model_build._COARSE_KNEE, _model_build._COARSE_Y
    for name, (params, q) in keys.items():
        best = _model_build._centering(m, q)
        steps = [(dk,), (-dk,)] if name == "stand" else [(dk, 0), (-dk, 0), (0, dy)]
        for step in steps:
            other = tuple(a + b for a, b in zip(params, step, strict=True))
            _, q2 = _model_build.solve_keyframes(xml, {name: other})[name]
            if q2 is not None:
                assert _model_build._centering(m, q2) > best, (name, other)
        for joint in toro.LEG_JOINTS:
            j = m.joint(joint).id
            v = q[m.jnt_qposadr[j]]
            assert min(v - m.jnt_range[j, 0], m.jnt_range[j, 1] - v) > 0.1, (name, joint)
