"""``slprnet export`` end to end: the written graph, its metadata, card, parity, batch and Triton layout."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import re
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from export_helpers import Exported

from model_export.metadata import model_info_from_checkpoint
from slprnet.cli.main import main
from slprnet.network.checkpoint import load_checkpoint
from slprnet.network.runner import TorchRunner
from slprnet.pipeline.onnx_runner import OnnxRunner
from slprnet.scenes.shard import load_dataset

OUTPUTS = ["sample_index", "class_logits", "center", "rotation", "visibility"]


def _run(args: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(args)
    return rc, buf.getvalue()


def test_export_writes_one_graph_with_the_contract_interface(exported: Exported) -> None:
    model = onnx.load(str(exported.onnx))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["points"]
    assert [o.name for o in model.graph.output] == OUTPUTS
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and not dims[0].dim_value  # dynamic batch
    assert [dims[1].dim_value, dims[2].dim_value] == [2048, 3]
    ops = {n.op_type for n in model.graph.node}
    # Sampler, matching and PointNet++ are inside the graph: FPS as Loop nodes, ball query by TopK.
    assert "Loop" in ops and "TopK" in ops and "Conv" in ops
    assert "ReduceMin" not in ops  # the leading-axis reduction of the matching was split
    summary = json.loads(exported.stdout)
    assert summary["parity"]["passed"] is True
    assert summary["sha256"] == hashlib.sha256(exported.onnx.read_bytes()).hexdigest()


@pytest.mark.parametrize("batch", [1, 3])
def test_onnxruntime_runs_dynamic_batch_and_matches_torch(exported: Exported, batch: int) -> None:
    ds = load_dataset(exported.scenes)
    clouds = [ds.read_arrays(i % len(ds), ("points",))["points"] for i in range(batch)]
    points = np.stack(clouds).astype(np.float32)
    points[-1] += np.float32(0.01)  # B=3: the items differ
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    out = dict(
        zip([o.name for o in session.get_outputs()], session.run(None, {"points": points}), strict=True)
    )
    k, c = 256, 2
    assert out["sample_index"].dtype == np.int64 and out["sample_index"].shape == (batch, k)
    assert out["class_logits"].shape == (batch, k, c + 1)
    assert out["center"].shape == (batch, k, 3)
    assert out["rotation"].shape == (batch, k, 3, 3)
    assert out["visibility"].shape == (batch, k)
    for row in out["sample_index"]:
        assert len(np.unique(row)) == k and row.min() >= 0 and row.max() < 2048
    ref = TorchRunner(exported.checkpoint)(points)
    # The matching's nearest-neighbour choices can tie in float32, and onnxruntime and torch may break a tie
    # differently on another CPU (seen once: 1 index of 768 at B=3): the parity check's agreement floor.
    # One other sample changes that item's PointNet++ neighbourhoods, so its outputs move by millimetres;
    # an item whose samples all agree must match to float32 rounding.
    agree = out["sample_index"] == ref["sample_index"]
    assert agree.mean() >= 0.99, agree.mean()
    same = agree.all(axis=1)
    np.testing.assert_allclose(out["center"][same], ref["center"][same], atol=1e-5)
    np.testing.assert_allclose(out["center"][~same], ref["center"][~same], atol=0.02)
    rot = out["rotation"].astype(np.float64)
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
    )


def test_metadata_round_trips_into_the_pipeline_runner(exported: Exported) -> None:
    runner = OnnxRunner(exported.onnx)
    ckpt = load_checkpoint(exported.checkpoint)
    assert runner.model_info() == model_info_from_checkpoint(ckpt, "smoke-test", "9.9.9")
    assert runner.input_shape == (None, 2048, 3)
    meta = runner.metadata
    np.testing.assert_allclose(json.loads(meta["Lambda"]), ckpt.Lambda, rtol=1e-12)
    np.testing.assert_allclose(json.loads(meta["diameters"]), ckpt.diameters, rtol=1e-12)
    assert json.loads(meta["sampler"])["kind"] == "learned"
    assert meta["rotation_parameterisation"].startswith("euler")
    assert meta["opset"] == "18" and meta["torch_version"] and meta["exported_at"].endswith("Z")
    assert json.loads(meta["input_shape"]) == ["batch", 2048, 3]


def test_model_card_describes_the_file(exported: Exported) -> None:
    card = json.loads(exported.card.read_text())
    data = exported.onnx.read_bytes()
    assert card["format"] == "slprnet-model-card"
    assert card["model"]["sha256"] == hashlib.sha256(data).hexdigest()
    assert card["model"]["size_bytes"] == len(data)
    assert card["model"]["file"] == exported.onnx.name
    assert [c["name"] for c in card["classes"]] == ["bunny", "gear"]
    report = json.loads(exported.eval_report.read_text())
    assert card["metrics"]["mean_ap"] == report["mean_ap"]
    assert card["metrics"]["objects"] == report["objects"]
    assert card["parity"]["passed"] is True and card["parity"]["clouds"] == 2
    assert card["data"]["parity_check"]["source"] == str(exported.scenes)
    assert card["data"]["train"]["scenes"] == 2 and card["data"]["train"]["seed"] is not None
    assert card["training"]["steps"] == 3 and card["training"]["config_name"] == "smoke"
    assert card["training"]["config_hash"] == load_checkpoint(exported.checkpoint).config_hash
    assert card["export"]["checkpoint_sha256"] == hashlib.sha256(exported.checkpoint.read_bytes()).hexdigest()
    assert "slprnet export" in card["export"]["command"]


def test_parity_found_instances_on_real_scenes(exported: Exported) -> None:
    parity = json.loads(exported.card.read_text())["parity"]
    assert parity["index_agreement"] >= 0.99
    assert sum(parity["instances_torch"]) > 0  # the comparison of instance lists was not vacuous
    assert parity["instances_torch"] == parity["instances_onnx"]
    assert all(v["rel"] <= 1e-4 for v in parity["outputs"].values())


def test_triton_repository_layout(exported: Exported) -> None:
    model_dir = exported.triton / "smoke-test"
    assert (model_dir / "1" / "model.onnx").read_bytes() == exported.onnx.read_bytes()
    config = (model_dir / "config.pbtxt").read_text()
    assert 'name: "smoke-test"' in config and 'backend: "onnxruntime"' in config
    assert re.search(r'name: "points"\s+data_type: TYPE_FP32\s+dims: \[ 2048, 3 \]', config)
    assert re.search(r'name: "sample_index"\s+data_type: TYPE_INT64\s+dims: \[ 256 \]', config)
    assert re.search(r'name: "rotation"\s+data_type: TYPE_FP32\s+dims: \[ 256, 3, 3 \]', config)
    assert "max_batch_size: 8" in config and "dynamic_batching" in config
    assert 'key: "n_points"' in config


def test_parity_only_command(exported: Exported) -> None:
    args = ["export", "--parity-only", "--checkpoint", str(exported.checkpoint), "--onnx", str(exported.onnx)]
    rc, out = _run([*args, "--data", str(exported.scenes), "--json"])
    assert rc == 0
    report = json.loads(out)
    assert report["passed"] is True and report["clouds"] == 2


def test_parity_only_detects_a_tampered_graph(exported: Exported, tmp_path: Path) -> None:
    model = onnx.load(str(exported.onnx))
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    weight = next(i for i in model.graph.initializer if i.name == conv.input[1])
    values = onnx.numpy_helper.to_array(weight).copy()
    values *= 1.05
    weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
    tampered = tmp_path / "tampered.onnx"
    onnx.save(model, str(tampered))
    args = ["export", "--parity-only", "--checkpoint", str(exported.checkpoint), "--onnx", str(tampered)]
    rc, out = _run([*args, "--json"])
    assert rc == 1
    report = json.loads(out)
    assert report["passed"] is False and report["failures"]


def test_export_failing_parity_leaves_no_file(exported: Exported, tmp_path: Path) -> None:
    parity = json.loads(exported.card.read_text())["parity"]
    # Torch and onnxruntime round differently, so a zero tolerance cannot pass; check that premise.
    assert max(v["max_abs"] for v in parity["outputs"].values()) > 0
    out = tmp_path / "strict.onnx"
    rc, text = _run(
        ["export", "--checkpoint", str(exported.checkpoint), "--out", str(out), "--rtol", "0", "--json"]
    )
    assert rc == 1
    assert json.loads(text)["passed"] is False
    assert list(tmp_path.iterdir()) == []  # no model, card, temporary file or directory


def test_existing_output_is_kept_without_overwrite(exported: Exported, tmp_path: Path) -> None:
    out = tmp_path / "model.onnx"
    out.write_bytes(b"previous")
    rc, _ = _run(["export", "--checkpoint", str(exported.checkpoint), "--out", str(out)])
    assert rc == 2
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_eval_of_the_exported_model_records_the_pose_settings(
    exported: Exported, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["eval", "--model", str(exported.onnx), "--data", str(exported.scenes), "--limit", "1"]
    base += ["--no-plots", "--threads", "1"]
    rc, _ = _run([*base, "--out", str(tmp_path / "r"), "--search-starts", "0", "--passes", "1"])
    assert rc == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    params = report["method_params"]
    assert isinstance(params.pop("points"), int)  # the exported model's K
    assert params == {
        "icp": True,
        "icp_method": "generalized",
        "search_starts": 0,
        "search_keep": 1,
        "search_refine_factors": [0.1, 0.05],
        "search_iterations": 100,
        "search_self_occlusion": True,
        "convergence_tolerance": 1e-5,
        "source_normals": False,
        "alternative_class_prob": 0.05,
        "alternative_refine_ratio": 0.5,
        "alternative_skip_fraction": 0.0,
        "passes": 1,
        "rotation_stage": False,  # the exported test model has no second stage beside it
        "hypotheses": 8,
        "hypothesis_min_ratio": 0.0,
        "fallback_score": 0.5,
        "fallback_visibility_ratio": 0.8,
        "known_classes": False,
        "sampler": "learned",
        "roi": None,  # the exported test model was not trained on crops
    }
    # The ONNX graph has its sampler fused in: asking for another one is a clear error, not a crash.
    assert main([*base, "--out", str(tmp_path / "bad"), "--sampler", "fps"]) != 0
    assert "has its sampler fused in" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "bad"), "--search-starts", "-1"]) != 0
    assert "--search-starts must be >= 0" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "bad"), "--passes", "0"]) != 0
    assert "--passes must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_known_classes_filter_each_scene_by_its_manifest(exported: Exported, tmp_path: Path) -> None:
    """``slprnet eval --known-classes``: each scene is estimated with its ground-truth classes as the
    request's class filter (the test model is biased towards its first class, so without the filter a
    bin that holds only the second class still gets detections of the first)."""
    import dataclasses

    from slprnet.evaluation.detectors import SlprnetDetector, load_estimator
    from slprnet.pipeline.config import IcpConfig, PostprocessConfig

    config = PostprocessConfig(passes=1, icp=IcpConfig(search_starts=0))
    estimator = load_estimator(exported.onnx, threads=1, config=config)
    names = list(estimator.model_info.class_names)
    scene = load_dataset(exported.scenes)[0]
    second_only = dataclasses.replace(scene, inst_class=np.full_like(scene.inst_class, 2))
    plain = SlprnetDetector(estimator, icp=False).detect(second_only, names)
    known = SlprnetDetector(estimator, icp=False, known_classes=True).detect(second_only, names)
    assert {d.class_name for d in plain} - {names[1]}, "the test model should detect its first class"
    assert {d.class_name for d in known} <= {names[1]}
    assert [d.t.tolist() for d in known] == [d.t.tolist() for d in plain if d.class_name == names[1]]
    # Through the command line: the report says so, and the baselines refuse the flag.
    base = ["eval", "--model", str(exported.onnx), "--data", str(exported.scenes), "--limit", "1"]
    base += ["--no-plots", "--threads", "1", "--search-starts", "0", "--passes", "1", "--known-classes"]
    rc, _ = _run([*base, "--out", str(tmp_path / "r")])
    assert rc == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["method_params"]["known_classes"] is True
    assert report["method"] == "slprnet (bin classes known)"
    assert main([*base, "--out", str(tmp_path / "bad"), "--method", "ppf"]) != 0
    assert not (tmp_path / "bad").exists()


def test_weights_out_holds_the_exported_weights_without_training_state(
    exported: Exported, tmp_path: Path
) -> None:
    weights = tmp_path / "shipped.pt"
    out = tmp_path / "model.onnx"
    args = ["export", "--checkpoint", str(exported.checkpoint), "--out", str(out), "--skip-parity"]
    rc, text = _run([*args, "--weights-out", str(weights), "--json"])
    assert rc == 0, text
    assert json.loads(text)["weights_out"] == str(weights)
    source, shipped = load_checkpoint(exported.checkpoint), load_checkpoint(weights)
    assert shipped.optimizer_state is None and shipped.scheduler_state is None and shipped.rng == {}
    assert shipped.model_config == source.model_config and shipped.config_hash == source.config_hash
    assert shipped.model_state.keys() == source.model_state.keys()
    for name, tensor in source.model_state.items():
        assert torch.equal(shipped.model_state[name], tensor), name
    # --overwrite replaces the file; without it the export refuses before writing anything.
    rc, _ = _run([*args, "--weights-out", str(weights), "--overwrite"])
    assert rc == 0
    other = tmp_path / "again"
    other.mkdir()
    rc, _ = _run(
        [
            "export",
            "--checkpoint",
            str(exported.checkpoint),
            "--out",
            str(other / "m.onnx"),
            "--skip-parity",
            "--weights-out",
            str(weights),
        ]
    )
    assert rc == 2 and list(other.iterdir()) == []
    rc, _ = _run([*args, "--overwrite", "--weights-out", str(tmp_path / "weights.bin")])
    assert rc == 2
