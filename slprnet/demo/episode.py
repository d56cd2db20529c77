"""The bin-picking episode: capture -> pose service (through the SDK) -> target and grasp -> motion -> verify,
until the bin is empty or what is left cannot be taken.

Conventions: metres, degrees in reports; poses from the service are ``T_camera_object`` and become
``T_world_object = T_world_camera @ T_camera_object``; pose errors and matches against the simulation
truth: :mod:`slprnet.demo.episode_report`.

Recovery, as a cell does it, when no part offers a feasible grasp: the planner has already tried every
target and its grasps; the cell then captures again (another frame, other detections), then disturbs
the pile (:meth:`~slprnet.demo.picking.Picker.stir`), and gives up after ``max_stuck`` such rounds,
saying per part left why it was not taken.

A pick succeeds when the simulation shows a part that was in the bin lying in the tote afterwards. The
report (``report.json``) holds ``picks`` (picks attempted: the robot moved), ``successes``,
``success_rate``, ``clearance`` (parts delivered over parts at the start), ``parts_left`` (each with its
reason), ``picks_detail`` (one entry per pick, its time split into perception, planning and motion),
``captures`` (every frame and the recovery step it led to) and why the episode stopped.

Two pose sources (:mod:`slprnet.demo.perception`): ``ServicePoses`` (the demo: depth frame in,
detections out, nothing else) and ``SimulatedPoses`` (the simulation's own poses, for testing the robot
stack alone; reports say so in ``mode``). The pictures are the camera view with the estimated poses
drawn per pick, a strip of snapshots of the whole episode and the same as a GIF.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.draw import save_gif, save_png, strip
from slprnet.demo.episode_report import (
    draw_camera,
    match_truth,
    median,
    parts_left,
    pick_entry,
    pose_errors,
    rotation_error_deg,
    time_per_pick,
    write_json,
)
from slprnet.demo.perception import Perception
from slprnet.demo.pick_types import ObservedPart, PickerConfig, PickPlan
from slprnet.demo.picking import Picker
from slprnet.demo.robot_model import TOOL_CHANGE_S, TOOL_SETS
from slprnet.demo.world import BinPickingCell, Capture
from slprnet.geometry.transforms import invert_transform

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
        min_score: detections below this score are not picked (still avoided): the service's score is
            its calibrated probability that the pose is right, so a wrong pose rarely wastes an attempt.
        max_stuck: recovery rounds (capture again, then stir the pile) allowed in a row when no pick is
            feasible; then the episode stops.
        tool: the robot's tool, ``"suction"`` (the 16 mm cup), ``"suction10"`` (a 10 mm cup) or
            ``"2f85"``, or ``"changer"``: a quick changer with a rack of all three, the 16 mm cup mounted
            first (:data:`~slprnet.demo.robot_model.TOOL_SETS`). Each pick is planned with the tools
            in the rack's order (its order of preference) until one has a feasible pick; a pick after a
            change books :data:`~slprnet.demo.robot_model.TOOL_CHANGE_S` of motion for it.
        snapshots: render snapshots for the strip and the GIF.
        gui: show pybullet's GUI.
    """

    picks: int = 10
    seed: int = 0
    objects: tuple[str, ...] | None = None
    n_parts: tuple[int, int] = (8, 10)
    min_score: float = 0.6
    max_stuck: int = 2
    tool: str = "changer"
    snapshots: bool = True
    gui: bool = False

    def __post_init__(self) -> None:
        if self.picks < 1:
            raise ValueError(f"picks must be at least 1, got {self.picks}")
        lo, hi = self.n_parts
        if not 1 <= lo <= hi:
            raise ValueError(f"n_parts must be 1 <= min <= max, got {self.n_parts}")
        if self.tool not in TOOL_SETS:
            raise ValueError(f"unknown tool {self.tool!r}; expected one of {', '.join(TOOL_SETS)}")


def demo_scene_config(objects: Sequence[Any]) -> Any:
    """The scene generator's ``hard`` preset (bin, camera, sensor noise) for these objects.

    The bin and the camera are those of the preset's training scenes (a 30 cm deep bin sized by
    :func:`slprnet.scenes.presets.hard_bin` for 45 parts, the camera 0.5 m above the rim), so the
    service sees frames like the ones it was trained on; only the number of parts differs.
    """
    from slprnet.scenes.presets import apply_preset, hard_bin

    return apply_preset("hard", objects, {"bin": hard_bin(objects)})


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
    cell = BinPickingCell(objects, scene_config, gui=config.gui, tool=config.tool)
    try:
        # One planner and executor per tool, each made with its arm mounted; the first tool's last, so
        # that it is mounted at its home when the episode starts.
        pickers: dict[str, Picker] = {}
        for tool in reversed(list(cell.robots)):
            cell.mount(tool)
            pickers[tool] = Picker(cell, specs, picker_config, seed=config.seed)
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
        failed, stop_reason = 0, f"pick limit ({config.picks}) reached"
        last: tuple[Capture | None, Perception | None, list[dict[str, Any]]] = (None, None, [])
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
            # in 5 seeds). The tool's sweep is still checked against the observed cloud itself.
            plan, log, changed = _plan_with_tools(cell, pickers, candidates, capture.points_world())
            picker = pickers[cell.tool]
            last = (capture, seen, log)
            frame = len(attempts) + 1
            draw_camera(
                out / "camera" / f"frame_{frame:02d}.png",
                capture,
                seen,
                specs,
                names,
                None if plan is None else plan.target.ref,
            )
            entry: dict[str, Any] = {
                "frame": frame,
                "picked": plan is not None,
                "detections": len(seen.detections),
                "perception_latency_ms": round(seen.latency_ms, 1),
                "targets": log,
            }
            attempts.append(entry)
            if plan is None:
                failed += 1
                if failed > 2 * config.max_stuck:
                    stop_reason = f"no feasible pick in {failed} captures in a row ({len(in_bin)} parts left)"
                    break
                # Recovery: another look first (sensor noise and the search differ between frames), then
                # a push through the pile; the next round looks again.
                if failed % 2 == 1:
                    entry["recovery"] = "capture again"
                else:
                    entry["recovery"] = "stir the pile"
                    entry["stir"] = picker.stir(capture.points_world(), rng, candidates)
                    snap(f"stir {failed // 2}")
                continue
            failed = 0
            matched = match_truth(
                plan.target.name,
                invert_transform(capture.T_world_camera) @ plan.target.T_world_object,
                capture.truth,
                specs,
            )
            before = {p.body for p in cell.parts_in_tote()}

            def stage(name: str, i: int = index) -> None:
                snap(f"{i}: {name}")

            t_motion = time.perf_counter()
            result = picker.execute(plan, None if matched is None else matched[0].body, on_stage=stage)
            motion_wall = time.perf_counter() - t_motion
            delivered = [p for p in cell.parts_in_tote() if p.body not in before]
            pick = pick_entry(index, plan, seen, capture, specs, matched, result, delivered, motion_wall)
            pick["tool"] = cell.tool
            if changed:
                pick["tool_change_s"] = TOOL_CHANGE_S
                pick["sim_time_s"] = round(pick["sim_time_s"] + TOOL_CHANGE_S, 2)
            details.append(pick)
            if on_pick is not None:
                on_pick(pick)
        successes = sum(1 for d in details if d["success"])
        errors_ok = [d["pose_error"] for d in details if d["pose_error"] is not None]
        left_parts = cell.parts_in_bin()
        in_tote = {part.body for part in cell.parts_in_tote()}
        # Only what a pick put in the tote counts: a part a stir flings or a tool drags there by
        # accident is reported, not credited.
        picked = {part["body"] for d in details for part in d["delivered"]} & in_tote
        report: dict[str, Any] = {
            "mode": getattr(poses, "mode", "custom"),
            "tool": config.tool,
            "tool_changes": sum(1 for d in details if "tool_change_s" in d),
            "picks_per_tool": {t: sum(1 for d in details if d["tool"] == t) for t in cell.robots},
            "picks": len(details),
            "successes": successes,
            "success_rate": round(successes / len(details), 4) if details else 0.0,
            "clearance": round(len(picked) / n_parts_in_bin, 4) if n_parts_in_bin else 0.0,
            "picks_detail": details,
            "stop_reason": stop_reason,
            "seed": config.seed,
            "objects": names,
            "parts_dropped": n_parts,
            "parts_in_bin_at_start": n_parts_in_bin,
            "parts_left_in_bin": len(left_parts),
            "parts_delivered": len(picked),
            "parts_in_tote": len(in_tote),
            "parts_in_tote_unpicked": len(in_tote - picked),
            "parts_left": parts_left(left_parts, *last, specs, config.min_score, stop_reason),
            "captures": attempts,
            "recoveries": {
                "captures_again": sum(a.get("recovery") == "capture again" for a in attempts),
                "stirs": sum(a.get("recovery") == "stir the pile" for a in attempts),
            },
            "time_per_pick_s": time_per_pick(details),
            "median_translation_error_mm": median([e["translation_mm"] for e in errors_ok]),
            "median_rotation_error_deg": median([e["rotation_deg"] for e in errors_ok]),
            "cell": cell.describe(),
            "wall_time_s": round(time.perf_counter() - started, 1),
        }
        if frames:
            save_png(strip(frames, labels), out / "episode_strip.png")
            save_gif(frames, out / "episode.gif")
        first = out / "camera" / "frame_01.png"
        if first.is_file():
            (out / "camera_view.png").write_bytes(first.read_bytes())
        write_json(out / "report.json", report)
        return report
    finally:
        cell.close()
        end_episode = getattr(poses, "end_episode", None)
        if end_episode is not None:
            end_episode()


def _plan_with_tools(
    cell: BinPickingCell,
    pickers: dict[str, Picker],
    candidates: Sequence[ObservedPart],
    cloud: FloatArray,
) -> tuple[PickPlan | None, list[dict[str, Any]], bool]:
    """A pick with the first tool of the cell's rack that has one (a tool taken from the rack starts at
    its home): ``(plan or None, the targets' log, whether the mounted tool changed)``.

    The rack's order is the order of preference: the suction cup succeeds more often per attempt than
    the fingers, which is worth a change. A target's reason in the log names every tool tried on it
    when there are several; with no plan the tool mounted before stays mounted.
    """
    if not candidates:
        return None, [], False
    mounted, q_mounted = cell.tool, cell.robot.q()
    logs: dict[str, list[dict[str, Any]]] = {}
    for tool in cell.robots:
        if tool != cell.tool:
            cell.mount(tool, q_mounted if tool == mounted else pickers[tool].home_q)
        plan, logs[tool] = pickers[tool].plan(candidates, cloud)
        if plan is not None:
            return plan, logs[tool], tool != mounted
    cell.mount(mounted, q_mounted)
    if len(logs) == 1:
        return None, logs[mounted], False
    merged: dict[Any, dict[str, Any]] = {}
    for tool, entries in logs.items():
        for entry in entries:
            if entry["target"] in merged:
                kept = merged[entry["target"]]
                kept["reason"] = f"{kept['reason']}; {tool}: {entry['reason']}"
                kept["grasps_tried"] += entry["grasps_tried"]
            else:
                merged[entry["target"]] = {**entry, "reason": f"{tool}: {entry['reason']}"}
    return None, list(merged.values()), False
