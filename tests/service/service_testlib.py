"""Helpers of the service tests: a small contract-conforming ONNX model, server processes, scenes, clients.

The transport model (:func:`build_transport_model`) is a real ONNX graph run by onnxruntime that honours
the model contract (docs/ARCHITECTURE.md) with fixed geometric rules instead of learned weights: every
``N / K``-th point is sampled, a point nearer than ``floor_z - 1 cm`` is class 1 (else background), its
predicted centre is the point pushed ``offset_m`` away from the camera, rotation identity, visibility 1
for foreground. It lets the transport, error, overload and HTTP-vs-gRPC tests run before a trained model
exists; accuracy is checked with the real model only.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[2]

# The scene the transport model "understands": parts resting on a floor 1 m from the camera.
FLOOR_Z = 1.0
WIDTH, HEIGHT = 160, 120
FX = FY = 400.0
CX, CY = 79.5, 59.5
DEPTH_SCALE = 0.0001

# Limits of the shared server, small enough to test 413 without big payloads, and the API key of the
# key-protected one. (Kept here, not in conftest.py: several test folders have a conftest module.)
MAX_BODY_BYTES = 2_000_000
MAX_POINTS = 60_000
API_KEY = "test-key-0123456789"


def build_transport_model(
    path: Path, n_points: int = 2048, k: int = 1024, class_name: str = "bunny", offset_m: float = 0.03
) -> Path:
    """Write the rule-based one-class ONNX model described in the module docstring to ``path``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from slprnet.pipeline.estimator import ModelInfo

    consts = {
        "idx": np.arange(0, n_points, n_points // k, dtype=np.int64)[:k],
        "k_dim": np.array([k], np.int64),
        "rot_tail": np.array([k, 3, 3], np.int64),
        "i0": np.array([0], np.int64),
        "i2": np.array([2], np.int64),
        "i3": np.array([3], np.int64),
        "z0": np.array([FLOOR_Z - 0.01], np.float32),
        "gain": np.array([200.0], np.float32),
        "offset": np.array([0.0, 0.0, offset_m], np.float32),
        "eye": np.eye(3, dtype=np.float32).reshape(1, 1, 3, 3),
    }
    node = helper.make_node
    nodes = [
        node("Shape", ["points"], ["shape"]),
        node("Gather", ["shape", "i0"], ["batch"], axis=0),
        node("Concat", ["batch", "k_dim"], ["bk"], axis=0),
        node("Expand", ["idx", "bk"], ["sample_index"]),
        node("Gather", ["points", "idx"], ["sampled"], axis=1),
        node("Slice", ["sampled", "i2", "i3", "i2"], ["z"]),  # (B, K, 1)
        node("Sub", ["z0", "z"], ["dz"]),
        node("Mul", ["dz", "gain"], ["fg"]),
        node("Neg", ["fg"], ["bg"]),
        node("Concat", ["bg", "fg"], ["class_logits"], axis=2),
        node("Add", ["sampled", "offset"], ["center"]),
        node("Concat", ["batch", "rot_tail"], ["brot"], axis=0),
        node("Expand", ["eye", "brot"], ["rotation"]),
        node("Sigmoid", ["fg"], ["vis"]),
        node("Squeeze", ["vis", "i2"], ["visibility"]),
    ]
    graph = helper.make_graph(
        nodes,
        "transport_model",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", n_points, 3])],
        [
            helper.make_tensor_value_info("sample_index", TensorProto.INT64, ["B", k]),
            helper.make_tensor_value_info("class_logits", TensorProto.FLOAT, ["B", k, 2]),
            helper.make_tensor_value_info("center", TensorProto.FLOAT, ["B", k, 3]),
            helper.make_tensor_value_info("rotation", TensorProto.FLOAT, ["B", k, 3, 3]),
            helper.make_tensor_value_info("visibility", TensorProto.FLOAT, ["B", k]),
        ],
        initializer=[numpy_helper.from_array(v, name) for name, v in consts.items()],
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="slprnet-tests"
    )
    model.ir_version = 8
    info = ModelInfo(
        name="transport-test-model",
        version="0.0.0-test",
        class_names=(class_name,),
        symmetries=("none",),
        n_points=n_points,
        k=k,
    )
    helper.set_model_props(model, info.to_metadata())
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


# -- scenes -------------------------------------------------------------------------------------------


@dataclass
class SceneView:
    depth_m: np.ndarray  # (H, W) float64 metres, 0 = no hit
    points: np.ndarray  # (M, 3) float32 valid pixels
    poses: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    intrinsics: tuple[float, float, float, float] = (FX, FY, CX, CY)

    def depth_u16(self) -> np.ndarray:
        return np.round(self.depth_m / DEPTH_SCALE).astype(np.uint16)


def render_scene(seed: int = 0, n_objects: int = 3, name: str = "bunny") -> SceneView:
    """A few catalog parts resting 1 m from the camera on a floor, ray-cast at WIDTH x HEIGHT."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from slprnet.objects.catalog import load_catalog

    mesh = load_catalog(include_user=False).get(name).load_mesh()
    rng = np.random.default_rng(seed)
    scene = o3d.t.geometry.RaycastingScene()
    poses = []
    xs = np.linspace(-0.12, 0.12, n_objects) if n_objects > 1 else np.zeros(1)
    for x in xs:
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        verts = np.asarray(mesh.vertices) @ R.T
        t = np.array([x, rng.uniform(-0.05, 0.05), FLOOR_Z - verts[:, 2].max() - 0.001])
        scene.add_triangles(
            o3d.core.Tensor((verts + t).astype(np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )
        poses.append((R, t))
    s = 2.0
    floor = np.array([[-s, -s, FLOOR_Z], [s, -s, FLOOR_Z], [s, s, FLOOR_Z], [-s, s, FLOOR_Z]], np.float32)
    scene.add_triangles(o3d.core.Tensor(floor), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    dirs = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones(u.shape)], axis=-1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy()
    valid = np.isfinite(t_hit)
    depth = np.where(valid, t_hit * dirs[:, 2], 0.0).reshape(HEIGHT, WIDTH)
    # Quantise as a camera would, so depth-image and cloud requests see the same points.
    depth = np.round(depth / DEPTH_SCALE) * DEPTH_SCALE
    from slprnet.pipeline.preprocess import depth_to_points

    points = depth_to_points(depth, FX, FY, CX, CY, 1.0).astype(np.float32)
    return SceneView(depth, points, poses)


# -- encodings ---------------------------------------------------------------------------------------


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def png16_bytes(depth: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(depth.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def ply_bytes(points: np.ndarray, binary: bool = True) -> bytes:
    header = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\ncomment test\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    ).encode()
    if binary:
        return header + points.astype("<f4").tobytes()
    return header + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.astype(np.float32).tolist()).encode()


def pcd_bytes(points: np.ndarray, binary: bool = True) -> bytes:
    n = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    ).encode()
    if binary:
        return header + points.astype("<f4").tobytes()
    return header + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.astype(np.float32).tolist()).encode()


# -- servers -----------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProcess:
    """A ``slprnet serve`` subprocess on loopback."""

    proc: subprocess.Popen[bytes]
    http_port: int
    grpc_port: int
    log_path: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return int(self.proc.returncode)


def server_env(model_path: Path | str, **settings: object) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    env.update(
        {
            "SLPRNET_MODEL_PATH": str(model_path),
            "SLPRNET_INTRA_OP_THREADS": "1",
            "SLPRNET_HTTP_HOST": "127.0.0.1",
            "SLPRNET_GRPC_HOST": "127.0.0.1",
            "SLPRNET_ACCESS_LOG": "false",
            "SLPRNET_SHUTDOWN_GRACE_S": "10",
        }
    )
    env.update({f"SLPRNET_{k.upper()}": str(v) for k, v in settings.items()})
    return env


# Runs `slprnet serve` with an import hook that makes any import of torch fail.
TORCH_BLOCKED_SERVE = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, Block())
from slprnet.cli.main import main
sys.exit(main(["serve", *sys.argv[1:]]))
"""


def serve_command(block_torch: bool = False, *args: str) -> list[str]:
    if block_torch:
        return [sys.executable, "-c", TORCH_BLOCKED_SERVE, *args]
    return [sys.executable, "-m", "slprnet.cli.main", "serve", *args]


def start_server(
    model_path: Path | str,
    log_path: Path,
    timeout: float = 90.0,
    block_torch: bool = False,
    **settings: object,
) -> ServerProcess:
    """Start ``slprnet serve`` and wait until ``/readyz`` answers 200."""
    http_port, grpc_port = free_port(), free_port()
    env = server_env(model_path, http_port=http_port, grpc_port=grpc_port, **settings)
    log = open(log_path, "wb")  # handed to the child, closed below
    proc = subprocess.Popen(
        serve_command(block_torch), env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO
    )
    log.close()
    server = ServerProcess(proc, http_port, grpc_port, log_path)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{server.log()[-3000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{server.url}/readyz", timeout=2).status_code == 200:
                return server
        time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"server not ready within {timeout} s:\n{server.log()[-3000:]}")


@contextlib.contextmanager
def running_server(model_path: Path | str, log_path: Path, **settings: object) -> Iterator[ServerProcess]:
    server = start_server(model_path, log_path, **settings)
    try:
        yield server
    finally:
        server.stop()


def grpc_stub(target: str):  # -> PoseEstimationStub
    import grpc

    from service.grpc_api.generated import pose_estimation_pb2_grpc as pb_grpc

    channel = grpc.insecure_channel(
        target,
        options=[("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)],
    )
    return channel, pb_grpc.PoseEstimationStub(channel)


def metric(url: str, sample: str) -> float:
    """The value of one sample of a server's ``/metrics`` (e.g. ``slprnet_inflight_requests``), 0 when
    absent."""
    for line in httpx.get(f"{url}/metrics", timeout=5).text.splitlines():
        name, _, value = line.rpartition(" ")
        if name == sample:
            return float(value)
    return 0.0


def wait_for(condition, what: str, timeout: float = 60.0) -> None:  # condition: () -> bool
    """Poll ``condition`` until it holds; fail with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def stream_when(stub, frames: list[tuple[object, object]], timeout: float = 120.0) -> list:
    """The replies of one ``StreamPoses`` call that sends each frame once its condition holds
    (``(condition or None, EstimatePosesRequest)`` pairs, in order; a condition is polled with
    :func:`wait_for`)."""

    def requests() -> Iterator[object]:
        for condition, frame in frames:
            if condition is not None:
                wait_for(condition, "the stream's next frame to be due")
            yield frame

    return list(stub.StreamPoses(requests(), timeout=timeout))


def stream_lock_step(stub, frames: list, timeout: float = 300.0, wait: float = 120.0) -> list:  # type: ignore[type-arg]
    """The replies of one ``StreamPoses`` call that sends each frame once the one before is answered
    (nothing is superseded), waiting up to ``wait`` seconds per reply."""
    import queue

    answered: queue.Queue[object] = queue.Queue()

    def requests() -> Iterator[object]:
        for i, frame in enumerate(frames):
            yield frame
            if i < len(frames) - 1:
                answered.get(timeout=wait)

    got = []
    for reply in stub.StreamPoses(requests(), timeout=timeout):
        got.append(reply)
        answered.put(reply)
    return got


def slow_and_quick_frames(points: np.ndarray) -> tuple[object, object, object]:
    """A stream's frames for the frames-in-flight tests: a slow frame (ICP and the pose search, seconds
    here) and two quick ones (no ICP, tens of milliseconds), named ``slow``, ``quick1``, ``quick2``."""
    from service.grpc_api.generated import pose_estimation_pb2 as pb

    data = np.ascontiguousarray(points, dtype="<f4").tobytes()

    def frame(name: str, icp: bool) -> object:
        cloud = pb.PointCloud(data=data, point_count=len(points))
        return pb.EstimatePosesRequest(cloud=cloud, frame_id=name, options=pb.EstimateOptions(icp=icp))

    return frame("slow", True), frame("quick1", False), frame("quick2", False)
