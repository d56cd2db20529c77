"""SLPRNet as a :class:`~slprnet.evaluation.runner.Detector`, from an ONNX file or a torch checkpoint.

The detector feeds the scene's *depth image* through :meth:`PoseEstimator.estimate_depth`, exactly as the
service does with a camera frame, so the evaluation measures the deployed path (full-resolution points for
ICP, the model's own resampling to N).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

from slprnet.evaluation.runner import Detection
from slprnet.pipeline.estimator import (
    EstimateOptions,
    ModelInfo,
    PoseEstimator,
    PostprocessConfig,
    Runner,
)
from slprnet.pipeline.loading import load_calibration, load_instance_stages, model_catalog, model_file
from slprnet.scenes.shard import Scene


def default_model_path() -> Path:
    """The shipped ONNX model."""
    return Path(__file__).resolve().parents[2] / "model_export" / "artifacts" / "slprnet.onnx"


def load_estimator(
    model: str | os.PathLike[str],
    threads: int = 2,
    config: PostprocessConfig | None = None,
    sampler: str | None = None,
    num_samples: int | None = None,
    rotation_stage: bool = True,
    calibration: bool = True,
    segment_stage: bool = True,
) -> PoseEstimator:
    """A :class:`PoseEstimator` for an ``.onnx`` model (onnxruntime) or a ``.pt`` checkpoint (torch).

    ``sampler`` (``learned``, ``fps``, ``random``, ``gs``) and ``num_samples`` (K) feed a checkpoint's pose
    network from another sampler (:meth:`~slprnet.network.checkpoint.Checkpoint.build_model`); an ONNX
    model has its sampler fused in and takes neither.

    Raises:
        FileNotFoundError: no such model.
        ValueError: a sampler override for an ONNX model, or one the checkpoint cannot take.
    """
    path = model_file(Path(model))
    if not path.exists():
        raise FileNotFoundError(f"model not found: {path}")
    runner: Runner
    if path.suffix == ".onnx":
        if sampler is not None or num_samples is not None:
            raise ValueError(
                f"{path} has its sampler fused in; --sampler and --points need a .pt checkpoint "
                "(e.g. runs/shipped-v2/checkpoints/best.pt from benchmarks/model/ship_model.sh)"
            )
        from slprnet.pipeline.loading import build_estimator, load_model

        loaded = load_model(
            path,
            intra_op_threads=threads,
            rotation_stage=rotation_stage,
            calibration=calibration,
            segment_stage=segment_stage,
        )
        catalog = model_catalog(path)
        return build_estimator(
            loaded, [catalog.get(n) for n in loaded.info.class_names], config, workers=threads
        )
    else:
        # Torch is only imported for checkpoints: evaluating the shipped ONNX model needs no torch.
        from slprnet.network.runner import TorchRunner

        torch_runner = TorchRunner(path, threads=threads, sampler=sampler, num_samples=num_samples)
        meta = torch_runner.info
        runner = torch_runner
        info = ModelInfo(
            name=path.stem,
            version="checkpoint",
            class_names=tuple(meta["class_names"]),
            symmetries=tuple(meta["symmetries"]),
            n_points=int(meta["num_points"]),
            k=int(meta["num_samples"]),
            config_hash=str(meta["config_hash"]),
            input_roi=meta["input_roi"],
        )
    # A checkpoint beside the later stages (the shipped slprnet.pt) is evaluated as the model it ships in.
    stage, segmenter = load_instance_stages(
        path.parent, info.class_names, threads, rotation_stage, segment_stage
    )
    scores = load_calibration(path, info.class_names) if calibration else None
    catalog = model_catalog(path)
    return PoseEstimator(
        runner,
        info,
        [catalog.get(n) for n in info.class_names],
        config,
        workers=threads,
        rotation_stage=stage,
        calibration=scores,
        segment_stage=segmenter,
    )


class SlprnetDetector:
    """SLPRNet through the shared inference pipeline.

    Args:
        estimator: the pipeline.
        icp: refine (and search) poses.
        name: the method's name in reports.
        known_classes: send each scene's part classes (those of its ground-truth instances, what a cell's
            bin manifest lists) as the request's class filter, as an integrator who knows the bin's
            contents does (``classes=`` in the API). In a single-class bin this is the Siléane setting of a
            detector for one object; it also skips the search as other classes.
    """

    def __init__(
        self, estimator: PoseEstimator, icp: bool = True, name: str = "slprnet", known_classes: bool = False
    ) -> None:
        self.estimator = estimator
        self.options = EstimateOptions(icp=icp)
        self.known_classes = known_classes
        self.name = name if icp else f"{name} (no ICP)"
        if known_classes:
            self.name += " (bin classes known)"

    def describe(self) -> dict[str, object]:
        """The settings that decide the poses, for the report."""
        icp = self.estimator.config.icp
        return {
            "icp": self.options.icp,
            "icp_method": icp.method,
            "search_starts": icp.search_starts if self.options.icp else 0,
            "search_keep": icp.search_keep,
            "search_refine_factors": list(icp.search_refine_factors),
            "search_iterations": icp.search_iterations,
            "search_self_occlusion": icp.search_self_occlusion,
            "convergence_tolerance": icp.convergence_tolerance,
            "source_normals": icp.source_normals,
            "alternative_class_prob": self.estimator.config.alternative_class_prob,
            "alternative_refine_ratio": self.estimator.config.alternative_refine_ratio,
            "alternative_skip_fraction": self.estimator.config.alternative_skip_fraction,
            "passes": self.estimator.config.passes,
            "rotation_stage": self.estimator.rotation_stage is not None,
            "hypotheses": self.estimator.config.hypotheses,
            "hypothesis_min_ratio": self.estimator.config.hypothesis_min_ratio,
            "fallback_score": self.estimator.config.fallback_score,
            "fallback_visibility_ratio": self.estimator.config.fallback_visibility_ratio,
            "known_classes": self.known_classes,
            # An ONNX model has the learned sampler fused in.
            "sampler": str(getattr(self.estimator.runner, "sampler", "learned")),
            "points": self.estimator.model_info.k,
            # The crop of every frame (the model's training crop): what the network and ICP saw.
            "roi": self.estimator.default_roi_values,
        }

    def detect(self, scene: Scene, class_names: Sequence[str]) -> list[Detection]:
        options = self.options
        if self.known_classes:
            present = {class_names[int(c) - 1] for c in scene.inst_class}
            # A part the model does not know is one it cannot find: the filter names the others only.
            known = [name for name in self.estimator.model_info.class_names if name in present]
            options = dataclasses.replace(options, classes=known)
        result = self.estimator.estimate_depth(scene.depth, scene.camera, scene.depth_scale, options)
        return [
            Detection(inst.class_name, inst.R, inst.t, float(inst.score), inst.features)
            for inst in result.instances
            if inst.class_name in class_names
        ]
