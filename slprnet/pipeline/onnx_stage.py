"""The ONNX graph of a per-instance stage under onnxruntime (the rotation stage, the segment stage).

Both take a batch of M instances as three inputs, in this order: points ``[M, P, 3]`` float32, a view
direction ``[M, 3]`` float32 and a class index ``[M]`` int64 (1..C), and give one output; their
``metadata_props`` describe them (parsed by the stage's own ``*Info.from_metadata``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

Info = TypeVar("Info")


class OnnxStageNetwork(Generic[Info]):
    """One stage's graph: call it with ``(points, view, classes)``.

    Args:
        path: the ``.onnx`` file.
        input_names: its three input names, in the order above.
        output_name: its output.
        what: the stage's name in error messages (``"rotation stage"``).
        parse_info: the stage's metadata parser (raises ValueError naming the problem).
        intra_op_threads: onnxruntime threads.

    Raises:
        FileNotFoundError: no such file.
        ValueError: onnxruntime cannot load it, or its inputs or metadata are not the stage's.
    """

    def __init__(
        self,
        path: str | Path,
        input_names: Sequence[str],
        output_name: str,
        what: str,
        parse_info: Callable[[Mapping[str, str]], Info],
        intra_op_threads: int = 1,
    ) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{what} not found: {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own, unexported exception types
            raise ValueError(f"cannot load the {what} {self.path}: {exc}") from None
        names = sorted(i.name for i in self.session.get_inputs())
        if names != sorted(input_names):
            raise ValueError(f"{what} {self.path} has inputs {names}, expected {sorted(input_names)}")
        self.input_names = tuple(input_names)
        self.output_name = output_name
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        try:
            self.info: Info = parse_info(self.metadata)
        except ValueError as exc:
            raise ValueError(f"{self.path}: {exc}") from None

    def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
        feed = dict(
            zip(
                self.input_names,
                (
                    np.ascontiguousarray(points, dtype=np.float32),
                    np.ascontiguousarray(view, dtype=np.float32),
                    np.ascontiguousarray(classes, dtype=np.int64),
                ),
                strict=True,
            )
        )
        return np.asarray(self.session.run([self.output_name], feed)[0])
