"""One model from its path: the first stage's ONNX graph and, beside it, the rotation stage and the score
calibration.

A model is a folder's ``slprnet.onnx`` (or any ``.onnx`` first stage) plus, when present,
``slprnet_rotation.onnx`` in the same folder (:data:`~slprnet.pipeline.rotation_stage.STAGE_FILENAME`), the
segment stage that gives it its instances' points (``slprnet_segment.onnx``,
:data:`~slprnet.pipeline.segment_stage.SEGMENT_FILENAME`) and ``slprnet_calibration.json``
(:data:`~slprnet.pipeline.calibration.CALIBRATION_FILENAME`);
the service, the evaluation and the benchmarks all build their estimator here, so they see the same model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from slprnet.pipeline.calibration import CALIBRATION_FILENAME, ScoreCalibration
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.estimator import PoseEstimator
from slprnet.pipeline.model_info import ModelInfo
from slprnet.pipeline.onnx_runner import ModelLoadError, OnnxRunner
from slprnet.pipeline.rotation_stage import STAGE_FILENAME, RotationStage, load_rotation_stage
from slprnet.pipeline.segment_stage import SEGMENT_FILENAME, SegmentStage, load_segment_stage

if TYPE_CHECKING:
    from slprnet.objects.catalog import ObjectSpec


@dataclass(frozen=True)
class LoadedModel:
    """The stages of one model: ``runner`` and ``info`` of the first, ``rotation_stage`` or None, the
    ``segment_stage`` that feeds it or None, and the score ``calibration`` or None."""

    path: Path
    runner: OnnxRunner
    info: ModelInfo
    rotation_stage: RotationStage | None
    calibration: ScoreCalibration | None = None
    segment_stage: SegmentStage | None = None

    @property
    def rotation_stage_path(self) -> Path | None:
        return self.path.parent / STAGE_FILENAME if self.rotation_stage is not None else None


MODEL_FILENAME = "slprnet.onnx"
OBJECTS_DIRNAME = "objects"


def model_file(path: str | Path) -> Path:
    """The first stage's graph of a model given as its ``.onnx`` file or as its folder."""
    given = Path(path)
    return given / MODEL_FILENAME if given.is_dir() else given


def model_catalog(path: str | Path) -> Any:
    """The object catalog a model needs: shipped and user objects, and those of the model's own folder
    (``objects/`` beside the graph, where ``slprnet fit`` registers a user's parts)."""
    from slprnet.objects.catalog import load_catalog, user_objects_dir

    own = model_file(path).parent / OBJECTS_DIRNAME
    extra = own.is_dir() and own.resolve() != user_objects_dir().resolve()
    return load_catalog(extra_dirs=[own] if extra else None)


def load_calibration(model_path: str | Path, class_names: Sequence[str]) -> ScoreCalibration | None:
    """The score calibration beside the model at ``model_path``, or None when there is none.

    Raises:
        ModelLoadError: the file is unreadable, not a calibration, or lacks one of ``class_names``.
    """
    path = Path(model_path).parent / CALIBRATION_FILENAME
    if not path.is_file():
        return None
    try:
        calibration = ScoreCalibration.load(path)
        calibration.check_classes(class_names)
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"score calibration {path}: {exc}") from None
    return calibration


def load_model(
    path: str | Path,
    intra_op_threads: int = 1,
    inter_op_threads: int = 1,
    rotation_stage: bool = True,
    calibration: bool = True,
    segment_stage: bool = True,
) -> LoadedModel:
    """The model at ``path`` (the first stage's ``.onnx``) with its rotation stage and score calibration
    when they lie beside it.

    Args:
        path: the first stage's graph, or the model's folder (its ``slprnet.onnx``).
        intra_op_threads, inter_op_threads: onnxruntime threads of the first stage (the rotation stage's
            batches are small: it takes ``intra_op_threads`` too).
        rotation_stage: load the rotation stage and its segment stage when present (False: the first stage
            alone).
        calibration: load the score calibration when present (False: scores are the search's fits).
        segment_stage: load the segment stage with the rotation stage when present (False: the rotation
            stage sees the clusters' segments).

    Raises:
        FileNotFoundError: no such file.
        ModelLoadError: either stage or the calibration cannot be used (corrupt, wrong interface, other
            classes).
    """
    model_path = model_file(path)
    runner = OnnxRunner(model_path, intra_op_threads, inter_op_threads)
    info = runner.model_info()
    stage, segmenter = load_instance_stages(
        model_path.parent, info.class_names, intra_op_threads, rotation_stage, segment_stage
    )
    scores = load_calibration(model_path, info.class_names) if calibration else None
    return LoadedModel(model_path, runner, info, stage, scores, segmenter)


def load_instance_stages(
    folder: Path,
    class_names: Sequence[str],
    intra_op_threads: int = 1,
    rotation_stage: bool = True,
    segment_stage: bool = True,
) -> tuple[RotationStage | None, SegmentStage | None]:
    """The rotation stage in ``folder`` and the segment stage that feeds it, each None when absent (or
    not asked for; no segment stage without a rotation stage).

    Raises:
        ModelLoadError: a stage file that cannot be used.
    """
    stage = None
    stage_path = folder / STAGE_FILENAME
    if rotation_stage and stage_path.is_file():
        try:
            stage = load_rotation_stage(stage_path, class_names, intra_op_threads)
        except ValueError as exc:
            raise ModelLoadError(f"rotation stage {stage_path}: {exc}") from None
    segmenter = None
    segment_path = folder / SEGMENT_FILENAME
    if stage is not None and segment_stage and segment_path.is_file():
        try:
            segmenter = load_segment_stage(segment_path, class_names, intra_op_threads)
        except ValueError as exc:
            raise ModelLoadError(f"segment stage {segment_path}: {exc}") from None
    return stage, segmenter


def build_estimator(
    model: LoadedModel,
    objects: Mapping[str, ObjectSpec] | Sequence[ObjectSpec],
    config: PostprocessConfig | None = None,
    workers: int = 0,
    default_roi: Any = "model",
) -> PoseEstimator:
    """The :class:`PoseEstimator` of a loaded model (see its arguments)."""
    return PoseEstimator(
        model.runner,
        model.info,
        objects,
        config,
        workers=workers,
        default_roi=default_roi,
        rotation_stage=model.rotation_stage,
        calibration=model.calibration,
        segment_stage=model.segment_stage,
    )
