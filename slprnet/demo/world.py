"""The simulated work cell: a bin of parts, a depth camera above it, a UR5e on a pedestal, a tote.

Conventions: metres, seconds; the world frame is the bin's (:mod:`slprnet.scenes.container`: origin at
the centre of the bin floor's top face, z up); poses are 4x4 ``T_world_frame``; the camera is the scene
generator's (OpenCV optical frame, depth = z, ``T_world_camera`` from the generator configuration).

The bin is filled by the scene generator's physics (:meth:`slprnet.scenes.physics.PhysicsWorld.drop`, the
same drop that makes the training scenes); the resting parts are then re-created in this cell's physics
client, which also holds the robot, with their concave shapes (convex pieces,
:mod:`slprnet.demo.collision`) where the drop used convex hulls. Depth frames are ray cast by the
generator's renderer and noised by its sensor model, so the service sees the kind of image it was
trained on. The camera sees the bin only (the renderer casts the rays of the bin's image region); the
robot waits out of view while it shoots.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.collision import convex_pieces
from slprnet.demo.kinematics import Kinematics
from slprnet.demo.robot import Robot
from slprnet.demo.robot_model import TOOL_SETS, RobotModel, matrix_to_pose, pose_to_matrix
from slprnet.geometry.camera import CameraIntrinsics, backproject, depth_to_metres
from slprnet.geometry.transforms import invert_transform
from slprnet.scenes.container import BinSpec
from slprnet.scenes.generator import MAX_DEPTH_UNITS, GeneratorConfig
from slprnet.scenes.noise import apply_depth_noise
from slprnet.scenes.physics import PhysicsWorld, apply_part_dynamics, import_pybullet
from slprnet.scenes.render import DepthRenderer
from slprnet.scenes.scene_object import SceneObject

__all__ = ["BinPickingCell", "Capture", "CellLayout", "Part"]

FloatArray = npt.NDArray[np.float64]

# Part colours of the snapshots, one per class (tab10-like).
PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.5, 0.5, 0.5),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
]


@dataclasses.dataclass(frozen=True)
class CellLayout:
    """Where things stand in the cell (world frame of the bin, metres).

    Attributes:
        robot_base: the UR5e's base, on top of a pedestal of that height beside the bin.
        pedestal_half_xy: half side of the square pedestal.
        tote_center_xy: centre of the tote the parts are placed in.
        tote: the tote's inner size (a :class:`BinSpec`, floor top at z = 0 like the bin's).
        release_height_m: height of the tcp above the tote floor when the gripper opens.
    """

    robot_base: tuple[float, float, float] = (-0.45, 0.0, 0.3)
    pedestal_half_xy: float = 0.1
    tote_center_xy: tuple[float, float] = (-0.45, 0.42)
    tote: BinSpec = dataclasses.field(default_factory=lambda: BinSpec(0.26, 0.26, 0.1))
    release_height_m: float = 0.2


@dataclasses.dataclass(frozen=True)
class Part:
    """One part in the simulation: its pybullet body and its object (class index ``object_index + 1``)."""

    body: int
    object_index: int
    name: str


@dataclasses.dataclass
class Capture:
    """One depth frame and, for evaluation only, the simulation truth at the time it was taken.

    Attributes:
        depth: ``(H, W)`` uint16 depth in units of ``depth_scale`` metres, 0 = no measurement.
        depth_scale: metres per unit.
        intrinsics: the camera.
        T_world_camera: ``(4, 4)`` camera pose.
        truth: ``(part, T_camera_object (4, 4))`` of every part the camera could see (never sent to the
            service; used to score the estimates and to draw the pictures).
        bin_roi: ``(2, 3)`` the bin's cavity in the camera frame (:meth:`BinSpec.interior_roi`): what an
            integrator measures once when calibrating the cell and sends with every frame as its ``roi``.
    """

    depth: npt.NDArray[np.uint16]
    depth_scale: float
    intrinsics: CameraIntrinsics
    T_world_camera: FloatArray
    truth: list[tuple[Part, FloatArray]]
    bin_roi: FloatArray | None = None

    def intrinsics_dict(self) -> dict[str, float]:
        k = self.intrinsics
        return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}

    def points_camera(self) -> FloatArray:
        """``(P, 3)`` back-projected valid pixels, camera frame."""
        points, _ = backproject(depth_to_metres(self.depth, self.depth_scale), self.intrinsics)
        return points

    def points_world(self) -> FloatArray:
        """``(P, 3)`` back-projected valid pixels, world frame."""
        p = self.points_camera()
        return p @ self.T_world_camera[:3, :3].T + self.T_world_camera[:3, 3]


class BinPickingCell:
    """The cell's physics client with bin, parts, robot and tote, plus the kinematics client.

    Args:
        objects: the part types that may be dropped (class ``c`` is ``objects[c - 1]``).
        scene_config: the scene generator's configuration: bin, camera, noise, depth scale, physics.
        layout: positions of robot, pedestal and tote.
        robot_model: the robot (composed on the fly when None, with ``tool``).
        tool: the robot's tool when the model is composed here: one of
            :data:`~slprnet.demo.robot_model.TOOL_SETS` (``changer``: a quick changer with a rack of
            tools, the 16 mm suction cup mounted first).
        gui: open pybullet's GUI instead of a headless client.

    With a tool changer the arm is loaded once per tool, in the physics client and a kinematics client
    each; the arm that does not carry the mounted tool is parked out of the cell (:meth:`mount`).
    """

    def __init__(
        self,
        objects: Sequence[SceneObject],
        scene_config: GeneratorConfig,
        layout: CellLayout | None = None,
        robot_model: RobotModel | None = None,
        gui: bool = False,
        tool: str = "2f85",
    ) -> None:
        if not objects:
            raise ValueError("at least one object type is needed")
        self.p = import_pybullet()
        p = self.p
        self.objects = list(objects)
        self.config = scene_config
        self.layout = layout or CellLayout()
        self.bin = scene_config.bin
        self.cid = int(p.connect(p.GUI if gui else p.DIRECT))
        if self.cid < 0:
            raise RuntimeError(
                "could not start a pybullet client" + (" with a GUI (is there a display?)" if gui else "")
            )
        phys = scene_config.physics
        self.time_step = phys.time_step
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=self.cid)
        # Grasping needs a stiffer solver than the drop: more iterations, the same error reduction.
        p.setPhysicsEngineParameter(
            fixedTimeStep=phys.time_step,
            numSolverIterations=max(phys.solver_iterations, 60),
            erp=phys.erp,
            contactERP=phys.contact_erp,
            physicsClientId=self.cid,
        )
        if robot_model is not None:
            models = {robot_model.tool: robot_model}
        elif tool in TOOL_SETS:
            models = {
                t: RobotModel.build(tool=t, base_position=self.layout.robot_base) for t in TOOL_SETS[tool]
            }
        else:
            raise ValueError(f"unknown tool {tool!r}; expected one of {', '.join(TOOL_SETS)}")
        self.robots = {t: Robot(m, self.cid) for t, m in models.items()}
        self.kins = {t: Kinematics(m) for t, m in models.items()}
        self.tool = next(iter(models))
        self.robot = self.robots[self.tool]
        self.kin = self.kins[self.tool]
        for t in list(self.robots)[1:]:
            self._park(self.robots[t])
        self._statics()
        self.parts: list[Part] = []
        self._shapes: dict[int, tuple[int, int]] = {}
        self.sim_time = 0.0
        # Called after every physics step (the suction cup watches its load there).
        self.step_hooks: list[Callable[[], None]] = []
        self.T_world_camera = scene_config.T_world_camera
        self.T_camera_world = invert_transform(self.T_world_camera)
        self.renderer = DepthRenderer(
            scene_config.intrinsics,
            self.T_world_camera,
            self.bin,
            max_part_diameter_m=max(o.diameter_m for o in self.objects),
            nthreads=1,
        )

    def close(self) -> None:
        for kin in self.kins.values():
            kin.close()
        with contextlib.suppress(Exception):
            self.p.disconnect(physicsClientId=self.cid)

    def __enter__(self) -> BinPickingCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the tool changer ----------------------------------------------------------------------------

    def _place(self, robot: Robot, base_xyz: Sequence[float]) -> None:
        _, quat = self.p.getBasePositionAndOrientation(robot.body, physicsClientId=self.cid)
        self.p.resetBasePositionAndOrientation(robot.body, list(base_xyz), quat, physicsClientId=self.cid)

    def _park(self, robot: Robot) -> None:
        # Far below the cell's floor: nothing there to touch (the tool waits in its rack).
        self._place(robot, (0.0, 0.0, -20.0))

    def mount(self, tool: str, q: npt.ArrayLike | None = None) -> None:
        """Mount ``tool`` from the changer's rack (one of :attr:`robots`), the arm at ``q`` (6,) (where
        it is when None).

        The trip to the rack is not simulated: a pick after a change books
        :data:`~slprnet.demo.robot_model.TOOL_CHANGE_S` for it.
        """
        if tool not in self.robots:
            raise ValueError(f"this cell has no {tool!r} tool; it has {', '.join(self.robots)}")
        old = self.robot
        if tool == self.tool:
            if q is not None:
                old.reset(q)
            return
        q = old.q() if q is None else np.asarray(q, dtype=np.float64)
        new = self.robots[tool]
        self._place(new, new.model.base_position)
        new.reset(q)
        self._park(old)
        self.tool, self.robot, self.kin = tool, new, self.kins[tool]

    # -- static scene --------------------------------------------------------------------------------

    def _box(
        self, half: npt.ArrayLike, centre: npt.ArrayLike, rgba: Sequence[float], kin: bool = True
    ) -> int:
        p, cid = self.p, self.cid
        h: list[float] = np.asarray(half, dtype=np.float64).tolist()
        c: list[float] = np.asarray(centre, dtype=np.float64).tolist()
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=h, physicsClientId=cid)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=h, rgbaColor=list(rgba), physicsClientId=cid)
        body = int(p.createMultiBody(0.0, shape, visual, c, physicsClientId=cid))
        p.changeDynamics(body, -1, lateralFriction=self.config.physics.friction, physicsClientId=cid)
        if kin:
            for k in self.kins.values():
                k.add_box(h, c)
        return body

    def _statics(self) -> None:
        w = self.bin.wall
        # The ground under everything (the bin's floor slab stands on it).
        self._box([2.0, 2.0, 0.05], [0.0, 0.0, -w - 0.05], [0.85, 0.85, 0.82, 1.0])
        self.bin_bodies = [self._box(h, c, [0.35, 0.45, 0.6, 1.0]) for h, c in self.bin.slabs()]
        lay = self.layout
        bx, by, bz = lay.robot_base
        half = [lay.pedestal_half_xy, lay.pedestal_half_xy, (bz + w) / 2]
        centre = [bx, by, (bz - w) / 2]
        self._box(half, centre, [0.3, 0.3, 0.3, 1.0], kin=False)
        for k in self.kins.values():
            k.add_box(half, centre, touching_links=sorted(k.base_links))
        tx, ty = lay.tote_center_xy
        self.tote_bodies = [
            self._box(h, [c[0] + tx, c[1] + ty, c[2]], [0.2, 0.55, 0.3, 1.0]) for h, c in lay.tote.slabs()
        ]

    # -- parts ---------------------------------------------------------------------------------------

    def _part_shapes(self, k: int) -> tuple[int, int]:
        if k not in self._shapes:
            p, cid, obj = self.p, self.cid, self.objects[k]
            shape = p.createCollisionShape(
                p.GEOM_MESH, fileName=str(self.collision_file(k)), physicsClientId=cid
            )
            visual = p.createVisualShape(
                p.GEOM_MESH,
                vertices=obj.vertices.tolist(),
                indices=obj.faces.reshape(-1).astype(int).tolist(),
                rgbaColor=[*PALETTE[k % len(PALETTE)], 1.0],
                physicsClientId=cid,
            )
            self._shapes[k] = (shape, visual)
        return self._shapes[k]

    def collision_file(self, k: int) -> Path:
        """The convex pieces of object ``k``'s mesh (:func:`~slprnet.demo.collision.convex_pieces`)."""
        obj = self.objects[k]
        return convex_pieces(obj.vertices, obj.faces, self.p)

    def fill(self, n_parts: int, rng: np.random.Generator) -> list[Part]:
        """Drop ``n_parts`` parts of random classes into the bin with the scene generator's physics.

        Returns:
            The parts that came to rest in the bin (the drop may reject a few that escape).
        """
        if n_parts < 1:
            raise ValueError(f"n_parts must be at least 1, got {n_parts}")
        wanted = rng.integers(0, len(self.objects), size=n_parts)
        with PhysicsWorld(self.config.physics) as world:
            drop = world.drop(self.objects, wanted, self.bin, rng)
        p, cid, phys = self.p, self.cid, self.config.physics
        for k, T in zip(drop.object_index.tolist(), drop.T_world_object, strict=True):
            shape, visual = self._part_shapes(k)
            obj = self.objects[k]
            pos, quat = matrix_to_pose(T)
            mass = max(phys.density_kg_m3 * obj.hull_volume_m3, 1e-3)
            body = int(p.createMultiBody(mass, shape, visual, pos, quat, physicsClientId=cid))
            apply_part_dynamics(body, phys, cid)
            self.parts.append(Part(body, int(k), obj.name))
        self.settle(1.0)
        return list(self.parts)

    def pose(self, part: Part) -> FloatArray:
        """``(4, 4)`` ``T_world_object`` of a part (simulation truth)."""
        return self.pose_of_body(part.body)

    def pose_of_body(self, body: int) -> FloatArray:
        pos, quat = self.p.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        return pose_to_matrix(pos, quat)

    def in_bin(self, part: Part) -> bool:
        """The part's centre lies in the bin's cavity (up to a part's height above the rim)."""
        t = self.pose(part)[:3, 3]
        b, d = self.bin, self.objects[part.object_index].diameter_m
        return bool(
            abs(t[0]) <= b.inner_x / 2 and abs(t[1]) <= b.inner_y / 2 and -0.01 <= t[2] <= b.inner_z + d
        )

    def in_tote(self, part: Part) -> bool:
        """The part's centre lies in the tote's cavity."""
        t = self.pose(part)[:3, 3].copy()
        t[:2] -= np.asarray(self.layout.tote_center_xy)
        return bool(self.layout.tote.inside(t[None])[0])

    def parts_in_bin(self) -> list[Part]:
        return [part for part in self.parts if self.in_bin(part)]

    def parts_in_tote(self) -> list[Part]:
        return [part for part in self.parts if self.in_tote(part)]

    # -- time ----------------------------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.cid)
            self.sim_time += self.time_step
            for hook in self.step_hooks:
                hook()

    def settle(self, max_seconds: float, speed_m_s: float = 0.01) -> None:
        """Step until every part is slower than ``speed_m_s`` (checked every 50 ms), for ``max_seconds``
        at most."""
        chunk = max(1, round(0.05 / self.time_step))
        for _ in range(max(1, round(max_seconds / (chunk * self.time_step)))):
            self.step(chunk)
            speeds = [
                np.linalg.norm(self.p.getBaseVelocity(part.body, physicsClientId=self.cid)[0])
                for part in self.parts
            ]
            if max(speeds, default=0.0) < speed_m_s:
                return

    # -- sensing -------------------------------------------------------------------------------------

    def capture(self, rng: np.random.Generator) -> Capture:
        """Render a noisy depth frame of the bin (the robot must be out of the camera's view)."""
        cfg = self.config
        seen = [part for part in self.parts if not self.in_tote(part) and self._over_bin(part)]
        poses = np.array([self.T_camera_world @ self.pose(part) for part in seen]).reshape(-1, 4, 4)
        meshes = [
            (self.objects[part.object_index].vertices, self.objects[part.object_index].faces) for part in seen
        ]
        frame = self.renderer.render(meshes, poses)
        depth = frame.depth if cfg.noise is None else apply_depth_noise(frame.depth, rng, cfg.noise)
        units = np.rint(depth.astype(np.float64) / cfg.depth_scale)
        depth_u16 = np.where((units > 0) & (units <= MAX_DEPTH_UNITS), units, 0).astype(np.uint16)
        return Capture(
            depth=depth_u16,
            depth_scale=float(cfg.depth_scale),
            intrinsics=cfg.intrinsics,
            T_world_camera=self.T_world_camera.copy(),
            truth=list(zip(seen, poses, strict=True)),
            bin_roi=self.bin.interior_roi(self.T_world_camera),
        )

    def _over_bin(self, part: Part) -> bool:
        t = self.pose(part)[:3, 3]
        b = self.bin
        return bool(abs(t[0]) <= b.inner_x / 2 + b.wall + 0.05 and abs(t[1]) <= b.inner_y / 2 + b.wall + 0.05)

    def snapshot(self, width: int = 320, height: int = 240) -> npt.NDArray[np.uint8]:
        """``(height, width, 3)`` RGB view of the whole cell from a corner (pybullet's TinyRenderer)."""
        p = self.p
        tx, ty = self.layout.tote_center_xy
        target = [0.5 * tx, 0.5 * ty, 0.15]
        view = p.computeViewMatrix(
            cameraEyePosition=[0.45, -0.6, 1.05], cameraTargetPosition=target, cameraUpVector=[0, 0, 1]
        )
        proj = p.computeProjectionMatrixFOV(fov=55.0, aspect=width / height, nearVal=0.05, farVal=4.0)
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self.cid
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()

    def describe(self) -> dict[str, Any]:
        return {
            "bin": self.bin.to_dict(),
            "camera_height_m": self.config.camera_height_m,
            "robot_base": list(self.layout.robot_base),
            "tools": list(self.robots),
            "pedestal_height_m": self.layout.robot_base[2],
            "tote_center_xy": list(self.layout.tote_center_xy),
            "tote": self.layout.tote.to_dict(),
            "noise": None if self.config.noise is None else self.config.noise.to_dict(),
        }
