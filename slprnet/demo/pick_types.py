"""What a pick is about: its parameters, what the picker knows of a part, the plan, the outcome.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4); joint
vectors ``(6,)`` in :data:`slprnet.demo.robot_model.ARM_JOINTS` order.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import ToolPose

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
        max_targets: targets tried per pick before giving up (above the parts of a bin: all are tried).
        max_grasps: grasp candidates tried per target.
        max_failures_per_part: failed grasps (by the tool's own sensor) after which a part is not tried
            again.
        planning_timeout_s: time limit of one RRTConnect query.
        joint_speed_rad_s: speed of the fastest joint along a path.
        transfer_speed_rad_s: the same while a part is held (slower: less inertia on the grip).
        joint_accel_rad_s2: acceleration of the fastest joint at the start and end of a motion.
        transfer_accel_rad_s2: the same while a part is held; with the arm's reach under a metre it keeps
            the tool's acceleration under ``suction_design_acceleration_m_s2``.
        close_force: torque limit of the finger motor (sets the grip force).
        suction_press_m: how far past the surface the suction cup's lip is driven (compresses the
            bellows: a pose a millimetre or two off still seals).
        suction_design_acceleration_m_s2: the transfer's acceleration a suction grasp must hold the part
            through, besides its weight (:func:`~slprnet.demo.suction_grasps.suction_candidates`).
        suction_min_hold_margin: the least margin of that hold.
        min_seen_points: observed points of the target that must lie under the cup (the site is on a
            face the camera sees, not one the estimate supposes).
        suction_site_tolerance_m: a suction site must seal with the lip this far off it in any direction
            (the estimated pose's error: a site that seals only where it is exactly fails on a real pose).
            2 mm is of the order of the service's translation error on the small parts; the gear's face
            between its bore and its teeth has no such site for the 16 mm cup, so gears go to the 10 mm cup
            or the fingers.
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
    max_targets: int = 12
    max_grasps: int = 24
    max_failures_per_part: int = 2
    planning_timeout_s: float = 2.0
    joint_speed_rad_s: float = 1.2
    close_force: float = 200.0
    transfer_speed_rad_s: float = 0.8
    joint_accel_rad_s2: float = 6.0
    transfer_accel_rad_s2: float = 2.5
    suction_press_m: float = 0.002
    suction_design_acceleration_m_s2: float = 3.0
    suction_min_hold_margin: float = 0.2
    min_seen_points: int = 6
    suction_site_tolerance_m: float = 0.002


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
    grasp: ToolPose
    opening_m: float
    q_grasp: FloatArray
    to_pregrasp: FloatArray
    approach: FloatArray
    lift: FloatArray
    transfer: FloatArray
    planning_time_s: float
    grasps_tried: int
    targets_tried: int
    # The held part's acceleration limit as a fraction of ``transfer_accel_rad_s2`` (a heavy part held off
    # its centre by a suction cup is moved slower).
    motion_scale: float = 1.0


@dataclasses.dataclass
class ExecutionResult:
    """What happened in the simulation.

    Attributes:
        on_target: the tool took hold of the target body: both finger pads touched it when the fingers
            stalled, or the cup sealed on it (None when the caller gave no body to check).
        finger_stall: finger joint position when the fingers stopped (open for the suction tool).
        lifted: the target body rose with the tool (None without a body).
        sim_time_s: simulated seconds of the pick.
        grip: the tool's account: the fingers' stall, or the seal (why not, the tilt, the load's least
            margin, whether and when the part tore off).
    """

    on_target: bool | None
    finger_stall: float
    lifted: bool | None
    sim_time_s: float
    grip: dict[str, Any] = dataclasses.field(default_factory=dict)
