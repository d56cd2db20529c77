"""Run the exported SLPRNet ONNX model with onnxruntime on the CPU.

Conventions: the model's single input is ``points`` float32 ``[B, N, 3]`` (camera frame, metres); its
outputs are named as in docs/ARCHITECTURE.md ("Model outputs"). The model's ``metadata_props`` carry what
the pipeline needs to know about it (docs/ARCHITECTURE.md, "ONNX metadata"), read by
:meth:`OnnxRunner.model_info` into a :class:`~slprnet.pipeline.model_info.ModelInfo`.

Thread counts are explicit: onnxruntime's default of one thread per core competes with the service's
own worker threads, so the caller decides how the cores are shared.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from slprnet.pipeline.model_info import ModelInfo

INPUT_NAME = "points"


class ModelLoadError(ValueError):
    """The model file exists but cannot be used (not ONNX, corrupt, wrong inputs or metadata)."""


class OnnxRunner:
    """Callable ``points (B, N, 3) float32 -> dict[output name, np.ndarray]`` over an onnxruntime session.

    Args:
        path: the ``.onnx`` file.
        intra_op_threads: threads inside one operator (>= 1).
        inter_op_threads: threads across independent operators (>= 1).

    Raises:
        FileNotFoundError: ``path`` does not exist or is not a file.
        ModelLoadError: onnxruntime cannot load it, or it has no float input named ``points`` of rank 3.
    """

    def __init__(self, path: str | Path, intra_op_threads: int = 1, inter_op_threads: int = 1) -> None:
        self.path = Path(path)
        for name, value in (("intra_op_threads", intra_op_threads), ("inter_op_threads", inter_op_threads)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not self.path.is_file():
            raise FileNotFoundError(f"ONNX model not found: {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = inter_op_threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own, unexported exception types
            raise ModelLoadError(f"cannot load ONNX model {self.path}: {exc}") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        if INPUT_NAME not in inputs:
            raise ModelLoadError(
                f"ONNX model {self.path} has no input {INPUT_NAME!r}; inputs: {sorted(inputs)}"
            )
        spec = inputs[INPUT_NAME]
        if len(spec.shape) != 3 or spec.type != "tensor(float)":
            raise ModelLoadError(
                f"ONNX model input {INPUT_NAME!r} must be float32 [B, N, 3], got {spec.type} {spec.shape}"
            )
        # Static dimensions, when the graph has them (None for dynamic ones).
        self.input_shape = tuple(d if isinstance(d, int) else None for d in spec.shape)
        self.output_names = [o.name for o in self.session.get_outputs()]
        self._metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    @property
    def metadata(self) -> dict[str, str]:
        """The model's raw ``metadata_props``."""
        return dict(self._metadata)

    def model_info(self) -> ModelInfo:
        """The model's :class:`ModelInfo`, from its metadata.

        Raises:
            ModelLoadError: a metadata key is missing or malformed.
        """
        try:
            return ModelInfo.from_metadata(self._metadata)
        except ValueError as exc:
            raise ModelLoadError(f"ONNX model {self.path}: {exc}") from None

    def __call__(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Run the model.

        Args:
            points: (B, N, 3) float32 (other float dtypes are converted).

        Returns:
            Output name -> array, e.g. ``sample_index`` (B, K) int64.

        Raises:
            ValueError: ``points`` does not match the model's input shape.
        """
        arr = np.asarray(points)
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(f"points must have shape (B, N, 3), got {arr.shape}")
        for axis, (got, want) in enumerate(zip(arr.shape, self.input_shape, strict=True)):
            if want is not None and got != want:
                raise ValueError(
                    f"points dimension {axis} must be {want} for this model, got shape {arr.shape}"
                )
        feed = {INPUT_NAME: np.ascontiguousarray(arr, dtype=np.float32)}
        values = self.session.run(self.output_names, feed)
        return {name: np.asarray(v) for name, v in zip(self.output_names, values, strict=True)}
