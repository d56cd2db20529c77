"""What a depth request states besides its image: the camera's intrinsics and the depth encoding.

Both front ends (HTTP query or form fields, gRPC ``DepthImage``) read a request into these, and the engine
turns them into the one camera (:class:`~slprnet.geometry.camera.CameraIntrinsics`) and encoding
(:class:`~slprnet.geometry.camera.DepthEncoding`) the pipeline reads the image with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.core.errors import InvalidInput
from slprnet.geometry.camera import CameraIntrinsics, DepthEncoding

__all__ = ["Intrinsics", "depth_encoding"]


@dataclass(frozen=True)
class Intrinsics:
    """The pinhole intrinsics a depth request states (pixels), as received, before its image is decoded;
    ``width`` / ``height`` 0 = not stated by the client.

    A transport record, not a second camera type: the estimate makes the one camera of it,
    :class:`~slprnet.geometry.camera.CameraIntrinsics`, with the decoded image's size (:meth:`camera`), so
    its checks surface as :class:`~service.core.errors.InvalidInput` like every other pipeline error.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

    def camera(self, depth: np.ndarray) -> CameraIntrinsics:
        """The camera of the decoded ``(H, W)`` ``depth`` (whose size decoding has checked against the
        stated one).

        Raises:
            ValueError: a bad depth image or intrinsics.
        """
        return CameraIntrinsics.for_image(depth, self.fx, self.fy, self.cx, self.cy)


def depth_encoding(scale: float, offset: float = 0.0, invalid: Sequence[float] = ()) -> DepthEncoding:
    """The encoding a depth request states: ``z = offset + scale * value``, ``invalid`` raw values (none
    stated: 0) meaning no measurement.

    Raises:
        InvalidInput: a scale that is not positive, a non-finite offset or invalid value.
    """
    try:
        return DepthEncoding(float(scale), float(offset), tuple(float(v) for v in invalid) or (0.0,))
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None
