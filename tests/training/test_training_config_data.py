"""Training config files and hashes; samples and batches built from scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slprnet.training.config import TrainConfig, load_config, shipped_config_names
from slprnet.training.data import ClassInfo, ListSource, SampleBatcher, make_sample


def test_shipped_configs_load_and_round_trip() -> None:
    assert {"smoke", "default"} <= set(shipped_config_names())
    for name in ("smoke", "default"):
        cfg = load_config(name)
        assert cfg.name == name
        again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg and again.hash() == cfg.hash()
    smoke = load_config("smoke")
    assert smoke.model.num_points == 2048 and smoke.model.num_samples == 256
    assert smoke.loss.gamma == 1.0 and smoke.loss.eta == 1.0 and smoke.loss.sigma == 0.5
    assert smoke.loss.alpha == 5.0 and smoke.loss.beta == 1.0 and smoke.loss.phi == 0.3


def test_hash_ignores_spelling_but_not_values(tmp_path: Path) -> None:
    # A file that spells out only some keys hashes like the complete config it stands for.
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"name": "x", "train": {"steps": 10}}))
    full = tmp_path / "full.json"
    d = TrainConfig(name="x").with_overrides(steps=10).to_dict()
    full.write_text(json.dumps(dict(reversed(list(d.items())))))
    assert load_config(short).hash() == load_config(full).hash()
    assert load_config(short).with_overrides(seed=3).hash() != load_config(short).hash()
    renamed = TrainConfig.from_dict({**d, "name": "y", "notes": "same run, other words"})
    assert renamed.hash() == load_config(short).hash()
    assert len(load_config(short).hash()) == 16


def test_config_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="neither a file nor a shipped config"):
        load_config("no-such-config")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_config(bad)
    bad.write_text(json.dumps({"optim": {"learning_rate": 1}}))
    with pytest.raises(ValueError, match=r"optim.*unknown keys \['learning_rate'\]"):
        load_config(bad)
    bad.write_text(json.dumps({"train": {"batch_size": 1}}))
    with pytest.raises(ValueError, match="batch_size must be >= 2"):
        load_config(bad)
    bad.write_text(json.dumps({"model": {"sampler": "curvature"}}))
    with pytest.raises(ValueError, match="sampler must be one of"):
        load_config(bad)


def _scene(seed: int = 0, m: int = 500) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    inst = rng.integers(-1, 3, m).astype(np.int32)
    angles = rng.uniform(-np.pi, np.pi, 3)
    R = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])])
    R = R @ np.array(
        [[np.cos(angles[0]), -np.sin(angles[0]), 0], [np.sin(angles[0]), np.cos(angles[0]), 0], [0, 0, 1]]
    )
    return {
        "points": rng.uniform(-0.3, 0.3, (m, 3)).astype(np.float32) + np.float32([0, 0, 1]),
        "class_id": np.where(inst >= 0, inst % 2 + 1, 0).astype(np.int16),
        "instance_id": inst,
        "visibility": np.where(inst >= 0, 0.5, 0.0).astype(np.float32),
        "inst_R": R,
        "inst_t": rng.uniform(-0.2, 0.2, (3, 3)) + np.array([0, 0, 1.0]),
    }


def test_make_sample_labels_follow_the_instance() -> None:
    scene = _scene()
    s = make_sample(scene, 200, np.random.default_rng(1))
    assert s["points"].shape == (200, 3) and s["points"].dtype == np.float32
    assert s["class_id"].dtype == np.int64 and s["R"].shape == (200, 3, 3) and s["t"].shape == (200, 3)
    # Recover each sampled point's source row to check its labels.
    rows = {tuple(p): i for i, p in enumerate(scene["points"].tolist())}
    for p, c, R, t in zip(s["points"].tolist(), s["class_id"], s["R"], s["t"], strict=True):
        i = rows[tuple(p)]
        inst = scene["instance_id"][i]
        assert c == scene["class_id"][i]
        if inst < 0:
            np.testing.assert_array_equal(R, np.eye(3))
            np.testing.assert_array_equal(t, 0)
        else:
            np.testing.assert_allclose(R, scene["inst_R"][inst], atol=1e-6)
            np.testing.assert_allclose(t, scene["inst_t"][inst], atol=1e-6)
    # Without replacement when the scene has enough points.
    assert len({tuple(p) for p in s["points"].tolist()}) == 200


def test_optical_axis_rotation_keeps_object_coordinates() -> None:
    scene = _scene(2)
    plain = make_sample(scene, 300, np.random.default_rng(5))
    rot = make_sample(scene, 300, np.random.default_rng(5), rotate_optical_axis=True)
    fg = plain["class_id"] > 0
    # Same subsample; the object-frame coordinates R^T (p - t) do not change.
    obj_plain = np.einsum("nji,nj->ni", plain["R"][fg], plain["points"][fg] - plain["t"][fg])
    obj_rot = np.einsum("nji,nj->ni", rot["R"][fg], rot["points"][fg] - rot["t"][fg])
    np.testing.assert_allclose(obj_rot, obj_plain, atol=1e-5)
    assert not np.allclose(rot["points"], plain["points"])
    np.testing.assert_allclose(rot["points"][:, 2], plain["points"][:, 2], atol=1e-6)


def test_batcher_is_deterministic_and_full() -> None:
    src = ListSource([_scene(i, 300) for i in range(5)])
    b = SampleBatcher(src, 128, 2, seed=3)
    assert b.batches_per_epoch() == 3
    first = b.batch(1, 2)
    assert first["points"].shape == (2, 128, 3)
    again = SampleBatcher(src, 128, 2, seed=3).batch(1, 2)
    for k in first:
        assert np.array_equal(first[k].numpy(), again[k].numpy())
    assert not np.array_equal(b.batch(2, 2)["points"].numpy(), first["points"].numpy())
    sizes = [x["points"].shape[0] for x in b.eval_batches()]
    assert sizes == [2, 2, 1]
    order = b.epoch_order(0)
    assert len(order) == 6 and set(order.tolist()) == set(range(5))


def test_class_info_from_manifest() -> None:
    manifest = {
        "objects": [
            {
                "name": "gear",
                "class_index": 2,
                "symmetry": "dihedral:z:12",
                "Lambda": [2e-4, 2e-4, 3e-5],
                "diameter_m": 0.06,
            },
            {
                "name": "pin",
                "class_index": 1,
                "symmetry": {"spec": "revolution:z:flip"},
                "Lambda": [1e-5, 1e-5, 1e-3],
                "diameter_m": 0.12,
            },
        ]
    }
    info = ClassInfo.from_manifest(manifest)
    assert info.names == ("pin", "gear")
    table = info.table()
    assert table.revolution.tolist() == [False, True, False]
    assert table.flip.tolist() == [False, True, False]
    assert table.group.shape == (3, 24, 3, 3)
    assert ClassInfo.from_dict(info.to_dict()) == info
    with pytest.raises(ValueError, match=r"class indices must be 1\.\.C"):
        ClassInfo.from_manifest({"objects": [{**manifest["objects"][0], "class_index": 3}]})
    with pytest.raises(ValueError, match="malformed"):
        ClassInfo.from_manifest({"objects": [{"name": "x", "class_index": 1}]})


def test_roi_crops_before_subsampling() -> None:
    scene = _scene(3, m=2000)
    box = np.array([[-0.1, -0.1, 0.8], [0.2, 0.3, 1.1]])
    inside = np.all((scene["points"] >= box[0]) & (scene["points"] <= box[1]), axis=1)
    s = make_sample(scene, 150, np.random.default_rng(0), roi=box)
    assert np.all((s["points"] >= box[0] - 1e-6) & (s["points"] <= box[1] + 1e-6))
    # Labels still follow their points, and only the cropped cloud was drawn from (without replacement).
    rows = {tuple(p): i for i, p in enumerate(scene["points"].tolist())}
    picked = [rows[tuple(p)] for p in s["points"].tolist()]
    assert all(inside[i] for i in picked) and len(set(picked)) == 150
    np.testing.assert_array_equal(s["class_id"], scene["class_id"][picked])
    with pytest.raises(ValueError, match=r"no point of the scene lies in the roi"):
        make_sample(scene, 10, np.random.default_rng(0), roi=np.array([[5, 5, 5], [6, 6, 6]]))


def test_data_roi_config() -> None:
    # No crop: the key stays out of the dict, so the hashes of configs from before crops hold.
    assert "roi" not in TrainConfig().to_dict()["data"]
    assert TrainConfig.from_dict({"data": {"roi": None}}).hash() == TrainConfig().hash()
    binned = TrainConfig.from_dict({"data": {"roi": "bin"}})
    with pytest.raises(ValueError, match=r"'bin' must be resolved"):
        binned.data.roi_box()
    boxed = TrainConfig.from_dict({"data": {"roi": [-0.1, -0.1, 0.2, 0.1, 0.1, 0.8]}})
    assert boxed.data.roi_box().tolist() == [[-0.1, -0.1, 0.2], [0.1, 0.1, 0.8]]
    assert TrainConfig.from_dict(json.loads(json.dumps(boxed.to_dict()))) == boxed
    assert len({TrainConfig().hash(), binned.hash(), boxed.hash()}) == 3
    with pytest.raises(ValueError, match=r"data.roi must be null, 'bin' or six numbers"):
        TrainConfig.from_dict({"data": {"roi": "floor"}})
    with pytest.raises(ValueError, match=r"data.roi: roi must have shape"):
        TrainConfig.from_dict({"data": {"roi": [1, 2, 3]}})
