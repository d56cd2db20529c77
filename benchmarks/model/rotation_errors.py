"""Per-class rotation error of a checkpoint's network (no pose search, no ICP) against random rotations.

    python benchmarks/model/rotation_errors.py CKPT [--data data/val_mixed] [--scenes 10] [--sampler NAME]
        [--roi model|bin|none]

Over the sampled points of the first ``--scenes`` bins (each point labelled by the input point it was
sampled from), the median rotation error of the predicted rotation under the class's symmetry
(``slprnet.network.symmetry.rotation_error``: the axis angle for revolution objects), next to that of a
uniformly random rotation per point: the chance level, which differs per class with its symmetry. The
validation metric of ``slprnet train`` pools every class into one median, which hides a class that is
learned among classes that are not. Clouds are cropped as the checkpoint's training clouds were
(``--roi model``), to the dataset's bin cavity (``bin``) or not at all (``none``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from slprnet.network.checkpoint import load_checkpoint
from slprnet.network.losses import gather_targets
from slprnet.network.symmetry import rotation_error
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset
from slprnet.training.data import ClassInfo, SampleBatcher, ShardSource


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--data", type=Path, default=Path("data/val_mixed"))
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--sampler", default=None, help="feed the pose network from another sampler")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--roi", choices=("model", "bin", "none"), default="model")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)  # the random sampler draws from torch: without a seed each run sees other points
    ckpt = load_checkpoint(args.checkpoint)
    dataset = load_dataset(args.data)
    classes = ClassInfo.from_manifest(dataset.manifest)
    table = classes.table()
    model = ckpt.build_model(sampler=args.sampler)
    source = ShardSource(dataset, list(range(min(args.scenes, len(dataset)))))
    roi = None
    if args.roi == "bin":
        roi = dataset_bin_roi(dataset.manifest)
    elif args.roi == "model" and ckpt.input_roi is not None:
        roi = np.asarray(ckpt.input_roi).reshape(2, 3)
    net, chance, cls, vis, centre = [], [], [], [], []
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for batch in SampleBatcher(source, ckpt.model_config.num_points, 4, 1, roi=roi).eval_batches():
            out = model(batch["points"])
            tgt = gather_targets(
                {k: batch[k] for k in ("class_id", "visibility", "R", "t")}, out["sample_index"]
            )
            c = tgt["class_id"].reshape(-1)
            obj = c > 0
            R_gt = tgt["R"].reshape(-1, 3, 3)[obj].float()
            R_rand = torch.from_numpy(Rotation.random(int(obj.sum()), random_state=rng).as_matrix()).float()
            net.append(rotation_error(out["rotation"].reshape(-1, 3, 3)[obj], R_gt, c[obj], table))
            chance.append(rotation_error(R_rand, R_gt, c[obj], table))
            cls.append(c[obj])
            vis.append(tgt["visibility"].reshape(-1)[obj])
            centre.append((out["center"].reshape(-1, 3)[obj] - tgt["t"].reshape(-1, 3)[obj]).norm(dim=-1))
    e_net, e_rand = (np.rad2deg(torch.cat(x).numpy()) for x in (net, chance))
    c_all, v_all, d_all = (torch.cat(x).numpy() for x in (cls, vis, centre))
    rows = {}
    for index, name in enumerate(classes.names, 1):
        m = c_all == index
        seen = m & (v_all > 0.5)
        rows[name] = {
            "points": int(m.sum()),
            "median_deg": float(np.median(e_net[m])) if m.any() else None,
            "median_deg_visible": float(np.median(e_net[seen])) if seen.any() else None,
            "chance_median_deg": float(np.median(e_rand[m])) if m.any() else None,
            "within_30_deg": float(np.mean(e_net[m] < 30)) if m.any() else None,
            "chance_within_30_deg": float(np.mean(e_rand[m] < 30)) if m.any() else None,
            "centre_median_mm": float(1000 * np.median(d_all[m])) if m.any() else None,
        }
    if args.json:
        print(
            json.dumps(
                {
                    "checkpoint": str(args.checkpoint),
                    "sampler": args.sampler,
                    "roi": args.roi,
                    "classes": rows,
                },
                indent=1,
            )
        )
        return
    head = ("points", "median", "vis>0.5", "chance", "<30°", "chance", "centre mm")
    print(f"{'class':12s} " + " ".join(f"{h:>9s}" for h in head))
    for name, r in rows.items():
        if r["points"]:
            visible = r["median_deg_visible"] if r["median_deg_visible"] is not None else float("nan")
            cells = (
                f"{r['points']:9d}",
                f"{r['median_deg']:9.1f}",
                f"{visible:9.1f}",
                f"{r['chance_median_deg']:9.1f}",
                f"{r['within_30_deg']:9.2f}",
                f"{r['chance_within_30_deg']:9.2f}",
                f"{r['centre_median_mm']:9.1f}",
            )
            print(f"{name:12s} " + " ".join(cells))


if __name__ == "__main__":
    main()
