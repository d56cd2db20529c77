"""What an episode's report says: pose errors against the simulation, each pick, each part left, pictures.

Conventions: metres in, millimetres and degrees in reports; poses from the service are ``T_camera_object``;
pose errors compare an estimate with the simulation truth *of the part it was matched to* (the nearest
same-class part by Brégier distance, within one diameter), the rotation error being the smallest geodesic
angle over the part's symmetries (for a revolution, the angle between the axes). The truth is used here,
to score and explain, never by the picker.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.draw import camera_view, save_png
from slprnet.demo.perception import Perception
from slprnet.demo.pick_types import ExecutionResult, PickPlan
from slprnet.demo.world import PALETTE, Capture, Part
from slprnet.geometry.pose_distance import pose_distance
from slprnet.geometry.symmetry import rotation_error_deg
from slprnet.geometry.transforms import invert_transform

__all__ = [
    "draw_camera",
    "match_truth",
    "median",
    "parts_left",
    "pick_entry",
    "pose_errors",
    "rotation_error_deg",
    "time_per_pick",
    "write_json",
]

FloatArray = npt.NDArray[np.float64]


def pose_errors(spec: Any, T_est: npt.ArrayLike, T_true: npt.ArrayLike) -> dict[str, Any]:
    """Translation (mm), symmetry-aware rotation (deg) and Brégier distance (mm, and over the diameter)
    between two poses ``(4, 4)`` of one part; ``correct`` is the Siléane criterion (< 0.1 diameter)."""
    A, B = np.asarray(T_est, dtype=np.float64), np.asarray(T_true, dtype=np.float64)
    dist = pose_distance(A[:3, :3], A[:3, 3], B[:3, :3], B[:3, 3], spec.Lambda, spec.symmetry)
    return {
        "translation_mm": round(float(np.linalg.norm(A[:3, 3] - B[:3, 3])) * 1000.0, 2),
        "rotation_deg": round(rotation_error_deg(A[:3, :3], B[:3, :3], spec.symmetry), 2),
        "pose_distance_mm": round(dist * 1000.0, 2),
        "distance_over_diameter": round(dist / float(spec.diameter_m), 4),
        "correct": bool(dist < 0.1 * float(spec.diameter_m)),
    }


def match_truth(
    name: str, T_cam: FloatArray, truth: Sequence[tuple[Part, FloatArray]], specs: dict[str, Any]
) -> tuple[Part, FloatArray] | None:
    """The same-class simulated part nearest to an estimate (Brégier distance), within one diameter."""
    spec = specs[name]
    best, best_d = None, float("inf")
    for part, T_true in truth:
        if part.name != name:
            continue
        d = pose_distance(
            T_cam[:3, :3], T_cam[:3, 3], T_true[:3, :3], T_true[:3, 3], spec.Lambda, spec.symmetry
        )
        if d < best_d:
            best, best_d = (part, T_true), d
    if best is None or best_d > float(spec.diameter_m):
        return None
    return best


def pick_entry(
    index: int,
    plan: PickPlan,
    seen: Perception,
    capture: Capture,
    specs: dict[str, Any],
    matched: tuple[Part, FloatArray] | None,
    result: ExecutionResult,
    delivered: Sequence[Part],
    motion_wall_s: float,
) -> dict[str, Any]:
    """One pick's entry of ``picks_detail``."""
    T_cam = invert_transform(capture.T_world_camera) @ plan.target.T_world_object
    target_det = next((k for k, d in enumerate(seen.detections) if d["id"] == plan.target.ref), None)
    grasp = plan.grasp.describe()
    if plan.opening_m:
        grasp["opening_mm"] = round(plan.opening_m * 1000.0, 1)
    return {
        "pick": index,
        "target": {
            "class_name": plan.target.name,
            "detection_id": plan.target.ref,
            "score": round(float(plan.target.score), 4),
            "visibility": round(float(plan.target.visibility), 4),
            "position_world_m": [round(float(v), 4) for v in plan.target.T_world_object[:3, 3]],
        },
        "matched_part": None if matched is None else {"body": matched[0].body, "class_name": matched[0].name},
        "pose_error": None if matched is None else pose_errors(specs[plan.target.name], T_cam, matched[1]),
        "grasp": grasp,
        "planning_time_s": round(plan.planning_time_s, 3),
        "targets_tried": plan.targets_tried,
        "perception_latency_ms": round(seen.latency_ms, 1),
        # With ServicePoses(stream=True): detections carried over from the last capture.
        "detections_tracked": sum(bool(d.get("tracked")) for d in seen.detections),
        "detections": len(seen.detections),
        "target_tracked": None if target_det is None else bool(seen.detections[target_det].get("tracked")),
        "server_time_ms": None if seen.server_ms is None else round(seen.server_ms, 1),
        "gripped_target": result.on_target,
        "grip": result.grip,
        "part_lifted": result.lifted,
        "delivered": [{"body": p.body, "class_name": p.name} for p in delivered],
        "picked_target": matched is not None and any(p.body == matched[0].body for p in delivered),
        "success": bool(delivered),
        "sim_time_s": round(result.sim_time_s, 2),
        "motion_wall_s": round(motion_wall_s, 2),
    }


def parts_left(
    left: Sequence[Part],
    capture: Capture | None,
    seen: Perception | None,
    log: Sequence[dict[str, Any]],
    specs: dict[str, Any],
    min_score: float,
    why_stopped: str,
) -> list[dict[str, Any]]:
    """Why each part still in the bin was not taken, from the last capture and the planner's log."""
    out = []
    truth = {} if capture is None else {part.body: T for part, T in capture.truth}
    reasons = {entry["target"]: entry["reason"] for entry in log}
    for part in left:
        item: dict[str, Any] = {"body": part.body, "class_name": part.name}
        if part.body not in truth or seen is None:
            item["reason"] = f"not in the last frame ({why_stopped})"
            out.append(item)
            continue
        det = None
        for d in seen.detections:
            if d["class_name"] != part.name:
                continue
            hit = match_truth(part.name, d["T_camera_object"], [(part, truth[part.body])], specs)
            if hit is not None and (det is None or d["score"] > det["score"]):
                det = d
        if det is None:
            item["reason"] = "not detected"
        elif det["score"] < min_score:
            item["reason"] = f"detected at score {det['score']:.2f}, below the {min_score:.2f} picked"
        else:
            item["score"] = round(float(det["score"]), 3)
            item["reason"] = reasons.get(det["id"]) or (
                "pickable when the episode stopped" if det["id"] not in reasons else "planned"
            )
        out.append(item)
    return out


def time_per_pick(details: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Median seconds per pick of ``picks_detail`` entries: perception, planning, motion (simulated and
    wall)."""
    return {
        "perception": median([d["perception_latency_ms"] / 1000.0 for d in details]),
        "planning": median([d["planning_time_s"] for d in details]),
        "motion_simulated": median([d["sim_time_s"] for d in details]),
        "motion_wall": median([d["motion_wall_s"] for d in details]),
    }


def median(values: Sequence[float]) -> float | None:
    return None if not values else round(float(np.median(values)), 3)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON atomically (a reader never sees half a report)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def draw_camera(
    path: Path,
    capture: Capture,
    seen: Perception,
    specs: dict[str, Any],
    names: Sequence[str],
    highlight_ref: Any = None,
) -> None:
    """The depth frame with every detection drawn, the one with id ``highlight_ref`` ringed."""
    dets: list[dict[str, Any]] = []
    ring = None
    for d in seen.detections:
        spec = specs.get(d["class_name"])
        if spec is None:
            continue
        if highlight_ref is not None and d["id"] == highlight_ref:
            ring = len(dets)
        color = PALETTE[names.index(d["class_name"]) % len(PALETTE)]
        dets.append(
            {
                "T": d["T_camera_object"],
                "points": spec.sample_surface(300, seed=0),
                "label": f"{d['class_name']} {d['score']:.2f}",
                "color": tuple(int(255 * c) for c in color),
                "axis_m": 0.4 * float(spec.diameter_m),
            }
        )
    save_png(camera_view(capture.depth, capture.depth_scale, capture.intrinsics, dets, ring), path)
