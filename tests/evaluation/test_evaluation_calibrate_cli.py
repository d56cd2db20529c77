"""``slprnet calibrate`` on the shipped model and bins it generates: a calibration file the model then loads,
its section in a model card, and clear refusals; and a re-exported first stage keeps the card section of
an unchanged rotation stage beside it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from model_export.model_card import carried_section
from model_export.rotation_stage import refresh_card_section
from slprnet.cli.main import main
from slprnet.evaluation.detectors import default_model_path
from slprnet.pipeline.calibration import CALIBRATION_FILENAME, ScoreCalibration
from slprnet.pipeline.loading import load_model

SHIPPED = ["bunny", "candlestick", "gear", "brick", "bracket"]


def _generate(out: Path, objects: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["data", "generate", "--out", str(out), "--scenes", "2", "--objects", ",".join(objects),
                 "--preset", "cell", "--min-objects", "8", "--max-objects", "10", "--split", "val",
                 "--mode", "mixed", "--seed", "4", "--no-progress"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    capsys.readouterr()


def test_calibrate_writes_a_calibration_the_model_loads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped = default_model_path()
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    for name in ("slprnet.onnx", "slprnet_rotation.onnx", "slprnet.card.json"):
        shutil.copy(shipped.parent / name, model_dir / name)
    data = tmp_path / "val"
    _generate(data, SHIPPED, capsys)
    out = model_dir / CALIBRATION_FILENAME
    argv = ["calibrate", "--model", str(model_dir / "slprnet.onnx"), "--data", str(data), "--out", str(out),
            "--card", str(model_dir / "slprnet.card.json"), "--json"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["detections"] > 0 and set(summary["classes"]) == set(SHIPPED)
    cal = ScoreCalibration.load(out)
    assert cal.fitted_on["data"] == [str(data)] and "precision_at_calibrated" in cal.fitted_on
    card = json.loads((model_dir / "slprnet.card.json").read_text())
    assert card["score_calibration"]["file"] == CALIBRATION_FILENAME
    loaded = load_model(model_dir / "slprnet.onnx")
    assert loaded.calibration is not None and set(loaded.calibration.classes) == set(SHIPPED)
    assert load_model(model_dir / "slprnet.onnx", calibration=False).calibration is None

    # Refusals: an existing file, bins of other classes; the calibration in place stays as it was.
    before = out.read_bytes()
    assert main(argv) == 2 and "pass --overwrite" in capsys.readouterr().err
    other = tmp_path / "other"
    _generate(other, ["brick", "gear"], capsys)
    code = main(["calibrate", "--model", str(model_dir / "slprnet.onnx"), "--data", str(other), "--out",
                 str(out), "--overwrite"])  # fmt: skip
    assert code == 2 and "the model's classes are" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_a_kept_rotation_stage_keeps_its_card_section(tmp_path: Path) -> None:
    shipped = default_model_path()
    for name in ("slprnet.onnx", "slprnet_rotation.onnx", "slprnet.card.json"):
        shutil.copy(shipped.parent / name, tmp_path / name)
    card = tmp_path / "slprnet.card.json"
    section = carried_section(card, tmp_path)
    assert section is not None and section["rotation_error"] is None and section["evaluations"] == []
    assert section["sha256"] == json.loads(card.read_text())["rotation_stage"]["sha256"]
    refreshed = refresh_card_section(
        tmp_path / "slprnet.onnx", {"stage_report": {"bunny": 1}, "eval_reports": [{"mean_ap": 0.5}]}
    )
    assert refreshed["rotation_error"] == {"bunny": 1} and refreshed["evaluations"][0]["mean_ap"] == 0.5
    # Another stage file: nothing to carry, and nothing to refresh.
    (tmp_path / "slprnet_rotation.onnx").write_bytes(b"another stage")
    assert carried_section(card, tmp_path) is None
    with pytest.raises(ValueError, match="no rotation_stage section for an unchanged"):
        refresh_card_section(tmp_path / "slprnet.onnx", {})
