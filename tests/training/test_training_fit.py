"""``slprnet fit`` on a tiny budget: a user's part (an STL in millimetres) to a model folder (objects, bins,
fine-tuned weights, ONNX with parity, held-out AP in the card, calibration), resumable, that
``slprnet serve --model FOLDER`` serves with no other setting; and the unit mistakes it refuses."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest
import trimesh

from slprnet.cli.main import main
from slprnet.scenes.shard import load_dataset

pytestmark = pytest.mark.slow

TINY = ["--scenes", "3", "--val-scenes", "2", "--test-scenes", "2", "--steps", "2", "--parts", "4,6",
        "--workers", "1", "--threads", "1"]  # fmt: skip


def _plate(path: Path, scale: float = 1.0) -> Path:
    """A 70 x 45 mm plate with a boss, written in millimetres (times ``scale``)."""
    plate = trimesh.creation.box(extents=(70, 45, 8))
    boss = trimesh.creation.cylinder(radius=9, height=20, sections=32)
    boss.apply_translation((15, 0, 14))
    mesh = trimesh.util.concatenate([plate, boss])
    mesh.apply_scale(scale)
    mesh.export(path)
    return path


def test_fit_makes_a_model_folder_that_serves_the_part(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SLPRNET_OBJECTS_DIR", raising=False)
    mesh = _plate(tmp_path / "plate.stl")
    out = tmp_path / "model"
    assert main(["fit", "--mesh", str(mesh), "--units", "mm", "--out", str(out), *TINY]) == 0
    err = capsys.readouterr().err
    assert "[fit 6/6 calibrate]" in err and "classes ['bunny'" in err and "(plate new)" in err
    for name in (
        "slprnet.onnx",
        "slprnet.card.json",
        "slprnet_calibration.json",
        "objects/plate/object.json",
    ):
        assert (out / name).is_file(), name
    card = json.loads((out / "slprnet.card.json").read_text())
    assert card["metrics"]["objects"]["plate"]["scenes"] == 2 and "score_calibration" in card
    assert [c["name"] for c in card["classes"]] == ["plate"]
    # The user's catalog and the shipped model are untouched; a rerun resumes every stage as done.
    import os

    assert "SLPRNET_OBJECTS_DIR" not in os.environ
    assert main(["fit", "--mesh", str(mesh), "--units", "mm", "--out", str(out), *TINY]) == 0
    assert "trained already" in capsys.readouterr().err

    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
    from service_testlib import running_server

    scene = load_dataset(out / "data" / "test")[0]
    fx, fy, cx, cy = scene.intrinsics
    with running_server(out, tmp_path / "serve.log") as server:
        info = httpx.get(f"{server.url}/v1/models", timeout=30).json()
        assert [c["name"] for c in info["classes"]] == ["plate"] and info["score_calibrated"] is True
        from slprnet_client import PoseClient

        with PoseClient(server.url, timeout=300) as client:
            result = client.estimate_depth(
                scene.depth, {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, scene.depth_scale
            )
        assert all(d.class_name == "plate" for d in result.detections)


def test_fit_refuses_unit_mistakes_before_anything_is_trained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SLPRNET_OBJECTS_DIR", raising=False)
    in_mm = _plate(tmp_path / "plate.stl")
    code = main(["fit", "--mesh", str(in_mm), "--units", "m", "--out", str(tmp_path / "a"), *TINY])
    assert code == 2 and "implausibly large" in capsys.readouterr().err
    assert not (tmp_path / "a" / "run").exists()
    code = main(["fit", "--mesh", str(in_mm), "--units", "mm", "--out", str(tmp_path / "b"),
                 "--intrinsics", "512,424,365,365,600,211.5", *TINY])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "cx" in err, err[-2000:]
    assert not (tmp_path / "b" / "data" / "train" / "manifest.json").exists()
    code = main(["fit", "--mesh", str(in_mm), "--mesh", str(in_mm), "--name", "one", "--units", "mm",
                 "--out", str(tmp_path / "c"), *TINY])  # fmt: skip
    assert code == 2 and "2 meshes need as many --name" in capsys.readouterr().err
