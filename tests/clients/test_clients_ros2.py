"""ROS 2 bags in and out: ``slprnet ros2`` reads a bag the test writes with ``rosbags`` (16UC1 millimetres
and 32FC1 metres depth, camera info on its own topic, sqlite3 and MCAP), sends each frame to a real
server and writes ``vision_msgs/Detection3DArray`` messages with each frame's header; bad bags exit 2
and leave no output behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from service_testlib import CX, CY, DEPTH_SCALE, FX, FY, HEIGHT, WIDTH, render_scene
from slprnet_client import PoseClient
from slprnet_client.ros2 import DETECTIONS_TYPE, typestore

from slprnet.cli.main import main

DEPTH, INFO = "/camera/depth/image_rect_raw", "/camera/depth/camera_info"


def _header(store, sec: int, frame_id: str = "camera_depth_optical_frame"):  # type: ignore[no-untyped-def]
    t = store.types
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=500), frame_id=frame_id
    )


def _image(store, header, depth: np.ndarray, encoding: str):  # type: ignore[no-untyped-def]
    data = np.ascontiguousarray(depth).view(np.uint8).reshape(-1)
    return store.types["sensor_msgs/msg/Image"](
        header=header,
        height=depth.shape[0],
        width=depth.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=depth.shape[1] * depth.dtype.itemsize,
        data=data,
    )


def _camera_info(store, header):  # type: ignore[no-untyped-def]
    t = store.types
    return t["sensor_msgs/msg/CameraInfo"](
        header=header,
        height=HEIGHT,
        width=WIDTH,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([FX, 0, CX, 0, FY, CY, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).reshape(-1),
        p=np.array([FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _write_bag(path: Path, frames: list[tuple[np.ndarray, str]], mcap: bool, info_first: bool = True) -> None:
    store = typestore()
    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(path, version=8, storage_plugin=plugin) as writer:
        info = writer.add_connection(INFO, "sensor_msgs/msg/CameraInfo", typestore=store)
        depth = writer.add_connection(DEPTH, "sensor_msgs/msg/Image", typestore=store)
        if info_first:
            writer.write(info, 1, store.serialize_cdr(_camera_info(store, _header(store, 0)), info.msgtype))
        for i, (image, encoding) in enumerate(frames, start=1):
            msg = _image(store, _header(store, 100 + i), image, encoding)
            writer.write(depth, 1_000_000_000 * i, store.serialize_cdr(msg, depth.msgtype))


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    return render_scene(seed=5, n_objects=3)


@pytest.mark.parametrize("mcap", [False, True], ids=["sqlite3", "mcap"])
def test_a_bag_round_trip_carries_every_frame_and_its_header(
    tmp_path: Path, sdk_server, api_key: str, scene, mcap: bool, capsys: pytest.CaptureFixture[str]
) -> None:
    millimetres = np.round(scene.depth_m * 1000.0).astype(np.uint16)
    metres = np.where(scene.depth_m > 0, scene.depth_m, np.nan).astype(np.float32)
    bag, out = tmp_path / "in", tmp_path / "out"
    _write_bag(bag, [(millimetres, "16UC1"), (metres, "32FC1")], mcap)
    code = main(
        ["ros2", str(bag), "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--out", str(out),
         "--url", sdk_server.url, "--api-key", api_key, "--json", "--option", "max_instances=5",
         *(["--mcap"] if mcap else [])]
    )  # fmt: skip
    stdout, err = capsys.readouterr()
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["frames"] == 2 and summary["detections"] >= 2

    # What the SDK gets for the same frames directly.
    with PoseClient(sdk_server.url, api_key=api_key) as client:
        direct = [
            client.estimate_depth(
                millimetres, {"fx": FX, "fy": FY, "cx": CX, "cy": CY}, 0.001, max_instances=5
            ),
            client.estimate_depth(
                np.nan_to_num(metres), {"fx": FX, "fy": FY, "cx": CX, "cy": CY}, 1.0, max_instances=5
            ),
        ]
    store = typestore()
    with Reader(out) as reader:
        assert [(c.topic, c.msgtype) for c in reader.connections] == [
            ("/slprnet/detections", DETECTIONS_TYPE)
        ]
        messages = [(ts, store.deserialize_cdr(raw, conn.msgtype)) for conn, ts, raw in reader.messages()]
    assert [ts for ts, _ in messages] == [1_000_000_000, 2_000_000_000]
    for i, ((_, msg), expect) in enumerate(zip(messages, direct, strict=True), start=1):
        assert msg.header.stamp.sec == 100 + i and msg.header.stamp.nanosec == 500
        assert msg.header.frame_id == "camera_depth_optical_frame"
        assert len(msg.detections) == len(expect.detections) >= 1
        for det, want in zip(msg.detections, expect.detections, strict=True):
            hyp = det.results[0]
            assert hyp.hypothesis.class_id == want.class_name == "bunny"
            assert hyp.hypothesis.score == pytest.approx(want.score)
            p, q = hyp.pose.pose.position, hyp.pose.pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], want.position, atol=1e-6)
            np.testing.assert_allclose([q.x, q.y, q.z, q.w], want.quaternion, atol=1e-6)
            assert det.bbox.size.x > 0.05 and det.id == str(want.id)
    # The 16UC1 (mm) and 32FC1 (m) frames are the same scene: the same parts.
    assert len(messages[0][1].detections) == len(messages[1][1].detections)
    assert DEPTH_SCALE < 0.001  # the scene is finer than a millimetre: both frames were requantised


def test_bad_bags_exit_2_and_leave_no_output(
    tmp_path: Path, sdk_server, api_key: str, scene, capsys: pytest.CaptureFixture[str]
) -> None:
    millimetres = np.round(scene.depth_m * 1000.0).astype(np.uint16)
    good, late = tmp_path / "good", tmp_path / "late"
    _write_bag(good, [(millimetres, "16UC1")], mcap=False)
    _write_bag(late, [(millimetres, "16UC1")], mcap=False, info_first=False)
    rgb = tmp_path / "rgb"
    _write_bag(rgb, [(np.zeros((HEIGHT, WIDTH * 3), np.uint8), "rgb8")], mcap=False)

    def run(bag: Path, *extra: str) -> tuple[int, str]:
        out = tmp_path / f"out-{bag.name}-{len(extra)}"
        code = main(["ros2", str(bag), "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--out", str(out),
                     "--url", sdk_server.url, "--api-key", api_key, *extra])  # fmt: skip
        err = capsys.readouterr().err
        assert code == 2 and not out.exists() and not list(tmp_path.glob(f".{out.name}*")), err
        return code, err

    assert "no topic '/nope' in the bag" in run(good, "--depth-topic", "/nope")[1]
    assert "before any camera info" in run(late)[1]
    assert "encoding 'rgb8'" in run(rgb)[1]
    assert "no bag at" in run(tmp_path / "missing")[1]
    assert "max_instances" in run(good, "--option", "max_instances=0")[1]
    assert "--option must be NAME=VALUE" in run(good, "--option", "max_instances")[1]
    existing = tmp_path / "exists"
    existing.mkdir()
    code = main(
        ["ros2", str(good), "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--out", str(existing)]
    )
    assert code == 2 and "exists" in capsys.readouterr().err
