"""ROS 2 bags in and out without a ROS install: depth frames from a rosbag2 to the service, detections back.

Needs the ``ros`` extra (``pip install slprnet-client[ros]``: the ``rosbags`` package, which reads and
writes rosbag2 files, sqlite3 and MCAP, in pure Python).

Conventions (REP 117/118): ``sensor_msgs/Image`` depth is ``16UC1`` (or ``mono16``) in millimetres with 0
for no data, or ``32FC1`` in metres with NaN (or 0) for no data; the intrinsics are the ``k`` matrix of
the ``sensor_msgs/CameraInfo`` last received on or before the frame (published on its own topic). Poses
are in the image's optical frame: each output ``vision_msgs/Detection3DArray`` carries the depth frame's
header (stamp and ``frame_id``) and is written at the frame's bag timestamp. Per detection: one
``ObjectHypothesisWithPose`` (class name, score, pose), a ``BoundingBox3D`` centred on the pose whose
size is the class's diameter on every axis (the service reports no tighter extent), and its rank as
``id``.

``vision_msgs`` is not among the typestore's built-in ROS 2 types; its four messages are registered from
their definitions below (vision_msgs 4, the ROS 2 Humble interface).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from slprnet_client.options import EstimateOptions
from slprnet_client.results import PoseResult

__all__ = [
    "DETECTIONS_TYPE",
    "BagError",
    "BagFrame",
    "detection_array",
    "read_depth_frames",
    "run_bag",
    "typestore",
]

DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"
DEPTH_ENCODINGS = {"16UC1": ("<u2", 0.001), "mono16": ("<u2", 0.001), "32FC1": ("<f4", 1.0)}

_VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}


class BagError(ValueError):
    """A bag, topic or message that cannot be used, with what is wrong."""


def _rosbags() -> Any:
    try:
        import rosbags.rosbag2 as rosbag2
        import rosbags.typesys as typesys
    except ImportError:
        raise ImportError(
            "reading and writing ROS 2 bags needs the rosbags package: pip install 'slprnet-client[ros]'"
        ) from None
    return rosbag2, typesys


def typestore() -> Any:
    """The ROS 2 Humble typestore with ``vision_msgs`` registered."""
    _, typesys = _rosbags()
    store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in _VISION_MSGS.items():
        types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


@dataclasses.dataclass(frozen=True)
class BagFrame:
    """One depth frame of a bag with the camera it was taken with.

    Attributes:
        timestamp_ns: the bag's receive time of the image.
        header: the image's ``std_msgs/Header`` (stamp and ``frame_id``), carried to the output.
        depth: ``(H, W)`` uint16 (millimetres) or float32 (metres) depth.
        depth_scale: metres per unit (0.001 or 1.0).
        intrinsics: ``fx, fy, cx, cy, width, height`` from the camera info.
    """

    timestamp_ns: int
    header: Any
    depth: np.ndarray
    depth_scale: float
    intrinsics: Mapping[str, float]


def _depth_of(msg: Any) -> tuple[np.ndarray, float]:
    if msg.encoding not in DEPTH_ENCODINGS:
        raise BagError(
            f"depth image encoding {msg.encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)} (REP 118)"
        )
    dtype, scale = DEPTH_ENCODINGS[msg.encoding]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or len(data) < msg.step * msg.height:
        raise BagError(
            f"depth image of {msg.width}x{msg.height} {msg.encoding} has step {msg.step} and"
            f" {len(data)} bytes"
        )
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    depth = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width)
    depth = depth.astype(np.uint16 if dt.kind == "u" else np.float32)
    if depth.dtype == np.float32:
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)  # NaN: no data (REP 118)
    return depth, scale


def _intrinsics_of(msg: Any) -> dict[str, float]:
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.shape != (9,) or not (k[0] > 0 and k[4] > 0):
        raise BagError(f"camera info k must be a 3x3 matrix with fx, fy > 0, got {k.tolist()}")
    return {
        "fx": float(k[0]),
        "fy": float(k[4]),
        "cx": float(k[2]),
        "cy": float(k[5]),
        "width": int(msg.width),
        "height": int(msg.height),
    }


def _connection(reader: Any, topic: str, msgtypes: tuple[str, ...]) -> Any:
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
        raise BagError(f"no topic {topic!r} in the bag; it has {', '.join(topics) or 'none'}")
    if found[0].msgtype not in msgtypes:
        raise BagError(f"topic {topic!r} carries {found[0].msgtype}, not {' or '.join(msgtypes)}")
    return found[0]


def read_depth_frames(bag: str | Path, depth_topic: str, camera_info_topic: str) -> Iterator[BagFrame]:
    """The depth frames of a bag (sqlite3 or MCAP) in time order, each with the latest camera info.

    Raises:
        BagError: no such topic, a topic of another type, an unusable image or camera info, or a depth
            frame before any camera info.
        FileNotFoundError: no bag at ``bag``.
    """
    rosbag2, _ = _rosbags()
    store = typestore()
    path = Path(bag)
    if not path.exists():
        raise FileNotFoundError(f"no bag at {path}")
    try:
        reader = rosbag2.Reader(path)
        reader.open()
    except rosbag2.ReaderError as exc:
        raise BagError(f"{path}: not a readable rosbag2 ({exc})") from None
    try:
        depth_conn = _connection(reader, depth_topic, ("sensor_msgs/msg/Image",))
        info_conn = _connection(reader, camera_info_topic, ("sensor_msgs/msg/CameraInfo",))
        camera: dict[str, float] | None = None
        for conn, timestamp, raw in reader.messages(connections=[depth_conn, info_conn]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.id == info_conn.id:
                camera = _intrinsics_of(msg)
                continue
            if camera is None:
                raise BagError(
                    f"depth frame at {timestamp} ns comes before any camera info on {camera_info_topic}"
                )
            depth, scale = _depth_of(msg)
            if (camera["width"], camera["height"]) != (depth.shape[1], depth.shape[0]):
                raise BagError(
                    f"depth frame at {timestamp} ns is {depth.shape[1]}x{depth.shape[0]}, its camera info"
                    f" {camera['width']}x{camera['height']}"
                )
            yield BagFrame(int(timestamp), msg.header, depth, scale, dict(camera))
    finally:
        reader.close()


def detection_array(store: Any, header: Any, result: PoseResult, diameters: Mapping[str, float]) -> Any:
    """The ``vision_msgs/Detection3DArray`` of one answer, with the depth frame's ``header``."""
    t = store.types
    pose_t, point_t, quat_t = (
        t["geometry_msgs/msg/Pose"],
        t["geometry_msgs/msg/Point"],
        t["geometry_msgs/msg/Quaternion"],
    )
    detections = []
    for det in result.detections:
        x, y, z = (float(v) for v in det.position)
        qx, qy, qz, qw = (float(v) for v in det.quaternion)
        pose = pose_t(position=point_t(x=x, y=y, z=z), orientation=quat_t(x=qx, y=qy, z=qz, w=qw))
        size = float(diameters.get(det.class_name, 0.0))
        detections.append(
            t["vision_msgs/msg/Detection3D"](
                header=header,
                results=[
                    t["vision_msgs/msg/ObjectHypothesisWithPose"](
                        hypothesis=t["vision_msgs/msg/ObjectHypothesis"](
                            class_id=det.class_name, score=float(det.score)
                        ),
                        pose=t["geometry_msgs/msg/PoseWithCovariance"](
                            pose=pose, covariance=np.zeros(36, dtype=np.float64)
                        ),
                    )
                ],
                bbox=t["vision_msgs/msg/BoundingBox3D"](
                    center=pose, size=t["geometry_msgs/msg/Vector3"](x=size, y=size, z=size)
                ),
                id=str(det.id),
            )
        )
    return t[DETECTIONS_TYPE](header=header, detections=detections)


def run_bag(
    client: Any,
    bag: str | Path,
    out: str | Path,
    depth_topic: str,
    camera_info_topic: str,
    output_topic: str = "/slprnet/detections",
    options: EstimateOptions | None = None,
    mcap: bool = False,
) -> dict[str, Any]:
    """Send every depth frame of ``bag`` to the service and write the answers to a new bag ``out``.

    Args:
        client: a :class:`~slprnet_client.PoseClient`.
        bag: the input rosbag2 (a folder, sqlite3 or MCAP storage).
        out: the output bag's folder (must not exist); written under a temporary name and renamed when
            every frame is in, so a failure leaves no half-written bag behind.
        depth_topic, camera_info_topic: the input topics.
        output_topic: where the ``vision_msgs/Detection3DArray`` messages go.
        options: request options of every frame (``frame_id`` is each frame's header's).
        mcap: write MCAP storage instead of sqlite3.

    Returns:
        A summary: frames, detections, per-frame milliseconds.

    Raises:
        BagError, FileNotFoundError: as :func:`read_depth_frames`; FileExistsError: ``out`` exists.
        PoseServiceError: the service refused a frame or could not be reached.
    """
    import shutil
    import time

    rosbag2, _ = _rosbags()
    target = Path(out)
    if target.exists():
        raise FileExistsError(f"{target} exists; choose a new folder for the output bag")
    store = typestore()
    diameters = {c.name: c.diameter_m for c in client.model_info().classes}
    staging = target.with_name(f".{target.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    plugin = rosbag2.StoragePlugin.MCAP if mcap else rosbag2.StoragePlugin.SQLITE3
    frames = detections = 0
    millis: list[float] = []
    base = options or EstimateOptions()
    try:
        with rosbag2.Writer(staging, version=8, storage_plugin=plugin) as writer:
            conn = writer.add_connection(output_topic, DETECTIONS_TYPE, typestore=store)
            for frame in read_depth_frames(bag, depth_topic, camera_info_topic):
                start = time.perf_counter()
                result = client.estimate_depth(
                    frame.depth,
                    frame.intrinsics,
                    frame.depth_scale,
                    dataclasses.replace(base, frame_id=frame.header.frame_id or base.frame_id),
                )
                millis.append((time.perf_counter() - start) * 1000.0)
                msg = detection_array(store, frame.header, result, diameters)
                writer.write(conn, frame.timestamp_ns, store.serialize_cdr(msg, DETECTIONS_TYPE))
                frames += 1
                detections += len(result.detections)
        if frames == 0:
            raise BagError(f"no depth frame on {depth_topic}")
        staging.rename(target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return {
        "frames": frames,
        "detections": detections,
        "out": str(target),
        "topic": output_topic,
        "ms_per_frame_p50": round(float(np.median(millis)), 1) if millis else None,
    }
