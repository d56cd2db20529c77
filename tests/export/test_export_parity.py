"""model_export.parity and model_export.verified_write, at the Python API."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnx
import pytest
from export_helpers import Exported

from model_export.errors import ExportError, ParityError
from model_export.metadata import get_metadata, set_metadata
from model_export.parity import ParityTolerance, check_parity, synthetic_clouds
from model_export.verified_write import write_verified
from slprnet.network.checkpoint import load_checkpoint


def test_synthetic_clouds_are_deterministic_and_free_of_duplicates() -> None:
    a, b = synthetic_clouds(4, 500, seed=7), synthetic_clouds(4, 500, seed=7)
    assert [c.shape for c in a] == [(500, 3), (500, 3), (750, 3), (500, 3)]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
        assert x.dtype == np.float32 and len(np.unique(x, axis=0)) == len(x)
    assert not np.array_equal(a[1], synthetic_clouds(4, 500, seed=8)[1])


def test_check_parity_passes_on_synthetic_clouds(exported: Exported) -> None:
    report = check_parity(exported.checkpoint, exported.onnx, synthetic_clouds(4, 2048, seed=3), batch_size=3)
    assert report.passed, report.summary()
    assert report.clouds == 4 and report.index_agreement >= 0.99
    assert set(report.outputs) == {"class_logits", "center", "rotation", "visibility"}
    assert all(d.rel <= 1e-4 and d.compared > 0 for d in report.outputs.values())
    assert sum(report.instances_torch) > 0 and report.instances_torch == report.instances_onnx
    free = report.free_running
    assert len(free.identical) == 4 and len(free.instances_torch) == 4
    # Where every index agrees, free-running torch is the teacher-forced computation.
    for agree, same in zip(free.index_agreement, free.identical, strict=True):
        assert same or agree < 1.0
    assert report.to_dict()["passed"] is True


def test_check_parity_reports_metadata_that_does_not_describe_the_checkpoint(
    exported: Exported, tmp_path: Path
) -> None:
    model = onnx.load(str(exported.onnx))
    meta = get_metadata(model)
    meta["class_names"] = '["bunny", "duck"]'
    set_metadata(model, meta)
    path = tmp_path / "relabelled.onnx"
    onnx.save(model, str(path))
    report = check_parity(exported.checkpoint, path, synthetic_clouds(1, 2048))
    assert not report.passed
    assert any("class_names" in f for f in report.failures)


def test_write_verified_refuses_a_tampered_graph(exported: Exported, tmp_path: Path) -> None:
    model = onnx.load(str(exported.onnx))
    # Shift the bias of the last head convolution: a plausible-looking, wrong graph.
    convs = [n for n in model.graph.node if n.op_type == "Conv" and len(n.input) > 2]
    bias = next(i for i in model.graph.initializer if i.name == convs[-1].input[2])
    values = onnx.numpy_helper.to_array(bias).copy()
    values += 0.05
    bias.CopyFrom(onnx.numpy_helper.from_array(values, bias.name))
    out = tmp_path / "model.onnx"
    ckpt = load_checkpoint(exported.checkpoint)
    with pytest.raises(ParityError) as info:
        write_verified(model, out, ckpt, synthetic_clouds(2, 2048))
    assert not info.value.report.passed
    assert list(tmp_path.iterdir()) == []


def test_write_verified_writes_model_and_card_atomically(exported: Exported, tmp_path: Path) -> None:
    model = onnx.load(str(exported.onnx))
    out = tmp_path / "copy.onnx"
    result = write_verified(model, out, load_checkpoint(exported.checkpoint), synthetic_clouds(2, 2048))
    assert result.parity is not None and result.parity.passed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.card.json", "copy.onnx"]
    mask = os.umask(0)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask  # the usual mode, not mkstemp's private 0600


def test_tolerance_validation() -> None:
    with pytest.raises(ValueError, match="rel"):
        ParityTolerance(rel=-1.0)
    with pytest.raises(ValueError, match="index_agreement"):
        ParityTolerance(index_agreement=2.0)
    with pytest.raises(ValueError, match="at least one cloud"):
        check_parity("unused.pt", "unused.onnx", [])


def test_write_verified_reports_a_graph_onnxruntime_cannot_load(exported: Exported, tmp_path: Path) -> None:
    model = onnx.load(str(exported.onnx))
    del model.graph.initializer[0]  # a node now reads a value nobody defines
    with pytest.raises(ExportError, match="could not run"):
        write_verified(model, tmp_path / "m.onnx", load_checkpoint(exported.checkpoint), None)
    assert list(tmp_path.iterdir()) == []


def test_small_clouds_are_flagged(exported: Exported) -> None:
    small = synthetic_clouds(2, 1000, seed=4)[1]
    report = check_parity(exported.checkpoint, exported.onnx, [small])
    assert report.notes and "resampled with replacement" in report.notes[0]
