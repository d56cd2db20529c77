"""Which suction cup takes which part: ``benchmarks/demo/cup_sizes.py``.

For each cup of ``--cups`` (lip radius / bellows stroke, millimetres; default the demo's cups,
:data:`slprnet.demo.robot_model.CUPS`) and each shipped class, the share of
the class's resting poses in a dataset's bins (instances occluded at most ``--max-occlusion``) in which
the part offers at least one sealing site that faces up and holds it through a transfer
(:func:`slprnet.demo.suction_grasps.suction_candidates` with the demo planner's defaults). This is the
cup's reach over the bins' own poses, before reachability and collisions: a class far below 100 % for
every cup needs another tool.

Output: ``OUT/cup_sizes.json`` and ``OUT/cup_sizes.md`` (``--out``, default ``benchmarks/out/demo_cups``,
ignored by git).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def _cups(text: str) -> list[tuple[float, float]]:
    out = []
    for item in text.split(","):
        radius, _, stroke = item.strip().partition("/")
        try:
            out.append((float(radius) / 1000.0, float(stroke) / 1000.0))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected RADIUS/STROKE in mm, got {item!r}") from None
    return out


def resting_poses(data: Path, max_occlusion: float) -> dict[str, list[np.ndarray]]:
    """``(4, 4)`` ``T_world_object`` of every instance occluded at most ``max_occlusion``, by class."""
    manifest = json.loads((data / "manifest.json").read_text())
    ids: dict[str, int] = manifest["class_names"]
    names = {i: n for n, i in ids.items()}
    poses: dict[str, list[np.ndarray]] = {n: [] for n in ids}
    for path in sorted((data / "scenes").glob("*.npz")):
        with np.load(path) as z:
            instances = zip(z["inst_class"], z["inst_R"], z["inst_t"], z["inst_occlusion"], strict=True)
            for c, R, t, occ in instances:
                if occ <= max_occlusion:
                    T = np.eye(4)
                    T[:3, :3], T[:3, 3] = R, t
                    poses[names[int(c)]].append(T)
    return poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("data/test_mixed"), help="a dataset's folder")
    parser.add_argument(
        "--cups", type=_cups, default=None, help="RADIUS/STROKE mm, comma-separated (default: the demo's)"
    )
    parser.add_argument("--max-occlusion", type=float, default=0.3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/demo_cups"))
    args = parser.parse_args(argv)
    if not (args.data / "manifest.json").is_file():
        parser.error(f"--data: no manifest.json in {args.data}")

    from slprnet.demo.pick_types import PickerConfig
    from slprnet.demo.robot_model import CUPS
    from slprnet.demo.suction import SuctionCup
    from slprnet.demo.suction_grasps import suction_candidates, suction_sites
    from slprnet.objects.catalog import load_catalog
    from slprnet.scenes.physics import PhysicsConfig
    from slprnet.scenes.scene_object import SceneObject

    if args.cups is None:
        args.cups = [(cup.radius_m, cup.compliance_m) for cup in CUPS.values()]
    catalog, planner = load_catalog(include_user=False), PickerConfig()
    density = PhysicsConfig().density_kg_m3
    poses = resting_poses(args.data, args.max_occlusion)
    rows: list[dict[str, Any]] = []
    for name, Ts in poses.items():
        spec = catalog.get(name)
        mesh = spec.load_mesh()
        # The planner's nominal mass of the class (slprnet.demo.suction_planning.SuctionPlanner).
        mass = max(density * SceneObject.from_spec(spec).hull_volume_m3, 1e-3)
        for radius, stroke in args.cups:
            cup = SuctionCup(radius_m=radius, compliance_m=stroke)
            sites = suction_sites(
                mesh.vertices, mesh.faces, spec.symmetry, cup, tolerance_m=planner.suction_site_tolerance_m
            )
            takes = sum(
                bool(
                    suction_candidates(
                        sites,
                        T,
                        cup,
                        mass,
                        planner.min_top_down,
                        planner.suction_design_acceleration_m_s2,
                        planner.suction_min_hold_margin,
                    )
                )
                for T in Ts
            )
            row = {
                "class_name": name,
                "cup_diameter_mm": round(2000 * radius, 1),
                "stroke_mm": round(1000 * stroke, 1),
                "force_n": round(cup.force_n, 2),
                "mass_g": round(1000 * mass, 1),
                "sites": len(sites),
                "poses": len(Ts),
                "poses_with_a_holding_site": takes,
                "fraction": round(takes / len(Ts), 4) if Ts else None,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cup_sizes.json").write_text(json.dumps({"data": str(args.data), "rows": rows}, indent=1))
    cups = [(round(2000 * r, 1), round(1000 * s, 1)) for r, s in args.cups]
    lines = ["| class | " + " | ".join(f"{d:g} mm cup, {s:g} mm stroke" for d, s in cups) + " |"]
    lines.append("|---" * (len(cups) + 1) + "|")
    for name in poses:
        cells = [
            f"{100 * r['fraction']:.0f} %" if r["fraction"] is not None else "-"
            for r in rows
            if r["class_name"] == name
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    (args.out / "cup_sizes.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
