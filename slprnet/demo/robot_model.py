"""The UR5e arm with its tool (a Robotiq 2F-85 gripper or a suction cup): URDF, names, limits, loading.

A cell with a tool changer loads the arm once per tool (:data:`TOOL_SETS`).

Conventions: metres, radians, seconds; world frame of the bin (:mod:`slprnet.scenes.container`: origin at
the centre of the bin floor's top face, z up). Poses are 4x4 ``T_world_frame`` matrices; pybullet
quaternions are ``(x, y, z, w)`` as everywhere in the project.

The tool frame ``tcp`` sits between the two finger pads (the suction tool's at its cup's lip): its z
axis is the approach direction (out of the tool, towards the part), its x axis the direction in which
the fingers close. A grasp is the pose the ``tcp`` must reach.

Two pybullet clients load this model (``../shared/ENVIRONMENT.md``): the *physics* client runs the
simulation (:class:`slprnet.demo.robot.Robot`), the *kinematics* client
(:class:`slprnet.demo.kinematics.Kinematics`) answers inverse kinematics and collision queries.

pybullet has no mimic joints: the gripper's ``finger_joint`` is driven and the other five joints of the
linkage follow it (:data:`MIMIC_JOINTS`, the URDF's mimic multipliers).
"""

from __future__ import annotations

import dataclasses
import re
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.suction import SuctionCup

__all__ = [
    "ARM_JOINTS",
    "CUPS",
    "GRIPPER_MAX_OPENING_M",
    "HOME_Q",
    "TOOLS",
    "TOOL_CHANGE_S",
    "TOOL_SETS",
    "RobotModel",
    "compose_robot_urdf",
    "joint_indices",
    "link_indices",
    "load_robot",
    "matrix_to_pose",
    "pose_to_matrix",
]

FloatArray = npt.NDArray[np.float64]

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
GRIPPER_PREFIX = "gripper_"
DRIVE_JOINT = GRIPPER_PREFIX + "finger_joint"
# (joint, multiplier): the URDF's <mimic> tags of the 2F-85 linkage, all following finger_joint.
MIMIC_JOINTS = (
    (GRIPPER_PREFIX + "left_inner_knuckle_joint", 1.0),
    (GRIPPER_PREFIX + "left_inner_finger_joint", -1.0),
    (GRIPPER_PREFIX + "right_outer_knuckle_joint", 1.0),
    (GRIPPER_PREFIX + "right_inner_knuckle_joint", 1.0),
    (GRIPPER_PREFIX + "right_inner_finger_joint", -1.0),
)
PAD_LINKS = (GRIPPER_PREFIX + "left_inner_finger_pad", GRIPPER_PREFIX + "right_inner_finger_pad")
TCP_LINK = "tcp"
# The suction tool's bellows cup: soft, it gives way to parts (it still collides with the cell).
CUP_LINK = GRIPPER_PREFIX + "cup"
EXTENSION_LINK = "tool_extension"
# The suction tools' cups by tool name: the 16 mm bellows cup, and a 10 mm cup for small flat faces that
# the 16 mm lip covers only with no room for a pose's error (the gear's face between its bore and teeth).
CUPS = {
    "suction": SuctionCup(),
    "suction10": SuctionCup(radius_m=0.005, compliance_m=0.002, cup_height_m=0.014, stem_radius_m=0.004),
}
# The tools the demo's robot carries (:func:`compose_robot_urdf`).
TOOLS = (*CUPS, "2f85")
# What a cell may be equipped with: one tool, or a quick changer with a rack of tools, the first
# mounted at the start (:meth:`slprnet.demo.world.BinPickingCell.mount`).
TOOL_SETS = {**{t: (t,) for t in TOOLS}, "changer": ("suction", "suction10", "2f85")}
# One change at the rack: the arm's trip there and back and the changer's swap (a pneumatic quick
# changer locks in about a second; the trips dominate).
TOOL_CHANGE_S = 6.0
# Depth of the tcp below the gripper's base: the centre of the finger pads when closed on a part.
TCP_DEPTH_M = 0.14
FINGER_OPEN = 0.0
FINGER_CLOSED = 0.8
# Stroke of the 2F-85: 85 mm between the pads when open.
GRIPPER_MAX_OPENING_M = 0.085
# Arm configuration out of the camera's view, wrist pointing down.
HOME_Q = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])
# Planning limits: the UR5e's joints turn +-2 pi, but +-pi (elbow +-3, lift below the shoulder only)
# keeps IK and the planner away from wound-up, cable-twisting configurations.
ARM_LOWER = np.array([-np.pi, -np.pi, -3.0, -2 * np.pi, -2 * np.pi, -2 * np.pi])
ARM_UPPER = np.array([np.pi, 0.0, 3.0, 2 * np.pi, 2 * np.pi, 2 * np.pi])


def pose_to_matrix(position: Sequence[float], quaternion_xyzw: Sequence[float]) -> FloatArray:
    """``(4, 4)`` transform from a pybullet position ``(3,)`` and quaternion ``(x, y, z, w)``."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, dtype=np.float64)).as_matrix()
    T[:3, 3] = position
    return T


def matrix_to_pose(T: npt.ArrayLike) -> tuple[list[float], list[float]]:
    """pybullet ``(position, quaternion xyzw)`` lists of a ``(4, 4)`` transform."""
    from scipy.spatial.transform import Rotation

    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"transform must have shape (4, 4), got {M.shape}")
    return M[:3, 3].tolist(), Rotation.from_matrix(M[:3, :3]).as_quat().tolist()


# -- the URDF --------------------------------------------------------------------------------------------


def _airo_dir() -> Path:
    try:
        import airo_models
    except ImportError as exc:  # the sim extra is optional
        raise RuntimeError(
            "the UR5 demo needs the robot models of airo-models: pip install 'slprnet[sim]'"
        ) from exc
    return Path(airo_models.__file__).resolve().parent


# Drake's URDF extensions (unprefixed 'drake:' attributes and collision filter groups) are not XML
# namespaces ElementTree can bind; pybullet ignores them anyway.
_DRAKE_ATTR = re.compile(r'\s+drake:[A-Za-z_]+="[^"]*"')
_DRAKE_ELEMENT = re.compile(r"<drake:(\w+)[^>]*?(/>|>.*?</drake:\1>)", re.S)


def _read_urdf(path: Path) -> ET.Element:
    text = path.read_text(encoding="utf-8")
    text = _DRAKE_ELEMENT.sub("", _DRAKE_ATTR.sub("", text))
    root = ET.fromstring(text)
    for mesh in root.iter("mesh"):
        mesh.set("filename", str((path.parent / mesh.get("filename", "")).resolve()))
    return root


def _small_inertial(link: ET.Element, mass: float = 0.01) -> None:
    # pybullet gives a link without <inertial> a mass of 1 kg: on the finger pads that is a 2 kg load
    # hanging on the gripper's fingers.
    if link.find("inertial") is None:
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "mass", value=f"{mass}")
        ET.SubElement(inertial, "inertia", ixx="1e-6", iyy="1e-6", izz="1e-6", ixy="0", ixz="0", iyz="0")


def compose_robot_urdf(
    out_path: str | Path,
    extension_m: float | None = None,
    extension_radius_m: float = 0.032,
    tool: str = "2f85",
    cup: SuctionCup | None = None,
) -> Path:
    """Write one URDF with the UR5e, a tool extension, the tool and a ``tcp`` frame.

    Tool links and joints get the prefix ``gripper_`` (the arm and the 2F-85 both name a link
    ``base_link``); mesh paths become absolute so the file works from any directory. The extension is a
    plain cylinder between the tool flange and the tool: with it the wrist stays above the rim of a 30 cm
    deep bin while the tool reaches its floor (without it the wrist and forearm hit the walls).

    Args:
        out_path: where to write the URDF.
        extension_m: length of the tool extension (0 = tool on the flange; default 0.15 m for the 2F-85,
            none for the suction tool, whose long stem reaches the bin's floor by itself).
        extension_radius_m: its radius.
        tool: ``"2f85"`` (the Robotiq 2F-85 of airo-models) or a suction tool of :data:`CUPS` (a vacuum
            generator, stem and bellows cup built from cylinders: :class:`~slprnet.demo.suction.SuctionCup`).
        cup: the suction cup's geometry (default: the tool's in :data:`CUPS`).

    Returns:
        ``out_path``.
    """
    if tool not in TOOLS:
        raise ValueError(f"unknown tool {tool!r}; expected one of {', '.join(TOOLS)}")
    if extension_m is None:
        extension_m = 0.0 if tool in CUPS else 0.15
    if extension_m < 0:
        raise ValueError(f"extension_m must be >= 0, got {extension_m}")
    airo = _airo_dir()
    arm = _read_urdf(airo / "arms" / "ur5e" / "ur5e.urdf")
    robot = ET.Element("robot", name=f"ur5e_{tool}")
    for element in arm:
        if element.tag in ("link", "joint"):
            robot.append(element)
    ext = ET.SubElement(robot, "link", name=EXTENSION_LINK)
    if extension_m > 0:
        _cylinder(ext, extension_radius_m, extension_m, extension_m / 2, "0.6 0.6 0.65 1")
    _small_inertial(ext, mass=0.3)
    _fixed_joint(robot, "tool0-extension", "tool0", EXTENSION_LINK, 0.0)
    if tool in CUPS:
        _suction_tool(robot, cup or CUPS[tool], extension_m)
    else:
        _robotiq_2f85(robot, airo, extension_m)
    for link in robot.iter("link"):
        _small_inertial(link)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(robot).write(out, encoding="utf-8", xml_declaration=True)
    return out


def _cylinder(link: ET.Element, radius: float, length: float, z: float, rgba: str) -> None:
    for tag in ("visual", "collision"):
        node = ET.SubElement(link, tag)
        ET.SubElement(node, "origin", xyz=f"0 0 {z}", rpy="0 0 0")
        geometry = ET.SubElement(node, "geometry")
        ET.SubElement(geometry, "cylinder", radius=f"{radius}", length=f"{length}")
        if tag == "visual":
            material = ET.SubElement(node, "material", name=f"{link.get('name')}-material")
            ET.SubElement(material, "color", rgba=rgba)


def _suction_tool(robot: ET.Element, cup: SuctionCup, extension_m: float) -> None:
    """The vacuum generator's body, the stem and the cup along the tool's z axis, the tcp at the lip."""
    parent, offset = EXTENSION_LINK, extension_m
    for name, radius, length, rgba in (
        ("base_link", cup.body_radius_m, cup.body_length_m, "0.2 0.2 0.22 1"),
        ("stem", cup.stem_radius_m, cup.stem_length_m, "0.7 0.7 0.72 1"),
        ("cup", cup.radius_m, cup.cup_height_m, "0.15 0.3 0.8 1"),
    ):
        link = ET.SubElement(robot, "link", name=GRIPPER_PREFIX + name)
        _cylinder(link, radius, length, length / 2, rgba)
        _fixed_joint(robot, f"{GRIPPER_PREFIX}{name}-mount", parent, GRIPPER_PREFIX + name, offset)
        parent, offset = GRIPPER_PREFIX + name, length
    ET.SubElement(robot, "link", name=TCP_LINK)
    _fixed_joint(robot, "gripper-tcp", parent, TCP_LINK, offset)


def _robotiq_2f85(robot: ET.Element, airo: Path, extension_m: float) -> None:
    gripper = _read_urdf(airo / "grippers" / "robotiq_2f_85" / "urdf" / "robotiq_2f_85.urdf")
    for element in gripper:
        if element.tag == "link":
            element.set("name", GRIPPER_PREFIX + element.get("name", ""))
            robot.append(element)
        elif element.tag == "joint":
            element.set("name", GRIPPER_PREFIX + element.get("name", ""))
            for tag in ("parent", "child"):
                node = element.find(tag)
                assert node is not None
                node.set("link", GRIPPER_PREFIX + node.get("link", ""))
            mimic = element.find("mimic")
            if mimic is not None:
                element.remove(mimic)
            robot.append(element)
    # In the tool frame the 2F-85 closes along x and points along z: the tcp frame's convention.
    _fixed_joint(robot, "extension-gripper", EXTENSION_LINK, GRIPPER_PREFIX + "base_link", extension_m)
    ET.SubElement(robot, "link", name=TCP_LINK)
    _fixed_joint(robot, "gripper-tcp", GRIPPER_PREFIX + "base_link", TCP_LINK, TCP_DEPTH_M)


def _fixed_joint(robot: ET.Element, name: str, parent: str, child: str, z: float) -> None:
    joint = ET.SubElement(robot, "joint", name=name, type="fixed")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=f"0 0 {z}", rpy="0 0 0")


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """Where the robot stands and which URDF describes it."""

    urdf_path: Path
    base_position: tuple[float, float, float] = (-0.45, 0.0, 0.3)
    base_yaw: float = 0.0
    tool: str = "2f85"
    cup: SuctionCup = dataclasses.field(default_factory=SuctionCup)

    @classmethod
    def build(
        cls,
        directory: str | Path | None = None,
        tool: str = "2f85",
        cup: SuctionCup | None = None,
        **kwargs: Any,
    ) -> RobotModel:
        """Compose the URDF with ``tool`` (:data:`TOOLS`) into ``directory`` (a temporary one by default)."""
        root = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="slprnet-robot-"))
        cup = cup or CUPS.get(tool, SuctionCup())
        urdf = compose_robot_urdf(root / f"ur5e_{tool}.urdf", tool=tool, cup=cup)
        return cls(urdf, tool=tool, cup=cup, **kwargs)


# -- loading into a client -----------------------------------------------------------------------------


def joint_indices(p: Any, body: int, cid: int) -> dict[str, int]:
    """Joint index by joint name of ``body`` in client ``cid``."""
    return {
        p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
        for j in range(p.getNumJoints(body, physicsClientId=cid))
    }


def link_indices(p: Any, body: int, cid: int) -> dict[str, int]:
    """Link index by link name of ``body`` in client ``cid``."""
    return {
        p.getJointInfo(body, j, physicsClientId=cid)[12].decode(): j
        for j in range(p.getNumJoints(body, physicsClientId=cid))
    }


def load_robot(p: Any, model: RobotModel, cid: int, flags: int = 0) -> int:
    """Load ``model`` into client ``cid`` on a fixed base; returns its body id."""
    quat = p.getQuaternionFromEuler([0.0, 0.0, model.base_yaw])
    return int(
        p.loadURDF(
            str(model.urdf_path),
            basePosition=list(model.base_position),
            baseOrientation=quat,
            useFixedBase=True,
            flags=flags,
            physicsClientId=cid,
        )
    )
