"""A vacuum suction cup: its geometry, when it seals on a surface and when a sealed part tears off.

Conventions: metres, newtons, seconds; poses ``T_world_frame`` (4, 4); the ``tcp`` of the suction tool sits
at the centre of the cup's lip, its z axis the approach (out of the cup, into the part), as the 2F-85's
``tcp`` (:mod:`slprnet.demo.robot_model`). The cup is a flexible bellows: its lip follows a surface that
deviates from a plane by up to ``compliance_m`` and tilts by up to ``cone_deg``; its lip meets the surface
at most ``lip_slope_deg`` off the lip's own plane, so a surface curved tighter than about the cup's
diameter under it leaks (the bellows' stroke lets the cup follow a bump, not fold its lip round a rod).

The seal (:func:`seal_on`): rays cast along the approach through a polar grid of the cup's footprint onto
the part's surface must all hit it (a hole, a bore or an edge under the lip is a leak); the hits on the
lip's circle must lie within the bellows' compliance of one another and within reach of the lip; the
plane fitted to them must face the cup within the compliance cone; the surface between the lip and the
ring inside it must slope at most ``lip_slope_deg`` from that plane. One function decides it in the
planner (the model's mesh at the estimated pose) and in the simulation (the part's mesh at its true
pose), so what is planned is what the physics does.

The hold (:func:`hold_margin`): the pressure difference on the cup's area is the vacuum force ``F``. A
load ``N`` pulling the part off the cup, a shear ``S`` along the lip and a moment ``M`` about the cup's
centre (the part's weight and inertia acting at the centre of mass's offset from the cup) are held while
``N <= F``, ``S <= mu (F - N)`` and ``M <= (F - N) a / 2``: the part is pressed onto the lip, a ring of
radius ``a``, by what is left of the vacuum force; a moment shifts that contact force round the ring
until one side carries none and the lip opens there (the kern of a ring is half its radius).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "GRAVITY",
    "Caster",
    "Seal",
    "SuctionCup",
    "footprint_rays",
    "hold_margin",
    "mesh_caster",
    "seal_on",
]

FloatArray = npt.NDArray[np.float64]

GRAVITY = np.array([0.0, 0.0, -9.81])

# (origins (R, 3), directions (R, 3)) -> distances to the first hit (R,), inf where nothing is hit.
Caster = Callable[[FloatArray, FloatArray], FloatArray]


@dataclasses.dataclass(frozen=True)
class SuctionCup:
    """A 16 mm bellows cup on a stem, behind a vacuum generator (the tool's geometry and its physics).

    Defaults are those of a common 1.5-fold bellows cup of 16 mm at 70 kPa below ambient (an ejector's
    working vacuum at 5 bar supply): theoretical force ``dP * pi a^2`` of 14.1 N. 16 mm is the widest
    common cup whose footprint fits the shipped gear's face between its bore and its teeth.

    Attributes:
        radius_m: the lip's radius ``a``.
        compliance_m: how far the lip's contact points may lie apart along the approach (the bellows'
            stroke that follows a curved or uneven surface).
        cone_deg: the largest angle between the cup's axis and the surface's normal that still seals.
        lip_slope_deg: the steepest the surface under the lip may slope off the plane of the lip's
            contacts (30 degrees: on a ball or a rod the lip then needs a radius of curvature of at
            least the cup's diameter).
        reach_m: how far past the tcp the lip still reaches a surface (the bellows extending).
        vacuum_pa: pressure below ambient inside the sealed cup.
        friction: lip-to-part friction coefficient (shear held by the pressed lip).
        cup_height_m, stem_radius_m, stem_length_m, body_radius_m, body_length_m: the tool's shape
            from the lip up: the cup, a long slim stem (a lance that reaches a deep bin's floor beside
            its walls), the vacuum generator's body on the tool flange.
    """

    radius_m: float = 0.008
    compliance_m: float = 0.003
    cone_deg: float = 25.0
    lip_slope_deg: float = 30.0
    reach_m: float = 0.004
    vacuum_pa: float = 70_000.0
    friction: float = 0.5
    cup_height_m: float = 0.018
    stem_radius_m: float = 0.006
    stem_length_m: float = 0.30
    body_radius_m: float = 0.028
    body_length_m: float = 0.06

    @property
    def force_n(self) -> float:
        """The vacuum force on the sealed cup, ``dP * pi a^2``."""
        return float(self.vacuum_pa * np.pi * self.radius_m**2)

    @property
    def length_m(self) -> float:
        """From the tool extension's end to the lip."""
        return self.body_length_m + self.stem_length_m + self.cup_height_m


def footprint_rays(
    cup: SuctionCup, rings: int = 3, per_ring: int = 16
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """``(K, 2)`` points of the cup's footprint in the tcp's xy plane and ``(K,)`` True where on the lip.

    The centre, ``rings - 1`` inner circles and the lip's circle, ``per_ring`` points on each.
    """
    points = [np.zeros((1, 2))]
    lip = [np.zeros(1, dtype=bool)]
    angles = np.arange(per_ring) * (2.0 * np.pi / per_ring)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    for k in range(1, rings + 1):
        points.append(circle * (cup.radius_m * k / rings))
        lip.append(np.full(per_ring, k == rings))
    return np.concatenate(points), np.concatenate(lip)


@dataclasses.dataclass(frozen=True)
class Seal:
    """Whether the cup seals where it is, and why not.

    Attributes:
        ok: the cup seals.
        reason: why not (empty when it seals).
        tilt_deg: angle between the cup's axis and the fitted surface normal (nan without hits).
        spread_m: spread of the lip's contact points along the approach (nan without hits).
        gap_m: distance along the approach from the lip to the nearest lip contact (negative: pressed in).
        normal: ``(3,)`` world-frame normal of the plane through the lip's contacts, out of the surface
            (towards the cup); None without hits.
    """

    ok: bool
    reason: str
    tilt_deg: float
    spread_m: float
    gap_m: float
    normal: FloatArray | None = None


def seal_on(cast: Caster, T_world_tcp: npt.ArrayLike, cup: SuctionCup, back_m: float = 0.02) -> Seal:
    """Whether ``cup`` at ``T_world_tcp`` (4, 4) seals on the surface ``cast`` sees.

    Args:
        cast: ray caster of the part's surface (:func:`mesh_caster`).
        T_world_tcp: the cup's lip pose.
        cup: the cup.
        back_m: rays start this far behind the lip (a lip pressed into the surface still finds it).
    """
    T = np.asarray(T_world_tcp, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_tcp must have shape (4, 4), got {T.shape}")
    xy, lip = footprint_rays(cup)
    R, t = T[:3, :3], T[:3, 3]
    local = np.column_stack([xy, np.full(len(xy), -back_m)])
    origins = local @ R.T + t
    directions = np.repeat(R[:, 2][None], len(xy), axis=0)
    depth = cast(origins, directions) - back_m  # along the approach, from the lip's plane
    nan = float("nan")
    if not np.isfinite(depth[lip]).any():
        return Seal(False, "no surface under the cup", nan, nan, nan)
    if not np.isfinite(depth).all():
        return Seal(
            False, "the footprint is not all on the part (an edge or a hole under the lip)", nan, nan, nan
        )
    ring = depth[lip]
    gap, spread = float(ring.min()), float(ring.max() - ring.min())
    # Plane z = c0 + c1 x + c2 y through the lip's contacts, tcp frame: its normal against the axis.
    A = np.column_stack([np.ones(len(xy)), xy])
    c = np.linalg.lstsq(A[lip], ring, rcond=None)[0]
    outward = np.array([c[1], c[2], -1.0])
    tilt = float(np.degrees(np.arccos(1.0 / np.linalg.norm(outward))))
    normal = R @ (outward / np.linalg.norm(outward))
    if tilt > cup.cone_deg:
        why = f"surface tilted {tilt:.0f} deg from the cup's axis (> {cup.cone_deg:.0f})"
        return Seal(False, why, tilt, spread, gap, normal)
    # The bellows tilts with the surface; besides it follows the lip's deviation from that plane
    # (curvature across the lip, steps) and takes a bump into the cup up to its stroke.
    uneven = max(float(np.ptp(ring - A[lip] @ c)), float((A @ c - depth).max()))
    if uneven > cup.compliance_m:
        return Seal(
            False,
            f"surface too curved or uneven under the cup ({uneven * 1000:.1f} mm off the lip's plane;"
            f" the bellows follows {cup.compliance_m * 1000:.1f})",
            tilt,
            spread,
            gap,
            normal,
        )
    # Radial slope under the lip, against the lip's plane: the outer two rings of the footprint
    # (footprint_rays orders them ring by ring, the lip last).
    per_ring = int(np.count_nonzero(lip))
    inner = slice(len(xy) - 2 * per_ring, len(xy) - per_ring)
    off_plane = depth - A @ c
    step = float(np.linalg.norm(xy[lip][0]) - np.linalg.norm(xy[inner][0]))
    slope = float(np.degrees(np.arctan(np.abs(off_plane[lip] - off_plane[inner]).max() / step)))
    if slope > cup.lip_slope_deg:
        return Seal(
            False,
            f"surface too curved under the lip (it slopes {slope:.0f} deg off the lip's plane;"
            f" the lip meets {cup.lip_slope_deg:.0f})",
            tilt,
            spread,
            gap,
            normal,
        )
    if gap > cup.reach_m:
        return Seal(False, f"the lip is {gap * 1000:.1f} mm off the surface", tilt, spread, gap, normal)
    return Seal(True, "", tilt, spread, gap, normal)


def mesh_caster(vertices: npt.ArrayLike, faces: npt.ArrayLike, T_world_object: npt.ArrayLike) -> Caster:
    """A ray caster of a triangle mesh ``(V, 3)``, ``(F, 3)`` placed at ``T_world_object`` (4, 4)
    (Open3D's ``RaycastingScene``)."""
    import open3d as o3d

    T = np.asarray(T_world_object, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_object must have shape (4, 4), got {T.shape}")
    v = np.asarray(vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(v, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces, dtype=np.uint32)),
    )

    def cast(origins: FloatArray, directions: FloatArray) -> FloatArray:
        rays = np.ascontiguousarray(np.concatenate([origins, directions], axis=1), dtype=np.float32)
        hits = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        return np.asarray(hits["t_hit"].numpy(), dtype=np.float64)

    return cast


def hold_margin(
    cup: SuctionCup,
    mass_kg: float,
    T_world_tcp: npt.ArrayLike,
    com_world: npt.ArrayLike,
    acceleration_world: npt.ArrayLike = (0.0, 0.0, 0.0),
) -> float:
    """How much of the cup's hold a load leaves (> 0: held; <= 0: the part tears off or peels).

    The part's weight and inertia ``m (g - a)`` act at its centre of mass; at the cup they are a pull
    ``N`` (along the tcp's z: away from the cup), a shear ``S`` and a moment ``M`` about the lip's
    centre. The margin is the smallest of ``1 - N / F``, ``1 - S / (mu (F - N))`` and
    ``1 - M / ((F - N) a / 2)``.

    Args:
        cup: the cup.
        mass_kg: the part's mass.
        T_world_tcp: ``(4, 4)`` the lip's pose.
        com_world: ``(3,)`` the part's centre of mass.
        acceleration_world: ``(3,)`` the part's acceleration.
    """
    T = np.asarray(T_world_tcp, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_tcp must have shape (4, 4), got {T.shape}")
    load = mass_kg * (GRAVITY - np.asarray(acceleration_world, dtype=np.float64).reshape(3))
    R = T[:3, :3]
    f = R.T @ load  # tcp frame: +z is into the part, so a pull away from the cup is +z
    r = R.T @ (np.asarray(com_world, dtype=np.float64).reshape(3) - T[:3, 3])
    m = np.cross(r, f)
    F = cup.force_n
    pull = max(float(f[2]), 0.0)
    left = F - pull
    if left <= 0:
        return 1.0 - pull / F
    shear = float(np.hypot(f[0], f[1]))
    moment = float(np.hypot(m[0], m[1]))  # about the lip's plane axes: peeling (twist is friction's)
    return min(
        1.0 - pull / F, 1.0 - shear / (cup.friction * left), 1.0 - moment / (left * cup.radius_m / 2.0)
    )


def describe(cup: SuctionCup) -> dict[str, Any]:
    """The cup's parameters for a report."""
    out: dict[str, Any] = dataclasses.asdict(cup)
    out["force_n"] = round(cup.force_n, 2)
    return out
