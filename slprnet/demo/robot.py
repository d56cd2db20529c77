"""The robot in the physics client: motors, gripper, state (model: :mod:`slprnet.demo.robot_model`).

Conventions: those of :mod:`slprnet.demo.robot_model` (metres, radians, world frame of the bin, ``tcp``
between the finger pads). Only this client's motors move the robot during an episode; resetting joints
here would break a grasp in progress, so queries go to the kinematics client
(:class:`slprnet.demo.kinematics.Kinematics`).

pybullet has no mimic joints: the gripper's ``finger_joint`` is driven and the other five joints of the
linkage follow it through ``JOINT_GEAR`` constraints with the URDF's mimic multipliers.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from slprnet.demo.robot_model import (
    ARM_JOINTS,
    DRIVE_JOINT,
    FINGER_OPEN,
    GRIPPER_PREFIX,
    HOME_Q,
    MIMIC_JOINTS,
    PAD_LINKS,
    TCP_LINK,
    FloatArray,
    RobotModel,
    joint_indices,
    link_indices,
    load_robot,
    pose_to_matrix,
)
from slprnet.scenes.physics import import_pybullet

__all__ = ["Robot"]


class Robot:
    """The robot in the physics client: joint motors, gripper, and execution of joint-space paths.

    Args:
        model: the robot's URDF and base pose.
        cid: the physics client id.
    """

    def __init__(self, model: RobotModel, cid: int) -> None:
        self.p = import_pybullet()
        self.cid = cid
        self.model = model
        p = self.p
        self.body = load_robot(p, model, cid)
        joints = joint_indices(p, self.body, cid)
        links = link_indices(p, self.body, cid)
        self.arm = [joints[name] for name in ARM_JOINTS]
        # The suction tool has no moving joint: no drive, no linkage, no pads.
        self.drive: int | None = joints.get(DRIVE_JOINT)
        self.tcp = links[TCP_LINK]
        self.pads = [links[name] for name in PAD_LINKS if name in links]
        self.gripper_links = [i for name, i in links.items() if name.startswith(GRIPPER_PREFIX)] + [self.tcp]
        for j in range(p.getNumJoints(self.body, physicsClientId=cid)):
            # Free joints must not drift under gravity: the default motors of pybullet hold velocity 0,
            # which the arm's position motors and the gear constraints then override.
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=cid)
        for name, multiplier in MIMIC_JOINTS if self.drive is not None else ():
            c = p.createConstraint(
                self.body,
                self.drive,
                self.body,
                joints[name],
                jointType=p.JOINT_GEAR,
                jointAxis=[1, 0, 0],
                parentFramePosition=[0, 0, 0],
                childFramePosition=[0, 0, 0],
                physicsClientId=cid,
            )
            p.changeConstraint(c, gearRatio=-multiplier, maxForce=1000.0, erp=0.5, physicsClientId=cid)
        for link in self.pads:
            # Rubber pads: high friction, a little compliance so that contacts do not chatter.
            p.changeDynamics(
                self.body,
                link,
                lateralFriction=1.5,
                spinningFriction=0.01,
                rollingFriction=0.0,
                frictionAnchor=True,
                physicsClientId=cid,
            )
        self.reset(HOME_Q)

    # -- state ---------------------------------------------------------------------------------------

    def reset(self, q: npt.ArrayLike, finger: float = FINGER_OPEN) -> None:
        """Teleport the arm to ``q`` (6,) and the gripper to ``finger``; only before the episode starts or
        when a tool changer mounts this arm's tool."""
        p, cid = self.p, self.cid
        for j, v in zip(self.arm, np.asarray(q, dtype=np.float64), strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=cid)
        if self.drive is not None:
            p.resetJointState(self.body, self.drive, finger, physicsClientId=cid)
            joints = joint_indices(p, self.body, cid)
            for name, multiplier in MIMIC_JOINTS:
                p.resetJointState(self.body, joints[name], multiplier * finger, physicsClientId=cid)
        self.hold(q)
        self.set_gripper(finger)

    def q(self) -> FloatArray:
        """``(6,)`` current arm joint positions."""
        states = self.p.getJointStates(self.body, self.arm, physicsClientId=self.cid)
        return np.array([s[0] for s in states])

    def finger(self) -> float:
        if self.drive is None:
            return FINGER_OPEN
        return float(self.p.getJointState(self.body, self.drive, physicsClientId=self.cid)[0])

    def tcp_pose(self) -> FloatArray:
        """``(4, 4)`` ``T_world_tcp`` in the physics client."""
        state = self.p.getLinkState(
            self.body, self.tcp, computeForwardKinematics=True, physicsClientId=self.cid
        )
        return pose_to_matrix(state[4], state[5])

    # -- motors --------------------------------------------------------------------------------------

    def hold(self, q: npt.ArrayLike) -> None:
        """Position targets ``q`` (6,) for the arm's motors."""
        self.p.setJointMotorControlArray(
            self.body,
            self.arm,
            self.p.POSITION_CONTROL,
            targetPositions=[float(v) for v in np.asarray(q)],
            forces=[150.0, 150.0, 150.0, 28.0, 28.0, 28.0],
            positionGains=[0.3] * 6,
            physicsClientId=self.cid,
        )

    def set_gripper(self, finger: float, force: float = 60.0) -> None:
        """Drive ``finger_joint`` towards ``finger`` (0 open .. 0.8 closed) with at most ``force``
        (nothing to drive on the suction tool)."""
        if self.drive is None:
            return
        self.p.setJointMotorControl2(
            self.body,
            self.drive,
            self.p.POSITION_CONTROL,
            targetPosition=float(finger),
            force=force,
            maxVelocity=1.5,
            physicsClientId=self.cid,
        )

    def contacts_with(self, body: int) -> list[int]:
        """Gripper links of this robot touching ``body``."""
        points = self.p.getContactPoints(self.body, body, physicsClientId=self.cid)
        return sorted({c[3] for c in points if c[3] in self.gripper_links})
