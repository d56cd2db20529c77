"""The bin-picking episode: capture -> pose service (through the SDK) -> target and grasp -> motion -> verify.

Conventions: metres, degrees in reports; poses from the service are ``T_camera_object`` and become
``T_world_object = T_world_camera @ T_camera_object``; pose errors compare an estimate with the
simulation truth *of the part it was matched to* (the nearest same-class part by Brégier distance), the
rotation error being the smallest geodesic angle over the part's symmetries (for a revolution, the angle
between the axes).

A pick succeeds when the simulation shows a part that was in the bin lying in the tote afterwards. The
report (``report.json``) holds ``picks`` (picks attempted: the robot moved), ``successes``,
``success_rate``, ``picks_detail`` (one entry per pick) and why the episode stopped.

Two pose sources (:mod:`slprnet.demo.perception`): ``ServicePoses`` (the demo: depth frame in,
detections out, nothing else) and ``SimulatedPoses`` (the simulation's own poses, for testing the robot
stack alone; reports say so in ``mode``). The pictures are the camera view with the estimated poses
drawn per pick, a strip of snapshots of the whole episode and the same as a GIF.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.draw import camera_view, save_gif, save_png, strip
from slprnet.demo.perception import Perception
from slprnet.demo.pick_types import PickerConfig
from slprnet.demo.picking import Picker
from slprnet.demo.world import PALETTE, BinPickingCell, Capture, Part
from slprnet.geometry.pose_distance import pose_distance
from slprnet.geometry.symmetry import rotation_error_deg

__all__ = [
    "DemoConfig",
    "demo_scene_config",
    "pose_errors",
    "rotation_error_deg",
    "run_episode",
]

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """One episode.

    Attributes:
        picks: most picks to attempt.
        seed: seeds the bin, the sensor noise and the planner.
        objects: part classes dropped into the bin (default: every class of the pose source).
        n_parts: ``(min, max)`` parts dropped.
        min_score: detections below this score are not picked (still avoided). In two demo benchmarks
            of v0.2 with a threshold of 0.3 and 0.5 (53 picks of mixed bins), the poses of the targets
            picked were correct for 0 of 6 below 0.5, 3 of 5 in [0.5, 0.6) and 40 of 42 from 0.6 up.
        max_stuck: stirs of the pile allowed in a row when no pick is feasible (then the episode stops).
        snapshots: render snapshots for the strip and the GIF.
        gui: show pybullet's GUI.
    """

    picks: int = 10
    seed: int = 0
    objects: tuple[str, ...] | None = None
    n_parts: tuple[int, int] = (8, 10)
    min_score: float = 0.6
    max_stuck: int = 2
    snapshots: bool = True
    gui: bool = False

    def __post_init__(self) -> None:
        if self.picks < 1:
            raise ValueError(f"picks must be at least 1, got {self.picks}")
        lo, hi = self.n_parts
        if not 1 <= lo <= hi:
            raise ValueError(f"n_parts must be 1 <= min <= max, got {self.n_parts}")


def demo_scene_config(objects: Sequence[Any]) -> Any:
    """The scene generator's ``hard`` preset (bin, camera, sensor noise) for these objects.

    The bin and the camera are those of the preset's training scenes (a 30 cm deep bin sized by
    :func:`slprnet.scenes.generator.hard_bin` for 45 parts, the camera 0.5 m above the rim), so the
    service sees frames like the ones it was trained on; only the number of parts differs.
    """
    from slprnet.scenes.generator import apply_preset, hard_bin

    return apply_preset("hard", objects, {"bin": hard_bin(objects)})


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


def _match(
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


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def run_episode(
    poses: Callable[[Capture, str], Perception],
    out_dir: str | Path,
    config: DemoConfig,
    catalog: Any = None,
    picker_config: PickerConfig | None = None,
    on_pick: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run one episode and write its report and pictures into ``out_dir``.

    Args:
        poses: the pose source (:class:`~slprnet.demo.perception.ServicePoses` or
            :class:`~slprnet.demo.perception.SimulatedPoses`).
        out_dir: output directory (created).
        config: the episode.
        catalog: the object catalog (default: shipped + user objects).
        picker_config: grasp and motion parameters.
        on_pick: called with each pick's entry of ``picks_detail`` as soon as it is known.

    Returns:
        The report written to ``out_dir/report.json``.

    Raises:
        ValueError: objects unknown to the catalog or to the pose source.
    """
    from slprnet.objects.catalog import load_catalog
    from slprnet.scenes.scene_object import load_scene_objects

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    catalog = catalog or load_catalog()
    known = list(getattr(poses, "class_names", []))
    names = list(config.objects or known)
    if not names:
        raise ValueError("no object classes to drop: give objects, or a pose source with classes")
    unknown = [n for n in names if known and n not in known]
    if unknown:
        raise ValueError(f"the pose source does not detect {', '.join(unknown)}; it knows {', '.join(known)}")
    objects = load_scene_objects(names, catalog)
    specs = {n: catalog.get(n) for n in names}
    scene_config = demo_scene_config(objects)
    rng = np.random.default_rng(config.seed)
    started = time.perf_counter()
    cell = BinPickingCell(objects, scene_config, gui=config.gui)
    try:
        picker = Picker(cell, specs, picker_config, seed=config.seed)
        n_parts = int(rng.integers(config.n_parts[0], config.n_parts[1] + 1))
        cell.fill(n_parts, rng)
        frames: list[npt.NDArray[np.uint8]] = []
        labels: list[str] = []

        def snap(label: str) -> None:
            if config.snapshots:
                frames.append(cell.snapshot(320, 240))
                labels.append(label)

        snap("start")
        details: list[dict[str, Any]] = []
        attempts: list[dict[str, Any]] = []
        stuck, stop_reason = 0, f"pick limit ({config.picks}) reached"
        n_parts_in_bin = len(cell.parts_in_bin())
        while len(details) < config.picks:
            in_bin = cell.parts_in_bin()
            if not in_bin:
                stop_reason = "bin empty"
                break
            capture = cell.capture(rng)
            index = len(details) + 1
            seen = poses(capture, f"pick-{index:02d}")
            candidates = [p for p in seen.parts if p.name in specs and p.score >= config.min_score]
            # Low-score detections are not collision bodies: most are misplaced poses of parts detected better
            # elsewhere (or of nothing), and as bodies they blocked every grasp near them (measured: 2 picks
            # in 5 seeds). The fingers' sweep is still checked against the observed cloud itself.
            plan, log = picker.plan(candidates, capture.points_world()) if candidates else (None, [])
            if plan is not None and plan.target.score < config.min_score:
                plan = None  # low-score parts are obstacles only
            target_det = (
                None
                if plan is None
                else next((k for k, d in enumerate(seen.detections) if d["id"] == plan.target.ref), None)
            )
            _draw_camera(
                out / "camera" / f"frame_{len(attempts) + 1:02d}.png", capture, seen, specs, names, target_det
            )
            if plan is None:
                entry = {
                    "frame": len(attempts) + 1,
                    "picked": False,
                    "detections": len(seen.detections),
                    "targets": log,
                }
                attempts.append(entry)
                stuck += 1
                if stuck > config.max_stuck:
                    stop_reason = (
                        f"no feasible pick in {stuck} captures in a row ({len(in_bin)} parts left): "
                        + (
                            "; ".join(f"{t['class_name']}: {t['reason']}" for t in log[:3])
                            or "nothing detected"
                        )
                    )
                    break
                # Nothing can be grasped as the parts lie: stir the pile and look again.
                entry["stir"] = picker.stir(capture.points_world(), rng)
                snap(f"stir {stuck}")
                continue
            stuck = 0
            attempts.append(
                {
                    "frame": len(attempts) + 1,
                    "picked": True,
                    "detections": len(seen.detections),
                    "targets": log,
                }
            )
            matched = _match(
                plan.target.name,
                invert(capture.T_world_camera) @ plan.target.T_world_object,
                capture.truth,
                specs,
            )
            errors = (
                None
                if matched is None
                else pose_errors(
                    specs[plan.target.name],
                    invert(capture.T_world_camera) @ plan.target.T_world_object,
                    matched[1],
                )
            )
            before = {p.body for p in cell.parts_in_tote()}

            def stage(name: str, i: int = index) -> None:
                snap(f"{i}: {name}")

            result = picker.execute(plan, None if matched is None else matched[0].body, on_stage=stage)
            delivered = [p for p in cell.parts_in_tote() if p.body not in before]
            entry = {
                "pick": index,
                "target": {
                    "class_name": plan.target.name,
                    "detection_id": plan.target.ref,
                    "score": round(float(plan.target.score), 4),
                    "visibility": round(float(plan.target.visibility), 4),
                    "position_world_m": [round(float(v), 4) for v in plan.target.T_world_object[:3, 3]],
                },
                "matched_part": None
                if matched is None
                else {"body": matched[0].body, "class_name": matched[0].name},
                "pose_error": errors,
                "grasp": {
                    "hint": plan.grasp.hint,
                    "tilt_deg": round(float(np.degrees(np.arccos(np.clip(plan.grasp.top_down, -1, 1)))), 1),
                    "width_mm": round(plan.grasp.width_m * 1000.0, 1),
                    "opening_mm": round(plan.opening_m * 1000.0, 1),
                },
                "planning_time_s": round(plan.planning_time_s, 3),
                "targets_tried": plan.targets_tried,
                "perception_latency_ms": round(seen.latency_ms, 1),
                # With ServicePoses(stream=True): detections carried over from the last capture.
                "detections_tracked": sum(bool(d.get("tracked")) for d in seen.detections),
                "detections": len(seen.detections),
                "target_tracked": None
                if target_det is None
                else bool(seen.detections[target_det].get("tracked")),
                "server_time_ms": None if seen.server_ms is None else round(seen.server_ms, 1),
                "fingers_closed_on_part": result.closed_on_part,
                "part_lifted": result.lifted,
                "delivered": [{"body": p.body, "class_name": p.name} for p in delivered],
                "picked_target": matched is not None and any(p.body == matched[0].body for p in delivered),
                "success": bool(delivered),
                "sim_time_s": round(result.sim_time_s, 2),
            }
            details.append(entry)
            if on_pick is not None:
                on_pick(entry)
        successes = sum(1 for d in details if d["success"])
        errors_ok = [d["pose_error"] for d in details if d["pose_error"] is not None]
        report: dict[str, Any] = {
            "mode": getattr(poses, "mode", "custom"),
            "picks": len(details),
            "successes": successes,
            "success_rate": round(successes / len(details), 4) if details else 0.0,
            "picks_detail": details,
            "stop_reason": stop_reason,
            "seed": config.seed,
            "objects": names,
            "parts_dropped": n_parts,
            "parts_in_bin_at_start": n_parts_in_bin,
            "parts_left_in_bin": len(cell.parts_in_bin()),
            "parts_in_tote": len(cell.parts_in_tote()),
            "captures": attempts,
            "median_translation_error_mm": _median([e["translation_mm"] for e in errors_ok]),
            "median_rotation_error_deg": _median([e["rotation_deg"] for e in errors_ok]),
            "cell": cell.describe(),
            "wall_time_s": round(time.perf_counter() - started, 1),
        }
        if frames:
            save_png(strip(frames, labels), out / "episode_strip.png")
            save_gif(frames, out / "episode.gif")
        first = out / "camera" / "frame_01.png"
        if first.is_file():
            (out / "camera_view.png").write_bytes(first.read_bytes())
        _write_json(out / "report.json", report)
        return report
    finally:
        cell.close()
        end_episode = getattr(poses, "end_episode", None)
        if end_episode is not None:
            end_episode()


def invert(T: FloatArray) -> FloatArray:
    from slprnet.geometry.transforms import invert_transform

    return invert_transform(T)


def _median(values: Sequence[float]) -> float | None:
    return None if not values else round(float(np.median(values)), 2)


def _draw_camera(
    path: Path,
    capture: Capture,
    seen: Perception,
    specs: dict[str, Any],
    names: Sequence[str],
    highlight: int | None,
) -> None:
    dets: list[dict[str, Any]] = []
    ring = None
    for k, d in enumerate(seen.detections):
        spec = specs.get(d["class_name"])
        if spec is None:
            continue
        if k == highlight:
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
