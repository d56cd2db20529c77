"""What a pick is about: its parameters, what the picker knows of a part, the plan, the outcome.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4); joint
vectors ``(6,)`` in :data:`slprnet.demo.robot_model.ARM_JOINTS` order.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import GraspCandidate

__all__ = ["REST_Q", "ExecutionResult", "ObservedPart", "PickPlan", "PickerConfig"]

FloatArray = npt.NDArray[np.float64]

# Top-down, elbow up, wrist over the tool: the configuration IK's null space is pulled towards.
REST_Q = np.array([-0.3, -1.0, 2.0, -2.57, -1.571, 0.0])


@dataclasses.dataclass(frozen=True)
class PickerConfig:
    """Parameters of grasp choice, planning and execution.

    Attributes:
        approach_m: pre-grasp distance back along the approach.
        lift_z_m: tcp height (world) the part is lifted to before the transfer.
        opening_margin_m: the fingers open this much wider than the part, when the stroke allows (6 mm
            a side: poses are within 1-2 mm; ``benchmarks/demo/run_demo_benchmark.py --robot-stack-only
            --objects bunny,candlestick,gear,brick,bracket --min-picks 1000 --max-seeds 8 [--picker
            '{"opening_margin_m": 0.022}']``: 21 of 23 picks with 22 mm, 28 of 29 with 12 mm, the
            narrower fingers fitting between more neighbours).
        min_margin_m: the least extra opening a grasp needs (wider parts are not grasped that way).
        min_top_down: cosine of the largest approach tilt from vertical.
        shallower_steps_m: tcp shifts back along the approach tried when the fingers would hit
            something (grasp higher on the part).
        clearance_points: observed points tolerated in the fingers' way (sensor noise, dropouts).
        min_contact_points: model surface samples (of 1500) that must lie between the pads.
        target_exclusion_m: cloud points this close to the target's model belong to the target.
        max_targets: targets tried per pick before giving up.
        max_grasps: grasp candidates tried per target.
        planning_timeout_s: time limit of one RRTConnect query.
        joint_speed_rad_s: speed of the fastest joint along a path.
        transfer_speed_rad_s: the same while a part is held (slower: less inertia on the grip).
        close_force: torque limit of the finger motor (sets the grip force).
    """

    approach_m: float = 0.08
    lift_z_m: float = 0.45
    opening_margin_m: float = 0.012
    min_margin_m: float = 0.01
    min_top_down: float = 0.5
    shallower_steps_m: tuple[float, ...] = (0.0, 0.005, 0.01, 0.015, 0.02)
    clearance_points: int = 4
    min_contact_points: int = 15
    target_exclusion_m: float = 0.008
    max_targets: int = 6
    max_grasps: int = 24
    planning_timeout_s: float = 2.0
    joint_speed_rad_s: float = 1.2
    close_force: float = 200.0
    transfer_speed_rad_s: float = 0.8


@dataclasses.dataclass
class ObservedPart:
    """What the picker knows about a part.

    Attributes:
        name: catalog class name.
        T_world_object: ``(4, 4)`` pose (estimated by the service in the demo).
        score, visibility: the estimator's confidence and visibility (1 when not estimated).
        ref: the caller's reference (a detection id, a body id).
    """

    name: str
    T_world_object: FloatArray
    score: float = 1.0
    visibility: float = 1.0
    ref: Any = None


@dataclasses.dataclass
class PickPlan:
    """Everything a pick needs, planned before the robot moves."""

    target: ObservedPart
    grasp: GraspCandidate
    opening_m: float
    q_grasp: FloatArray
    to_pregrasp: FloatArray
    approach: FloatArray
    lift: FloatArray
    transfer: FloatArray
    planning_time_s: float
    grasps_tried: int
    targets_tried: int


@dataclasses.dataclass
class ExecutionResult:
    """What happened in the simulation.

    Attributes:
        closed_on_part: both finger pads touched the target body when the fingers stalled (None when the
            caller gave no body to check).
        finger_stall: finger joint position when the fingers stopped.
        lifted: the target body rose with the gripper (None without a body).
        sim_time_s: simulated seconds of the pick.
    """

    closed_on_part: bool | None
    finger_stall: float
    lifted: bool | None
    sim_time_s: float
