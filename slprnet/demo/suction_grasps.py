"""Suction grasps planned from a part's mesh: where a cup seals, mapped through an estimated pose.

Conventions: metres; object frame of the catalog mesh (its inertial frame: the origin is the centre of
mass); poses ``T_world_frame`` (4, 4); a grasp is the pose of the suction tool's ``tcp`` (the cup's lip,
z along the approach, :mod:`slprnet.demo.suction`).

A *site* is a surface point with its outward normal where the cup, approaching against the normal,
seals on the mesh (:func:`~slprnet.demo.suction.seal_on` on the model itself). Sites are computed once per
part type and kept ``min_spacing_m`` apart; they are expanded over the part's symmetry group, so that the
set is the same whichever equivalent pose the estimator returns. Every mesh gets sites this way: the
catalog's parts and a user's own.

Mapped through a pose, a site becomes a :class:`SuctionCandidate` with the lip's offset from the centre
of mass and the margin of the hold (:func:`~slprnet.demo.suction.hold_margin`) under the part's weight
and a design acceleration of the transfer.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import ToolPose, symmetry_rotations
from slprnet.demo.suction import Caster, SuctionCup, hold_margin, mesh_caster, seal_on
from slprnet.geometry.rotations import axis_angle_to_matrix
from slprnet.geometry.symmetry import Symmetry

__all__ = [
    "SuctionCandidate",
    "SuctionSites",
    "cup_clearance",
    "suction_candidates",
    "suction_sites",
    "tcp_frame",
]

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class SuctionSites:
    """Where the cup seals on a part, object frame: ``points`` (S, 3) on the surface, ``normals`` (S, 3)
    outward, ``tilt_deg`` (S,) of the surface under the lip."""

    points: FloatArray
    normals: FloatArray
    tilt_deg: FloatArray
    # The mesh's ray caster (object frame): an approach leaning off a site's normal is checked again.
    cast: Caster | None = dataclasses.field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.points)


def tcp_frame(approach: npt.ArrayLike) -> FloatArray:
    """``(3, 3)`` tcp rotation with z along ``approach`` (3,): the top-down tool frame
    ``diag(1, -1, -1)`` turned by the shortest rotation that takes straight down to ``approach``.

    A cup is round, so the turn about the approach is free; this one keeps the wrist as it is for
    top-down picks.
    """
    z = np.asarray(approach, dtype=np.float64).reshape(3)
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    base = np.diag([1.0, -1.0, -1.0])
    axis = np.cross(down, z)
    s, c = float(np.linalg.norm(axis)), float(down @ z)
    if s < 1e-9:
        return base if c > 0 else np.diag([1.0, 1.0, 1.0])
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    turn = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    return turn @ base


def suction_sites(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    symmetry: Symmetry,
    cup: SuctionCup,
    n_samples: int = 2000,
    min_spacing_m: float = 0.006,
    tolerance_m: float = 0.0,
    seed: int = 0,
) -> SuctionSites:
    """The sites where ``cup`` seals on the mesh ``(V, 3)``, ``(F, 3)`` (object frame), symmetry-expanded.

    Samples ``n_samples`` surface points uniformly by area, keeps those where the cup approaching
    against the face normal seals and seals again squared to the plane its lip found (a face normal of
    a small triangle is not the surface's under a 16 mm lip), thins them to ``min_spacing_m`` (flattest
    first) and expands them over ``symmetry``.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, int(n_samples), seed=int(seed))
    normals = np.asarray(mesh.face_normals[face_index], dtype=np.float64)
    cast = mesh_caster(mesh.vertices, mesh.faces, np.eye(4))
    keep_p, keep_n, keep_t = [], [], []
    for p, n in zip(np.asarray(points, dtype=np.float64), normals, strict=True):
        T = np.eye(4)
        T[:3, :3] = tcp_frame(-n)
        T[:3, 3] = p
        seal = seal_on(cast, T, cup)
        if not seal.ok or seal.normal is None:
            continue
        T[:3, :3] = tcp_frame(-seal.normal)
        square = seal_on(cast, T, cup)
        if square.ok and _tolerates(cast, T, cup, tolerance_m):
            keep_p.append(p)
            keep_n.append(seal.normal)
            keep_t.append(square.tilt_deg)
    if not keep_p:
        return SuctionSites(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), cast)
    # Thinned before the expansion, so that the expanded set maps onto itself under the group: the
    # same sites whichever equivalent pose the estimator returned.
    P0, N0, t0 = np.asarray(keep_p), np.asarray(keep_n), np.asarray(keep_t)
    chosen: list[int] = []
    for i in np.argsort(t0, kind="stable"):
        if all(np.linalg.norm(P0[i] - P0[j]) >= min_spacing_m for j in chosen):
            chosen.append(int(i))
    P0, N0, t0 = P0[chosen], N0[chosen], t0[chosen]
    group = symmetry_rotations(symmetry)
    P = np.concatenate([P0 @ g.T for g in group])
    N = np.concatenate([N0 @ g.T for g in group])
    tilt = np.tile(t0, len(group))
    unique: list[int] = []
    for i in range(len(P)):
        if all(np.abs(P[i] - P[j]).max() > 1e-6 or np.abs(N[i] - N[j]).max() > 1e-6 for j in unique):
            unique.append(i)
    idx = np.asarray(unique)
    return SuctionSites(P[idx], N[idx], tilt[idx], cast)


def _tolerates(cast: Caster, T_tcp: FloatArray, cup: SuctionCup, tolerance_m: float) -> bool:
    """Whether the cup still seals with its lip ``tolerance_m`` off ``T_tcp`` along +-x and +-y."""
    if tolerance_m <= 0:
        return True
    for dx, dy in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
        T = T_tcp.copy()
        T[:3, 3] += tolerance_m * (dx * T_tcp[:3, 0] + dy * T_tcp[:3, 1])
        if not seal_on(cast, T, cup).ok:
            return False
    return True


@dataclasses.dataclass(frozen=True)
class SuctionCandidate(ToolPose):
    """A suction grasp of one part.

    Attributes:
        offset_m: distance from the lip's centre to the part's centre of mass.
        hold_margin: what the hold leaves under the part's weight and ``acceleration_m_s2`` (> 0 holds).
        acceleration_m_s2: the transfer's acceleration this grasp holds the part through.
    """

    offset_m: float = 0.0
    hold_margin: float = 0.0
    acceleration_m_s2: float = 0.0

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out.update(
            com_offset_mm=round(self.offset_m * 1000.0, 1),
            hold_margin=round(self.hold_margin, 3),
            transfer_acceleration_m_s2=round(self.acceleration_m_s2, 2),
        )
        return out


def worst_hold_margin(cup: SuctionCup, mass_kg: float, T_tcp: FloatArray, com: FloatArray, a: float) -> float:
    """The hold's margin under the part's weight and ``a`` upwards or sideways, the worst of five."""
    return min(
        hold_margin(cup, mass_kg, T_tcp, com, acc)
        for acc in ((0.0, 0.0, a), (a, 0.0, 0.0), (0.0, a, 0.0), (-a, 0.0, 0.0), (0.0, -a, 0.0))
    )


def suction_candidates(
    sites: SuctionSites,
    T_world_object: npt.ArrayLike,
    cup: SuctionCup,
    mass_kg: float,
    min_top_down: float = 0.5,
    design_acceleration_m_s2: float = 4.0,
    min_hold_margin: float = 0.25,
    lean_deg: float = 15.0,
    centre_world: npt.ArrayLike | None = None,
) -> list[SuctionCandidate]:
    """The sites of a part at ``T_world_object`` (4, 4) the cup can take from above, best first.

    A site is kept when its approach is tilted at most ``arccos(min_top_down)`` from vertical and the cup
    holds the part's weight plus ``design_acceleration_m_s2`` (or a half or a quarter of it: the transfer
    then slows down) in the worst direction (up, or sideways) with ``min_hold_margin`` to spare. Each
    site is approached against its normal and also leaning by up to ``lean_deg`` (within the cup's
    compliance cone) towards vertical and, given the bin's ``centre_world`` (3,), with the tool's upper
    end towards it (off the nearest wall). Candidates are ranked by
    the hold's margin, by how vertical the approach is (0.4 each) and by the transfer's speed (0.2).
    """
    T = np.asarray(T_world_object, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_object must have shape (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    points = sites.points @ R.T + t
    approach = -(sites.normals @ R.T)
    out: list[tuple[float, SuctionCandidate]] = []
    a = float(design_acceleration_m_s2)
    down = np.array([0.0, 0.0, -1.0])
    lean = np.radians(lean_deg)
    for i in range(len(points)):
        # Against the normal, and leaning towards straight down by up to lean_deg (the bellows takes the
        # tilt): a vertical tool clears the bin's walls where a tilted one hits them.
        angle = float(np.arccos(np.clip(approach[i] @ down, -1.0, 1.0)))
        ways = [approach[i]]
        if angle > 1e-3 and lean > 0:
            axis = np.cross(approach[i], down)
            axis /= np.linalg.norm(axis)
            ways.append(axis_angle_to_matrix(min(angle, lean) * axis) @ approach[i])
        if centre_world is not None and lean > 0:
            outward = points[i] - np.asarray(centre_world, dtype=np.float64)
            outward[2] = 0.0
            if np.linalg.norm(outward) > 1e-3:
                axis = np.cross(approach[i], outward / np.linalg.norm(outward))
                if np.linalg.norm(axis) > 1e-6:
                    axis /= np.linalg.norm(axis)
                    ways.append(axis_angle_to_matrix(lean * axis) @ approach[i])
        for k, way in enumerate(ways):
            top = float(way @ down)
            if top < min_top_down:
                continue
            Tg = np.eye(4)
            Tg[:3, :3] = tcp_frame(way)
            Tg[:3, 3] = points[i]
            if k > 0 and sites.cast is not None:
                T_local = np.eye(4)
                T_local[:3, :3] = R.T @ Tg[:3, :3]
                T_local[:3, 3] = sites.points[i]
                if not seal_on(sites.cast, T_local, cup).ok:
                    continue
            # The transfer slows down for a heavy part held off its centre: the fastest of a, a/2, a/4
            # that the cup holds with the margin to spare.
            for scale in (1.0, 0.5, 0.25):
                margin = worst_hold_margin(cup, mass_kg, Tg, t, a * scale)
                if margin >= min_hold_margin:
                    break
            else:
                continue
            offset = float(np.linalg.norm(points[i] - t))
            gc = SuctionCandidate(Tg, i, top, offset, float(margin), a * scale)
            out.append((0.4 * min(margin, 1.0) + 0.4 * top + 0.2 * scale, gc))
    out.sort(key=lambda item: -item[0])
    return [gc for _, gc in out]


def cup_clearance(
    points_world: npt.ArrayLike,
    T_world_tcp: npt.ArrayLike,
    cup: SuctionCup,
    approach_m: float,
    margin_m: float = 0.003,
) -> int:
    """Observed points inside the volume the tool sweeps on its way to ``T_world_tcp`` (4, 4).

    The cup and the stem (``margin_m`` wider) from the lip back to ``approach_m`` behind the pre-grasp,
    the vacuum generator's body above them. Points within 2 mm of the lip's plane are the surface taken.

    Args:
        points_world: ``(P, 3)`` depth-cloud points, the target's own removed.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must have shape (P, 3), got {pts.shape}")
    T = np.asarray(T_world_tcp, dtype=np.float64)
    local = (pts - T[:3, 3]) @ T[:3, :3]
    r = np.hypot(local[:, 0], local[:, 1])
    z = local[:, 2]
    stem_top = -(cup.cup_height_m + cup.stem_length_m)
    in_cup = (r <= cup.radius_m + margin_m) & (z <= -0.002) & (z >= -cup.cup_height_m - approach_m)
    in_stem = (r <= cup.stem_radius_m + margin_m) & (z >= stem_top - approach_m) & (z <= -0.002)
    in_body = (
        (r <= cup.body_radius_m + margin_m)
        & (z >= stem_top - cup.body_length_m - approach_m)
        & (z <= stem_top)
    )
    return int(np.count_nonzero(in_cup | in_stem | in_body))
