"""The compiled kinematics (reactive_dmp.robot._kinematics) against pinocchio."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from reactive_dmp.robot import RobotModel
from reactive_dmp.robot._kinematics import ChainTables, forward_kinematics, frame_jacobian, log3


@pytest.fixture(scope="module", params=["wam", "panda"])
def robot(request):
    return RobotModel.wam() if request.param == "wam" else RobotModel.panda()


def _fk(tables, q):
    nj, nf = tables.parent.shape[0], tables.frame_joint.shape[0]
    o_rot, o_pos, f_rot, f_pos = np.empty((nj, 3, 3)), np.empty((nj, 3)), np.empty((nf, 3, 3)), np.empty((nf, 3))
    forward_kinematics(q, *tables.args(), o_rot, o_pos, f_rot, f_pos)
    return o_rot, o_pos, f_rot, f_pos


def test_frames_and_jacobians_match_pinocchio(robot):
    model, data = robot.model, robot.model.createData()
    frames = [robot.ee_frame_id, *range(1, model.nframes)]
    tables = ChainTables.from_model(model, frames)
    assert tables is not None
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        o_rot, o_pos, f_rot, f_pos = _fk(tables, q)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        for j in range(1, model.njoints):
            np.testing.assert_allclose(o_rot[j], data.oMi[j].rotation, atol=1e-12)
            np.testing.assert_allclose(o_pos[j], data.oMi[j].translation, atol=1e-12)
        for k, f in enumerate(frames):
            np.testing.assert_allclose(f_rot[k], data.oMf[f].rotation, atol=1e-12)
            np.testing.assert_allclose(f_pos[k], data.oMf[f].translation, atol=1e-12)
        jac = np.empty((6, model.nv))
        frame_jacobian(0, tables.parent, tables.axis, tables.kind, tables.idx_q, tables.frame_joint, o_rot, o_pos,
                       f_pos, jac)
        ref = pin.computeFrameJacobian(model, data, q, robot.ee_frame_id, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jac, ref, atol=1e-12)


def test_unsupported_joints_are_declined():
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    model.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert ChainTables.from_model(model, [1]) is None


def test_prismatic_and_unaligned_axes_match_pinocchio():
    model = pin.Model()
    rng = np.random.default_rng(1)
    parent = 0
    joints = [pin.JointModelRevoluteUnaligned(*(a := rng.normal(size=3)) / np.linalg.norm(a)), pin.JointModelPY(),
              pin.JointModelPrismaticUnaligned(*(b := rng.normal(size=3)) / np.linalg.norm(b)), pin.JointModelRX()]
    for k, jm in enumerate(joints):
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3) * 0.3)
        parent = model.addJoint(parent, jm, placement, f"j{k}")
    tip = model.addFrame(pin.Frame("tip", parent, 0, pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3)),
                                   pin.FrameType.OP_FRAME))
    data = model.createData()
    tables = ChainTables.from_model(model, [tip])
    for _ in range(20):
        q = rng.uniform(-2, 2, model.nq)
        o_rot, o_pos, f_rot, f_pos = _fk(tables, q)
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(f_rot[0], data.oMf[tip].rotation, atol=1e-12)
        np.testing.assert_allclose(f_pos[0], data.oMf[tip].translation, atol=1e-12)
        jac = np.empty((6, model.nv))
        frame_jacobian(0, tables.parent, tables.axis, tables.kind, tables.idx_q, tables.frame_joint, o_rot, o_pos,
                       f_pos, jac)
        np.testing.assert_allclose(jac, pin.computeFrameJacobian(model, data, q, tip, pin.LOCAL_WORLD_ALIGNED),
                                   atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 2.0, np.pi - 1e-2, np.pi - 1e-4, np.pi - 1e-7, np.pi])
def test_log3_matches_pinocchio_from_zero_to_pi(angle):
    rng = np.random.default_rng(int(angle * 1e3))
    out = np.empty(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r = pin.exp3(axis * angle)
        log3(r, out)
        ref = pin.log3(r)
        if angle > np.pi - 1e-6:  # at pi, +axis and -axis are the same rotation
            assert min(np.abs(out - ref).max(), np.abs(out + ref).max()) < 1e-6
        else:
            np.testing.assert_allclose(out, ref, atol=1e-9)
        np.testing.assert_allclose(pin.exp3(out), r, atol=1e-9)
