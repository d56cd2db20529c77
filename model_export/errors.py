"""The errors of the ONNX export, in one place so every export module and caller shares them.

:class:`ExportError` is a checkpoint, an option or a target that cannot give an ONNX model;
:class:`ParityError`, one of them, is a graph that disagrees with torch eager (:mod:`model_export.parity`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from model_export.parity import ParityReport

__all__ = ["ExportError", "ParityError"]


class ExportError(Exception):
    """A checkpoint or an option that cannot give an ONNX model (the message names the problem)."""


class ParityError(ExportError):
    """The exported graph disagrees with torch; ``report`` holds the comparison."""

    def __init__(self, report: ParityReport) -> None:
        super().__init__(report.summary())
        self.report = report
