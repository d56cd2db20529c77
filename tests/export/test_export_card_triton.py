"""Model card helpers and the Triton config text, without an export."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from export_helpers import Exported

from model_export.model_card import (
    _run_records,
    card_path_for,
    dataset_summary,
    eval_metrics,
    json_safe,
    read_card,
)
from model_export.triton import TritonError, model_config_pbtxt, write_repository


def test_card_path_is_beside_the_model() -> None:
    assert card_path_for("/a/b/slprnet.onnx") == Path("/a/b/slprnet.card.json")


def test_eval_metrics_reads_a_report_and_rejects_other_json(tmp_path: Path) -> None:
    report = {"mean_ap": 0.5, "objects": {"bunny": {"ap": 0.5}}, "scenes": 3, "_curves": {}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(report))
    metrics = eval_metrics(path)
    assert metrics["mean_ap"] == 0.5 and metrics["scenes"] == 3 and "_curves" not in metrics
    assert len(metrics["report_sha256"]) == 64
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not an slprnet evaluation report"):
        eval_metrics(tmp_path / "other.json")
    with pytest.raises(FileNotFoundError):
        eval_metrics(tmp_path / "absent.json")


def test_dataset_summary_and_json_safe(exported: Exported) -> None:
    summary = dataset_summary(exported.scenes)
    assert summary["scenes"] == 2 and summary["path"] == str(exported.scenes)
    assert json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": (2,)}) == {
        "a": None,
        "b": [1.0, None],
        "c": [2],
    }


def test_read_card(exported: Exported, tmp_path: Path) -> None:
    assert read_card(exported.card)["model"]["file"] == exported.onnx.name
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ValueError, match="not an slprnet model card"):
        read_card(tmp_path / "x.json")


def test_run_records_name_where_the_weights_and_the_sampler_came_from(tmp_path: Path) -> None:
    from types import SimpleNamespace

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    ckpt = SimpleNamespace(path=run / "checkpoints" / "last.pt")
    (run / "config.json").write_text(
        json.dumps({"init_from": "pose/last.pt", "init_sampler_from": "v2/best.pt"})
    )
    (run / "metrics.jsonl").write_text(
        '{"kind": "train", "step": 3}\n{"kind": "val", "step": 3}\n{"kind": "tr'
    )
    records = _run_records(ckpt)  # type: ignore[arg-type]
    assert records["init_from"] == "pose/last.pt" and records["init_sampler_from"] == "v2/best.pt"
    assert records["last_train_record"] == {"kind": "train", "step": 3}
    (run / "config.json").write_text(json.dumps({"init_from": None}))  # a run of an older version
    assert _run_records(ckpt)["init_sampler_from"] is None  # type: ignore[arg-type]


def test_config_pbtxt_shapes_and_parameters() -> None:
    text = model_config_pbtxt(
        "m-1", 4096, 1024, 2, max_batch_size=4, parameters={"class_names": '["a", "b"]'}
    )
    assert re.search(r'name: "class_logits"\s+data_type: TYPE_FP32\s+dims: \[ 1024, 3 \]', text)
    assert re.search(r'name: "points"\s+data_type: TYPE_FP32\s+dims: \[ 4096, 3 \]', text)
    assert "max_batch_size: 4" in text
    assert 'value { string_value: "[\\"a\\", \\"b\\"]" }' in text
    with pytest.raises(TritonError, match="model name"):
        model_config_pbtxt("bad name", 4096, 1024, 2)


def test_write_repository_refuses_to_replace_without_overwrite(exported: Exported, tmp_path: Path) -> None:
    target = write_repository(exported.onnx, tmp_path, name="m")
    assert (target / "1" / "model.onnx").is_file() and (target / "config.pbtxt").is_file()
    with pytest.raises(TritonError, match="exists"):
        write_repository(exported.onnx, tmp_path, name="m")
    (target / "config.pbtxt").write_text("stale")
    write_repository(exported.onnx, tmp_path, name="m", overwrite=True)
    assert "stale" not in (target / "config.pbtxt").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no staging folders left
