"""Proper symmetries of rigid objects and their string / JSON forms.

An object's symmetry is expressed in the object's own (inertial) frame. A symmetry ``g`` is a rotation
with ``g @ X = X`` for the object's surface ``X``, so the poses ``R`` and ``R @ g`` look the same. Only
proper symmetries (rotations, no reflections) make two poses indistinguishable.

Three kinds, one frozen dataclass :class:`Symmetry`:

- ``"none"``: ``group = [I]``, ``axis = 0``, ``flip = False``.
- ``"finite"``: a finite rotation group ``G`` (``group``, identity first). ``axis`` is the unique axis of
  highest rotational order (e.g. the ``N``-fold axis of a cyclic or dihedral group), or zero when there
  is none (e.g. the box group, whose three 2-fold axes tie). ``flip`` says whether some ``g`` maps
  ``axis`` to ``-axis``.
- ``"revolution"``: invariance to every rotation about the unit ``axis`` (a continuous group, which
  ``group`` does not list). ``flip = True`` adds a 180° turn about an axis orthogonal to ``axis`` (a
  cylinder or a rod looks the same upside down); ``group`` is then ``[I, F]``, otherwise ``[I]``.

Spec strings (``parse_symmetry`` / ``Symmetry.to_spec``), case-insensitive, ``<ax>`` one of ``x, y, z``:

=====================  ====================================================================
``none``               no symmetry
``revolution:<ax>``    revolution about ``<ax>``
``revolution:<ax>:flip``  revolution plus a 180° flip about the next axis (x->y, y->z, z->x)
``cyclic:<ax>:<N>``    ``N >= 2`` turns by ``2 pi k / N`` about ``<ax>`` (order ``N``)
``dihedral:<ax>:<N>``  the cyclic group plus ``N`` flips about axes orthogonal to ``<ax>`` (order ``2N``);
                       the first flip axis is the next coordinate axis, as for revolution
``box``                D2 of a box with three distinct sides: identity and 180° about x, y and z
=====================  ====================================================================

``dihedral:<ax>:2`` is the same group as ``box`` and parses to it (``to_spec`` gives ``box``).

The group algebra underneath (the named groups, membership and closure checks) is in
:mod:`slprnet.geometry.rotation_groups`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Literal, cast, get_args

import numpy as np
import numpy.typing as npt

from slprnet.geometry.rotation_groups import (
    AXIS_NAMES,
    GROUP_TOL,
    box_group,
    canonical_sign,
    check_group,
    check_rotations,
    coordinate_axis,
    cyclic_group,
    dihedral_group,
    highest_order_axis,
    orthogonal_unit,
    reverses_axis,
    same_rotation_set,
    turn,
)
from slprnet.geometry.rotations import FloatArray, _as_float_array, geodesic_angle, project_to_rotation

__all__ = ["Symmetry", "SymmetryKind", "parse_symmetry", "rotation_error_deg", "symmetric_angles"]

SymmetryKind = Literal["none", "finite", "revolution"]
_KINDS: tuple[str, ...] = get_args(SymmetryKind)

_SPEC_GRAMMAR = (
    "'none', 'box', 'revolution:<ax>', 'revolution:<ax>:flip', 'cyclic:<ax>:<N>' or 'dihedral:<ax>:<N>' "
    "with <ax> in x, y, z and integer N >= 2"
)


def _readonly(array: FloatArray) -> FloatArray:
    out = np.array(array, dtype=np.float64, copy=True)
    out.flags.writeable = False
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Symmetry:
    """Proper symmetry of an object, in the object's frame (see the module docstring).

    Attributes:
        kind: ``"none"``, ``"finite"`` or ``"revolution"``.
        group: ``(G, 3, 3)`` rotations, identity first. For ``"revolution"`` only the discrete part:
            ``[I]`` or, with ``flip``, ``[I, F]``.
        axis: ``(3,)`` unit symmetry axis, or zeros when the kind has none.
        flip: whether a symmetry maps ``axis`` to ``-axis``.

    Build one with :func:`parse_symmetry`, :meth:`none`, :meth:`revolution`, :meth:`finite` or
    :meth:`from_dict`. The arrays are read-only; equality compares groups as sets.
    """

    kind: SymmetryKind
    group: FloatArray
    axis: FloatArray
    flip: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"kind must be one of {_KINDS}, got {self.kind!r}")
        group = _as_float_array(self.group, (3, 3), "group")
        if group.ndim != 3 or len(group) == 0:
            raise ValueError(f"group must have shape (G, 3, 3) with G >= 1, got {group.shape}")
        axis = _as_float_array(self.axis, (3,), "axis")
        if axis.shape != (3,):
            raise ValueError(f"axis must have shape (3,), got {axis.shape}")
        if not isinstance(self.flip, bool | np.bool_):
            raise ValueError(f"flip must be a bool, got {self.flip!r}")
        flip = bool(self.flip)
        check_rotations(group, "group")
        # Store exact rotations so products in distances and canonicalisation stay orthonormal.
        group = project_to_rotation(group)
        check_group(group, "group")

        norm = float(np.linalg.norm(axis))
        if norm > 1e-12:
            if abs(norm - 1.0) > 1e-6:
                raise ValueError(f"axis must be a unit vector or zero, got norm {norm:.6g}")
            axis = axis / norm

        if self.kind == "none":
            if len(group) != 1 or flip:
                raise ValueError("kind 'none' takes group [I] and flip False")
        elif self.kind == "revolution":
            if norm <= 1e-12:
                raise ValueError("kind 'revolution' needs a unit axis")
            if len(group) != 1 + int(flip):
                raise ValueError(
                    f"kind 'revolution' takes group [I] without flip or [I, F] with flip, got {len(group)} "
                    f"elements with flip={flip}"
                )
            if flip and not reverses_axis(group[1:], axis):
                raise ValueError("the flip of a revolution symmetry must map axis to -axis")
        else:
            if len(group) < 2:
                raise ValueError("kind 'finite' needs at least 2 elements; use Symmetry.none()")
            if norm > 1e-12:
                fixes = np.linalg.norm(group[1:] @ axis - axis, axis=-1) < GROUP_TOL
                if not np.any(fixes):
                    raise ValueError("axis of a finite symmetry must be the axis of one of its rotations")
                if flip != reverses_axis(group, axis):
                    does = "does not reverse" if flip else "reverses"
                    raise ValueError(f"flip={flip} contradicts the group, which {does} axis")
            elif flip:
                raise ValueError("flip needs a nonzero axis")

        object.__setattr__(self, "group", _readonly(group))
        object.__setattr__(self, "axis", _readonly(axis))
        object.__setattr__(self, "flip", flip)

    # -- constructors -------------------------------------------------------------------------------

    @classmethod
    def none(cls) -> Symmetry:
        """No symmetry."""
        return cls("none", np.eye(3)[None], np.zeros(3), False)

    @classmethod
    def revolution(cls, axis: npt.ArrayLike, flip: bool = False) -> Symmetry:
        """Revolution about ``axis`` ``(3,)`` (normalised here), with an optional orthogonal 180° flip."""
        vec = _as_float_array(axis, (3,), "axis")
        norm = float(np.linalg.norm(vec)) if vec.shape == (3,) else 0.0
        if vec.shape != (3,) or norm < 1e-12:
            raise ValueError(f"axis must be a nonzero vector of shape (3,), got {np.asarray(axis).tolist()}")
        vec = canonical_sign(vec / norm)
        group = [np.eye(3)]
        if flip:
            group.append(turn(orthogonal_unit(vec), np.pi))
        return cls("revolution", np.stack(group), vec, bool(flip))

    @classmethod
    def finite(
        cls, matrices: npt.ArrayLike | Sequence[npt.ArrayLike], axis: npt.ArrayLike | None = None
    ) -> Symmetry:
        """Finite symmetry from an explicit list of rotations.

        Args:
            matrices: ``(G, 3, 3)`` rotations forming a group (any order; the identity is moved first).
                Entries within 1e-5 of a rotation are snapped to the nearest one.
            axis: optional ``(3,)`` main axis; by default the unique axis of highest order, or zero.

        Returns:
            A ``"finite"`` symmetry, or ``"none"`` when the group is ``[I]``.

        Raises:
            ValueError: a matrix is not a rotation, an element is repeated, the identity is missing or
                the set is not closed under multiplication.
        """
        mats = _as_float_array(np.asarray(matrices, dtype=np.float64), (3, 3), "matrices")
        if mats.ndim != 3 or len(mats) == 0:
            raise ValueError(f"matrices must have shape (G, 3, 3) with G >= 1, got {mats.shape}")
        check_rotations(mats, "matrices")
        mats = project_to_rotation(mats)
        ident = np.flatnonzero(np.linalg.norm(mats - np.eye(3), axis=(-2, -1)) < GROUP_TOL)
        if ident.size == 0:
            raise ValueError("matrices must contain the identity (a symmetry group always does)")
        order = [int(ident[0])] + [i for i in range(len(mats)) if i != ident[0]]
        mats = mats[order]
        check_group(mats, "matrices")
        if len(mats) == 1:
            return cls.none()
        if axis is None:
            main = highest_order_axis(mats)
        else:
            main = _as_float_array(axis, (3,), "axis")
            if main.shape != (3,):
                raise ValueError(f"axis must have shape (3,), got {main.shape}")
            norm = float(np.linalg.norm(main))
            main = canonical_sign(main / norm) if norm > 1e-12 else np.zeros(3)
        flip = bool(np.linalg.norm(main) > 0 and reverses_axis(mats, main))
        return cls("finite", mats, main, flip)

    # -- conversions --------------------------------------------------------------------------------

    def to_spec(self) -> str:
        """The spec string of this symmetry (see the module docstring).

        Raises:
            ValueError: the symmetry has no spec string (an explicit group other than the named ones, or a
                revolution about a non-coordinate axis); use :meth:`to_dict` for those.
        """
        if self.kind == "none":
            return "none"
        if self.kind == "revolution":
            for name in AXIS_NAMES:
                if np.allclose(np.abs(self.axis), coordinate_axis(name), atol=1e-9):
                    return f"revolution:{name}" + (":flip" if self.flip else "")
            raise ValueError(f"revolution about {self.axis.tolist()} has no spec string; use to_dict()")
        n = len(self.group)
        if n == 4 and same_rotation_set(self.group, box_group()):
            return "box"
        for name in AXIS_NAMES:
            if same_rotation_set(self.group, cyclic_group(coordinate_axis(name), n)):
                return f"cyclic:{name}:{n}"
            if n % 2 == 0 and same_rotation_set(self.group, dihedral_group(coordinate_axis(name), n // 2)):
                return f"dihedral:{name}:{n // 2}"
        raise ValueError(f"this finite group of order {n} has no spec string; use to_dict()")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``kind``, ``spec`` (or None), ``axis``, ``flip``, ``group`` (nested lists)."""
        try:
            spec: str | None = self.to_spec()
        except ValueError:
            spec = None
        return {
            "kind": self.kind,
            "spec": spec,
            "axis": self.axis.tolist(),
            "flip": self.flip,
            "group": self.group.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Symmetry:
        """Inverse of :meth:`to_dict`. Explicit ``kind/group/axis/flip`` win; a lone ``spec`` is parsed.

        Raises:
            ValueError: missing keys or an invalid symmetry.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"symmetry data must be a mapping, got {type(data).__name__}")
        explicit = ("kind", "group", "axis", "flip")
        if "group" not in data and data.get("spec") is not None:
            return parse_symmetry(str(data["spec"]))
        missing = [k for k in explicit if k not in data]
        if missing:
            raise ValueError(f"symmetry data lacks {missing} (give kind, group, axis and flip, or spec)")
        kind = data["kind"]
        if kind not in _KINDS:
            raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
        return cls(
            cast(SymmetryKind, kind),
            np.asarray(data["group"], dtype=np.float64),
            np.asarray(data["axis"], dtype=np.float64),
            bool(data["flip"]),
        )

    # -- dunder -------------------------------------------------------------------------------------

    @property
    def order(self) -> int:
        """Number of elements of ``group`` (for revolution: of its discrete part, 1 or 2)."""
        return len(self.group)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Symmetry):
            return NotImplemented
        return (
            self.kind == other.kind
            and self.flip == other.flip
            and bool(np.allclose(self.axis, other.axis, atol=1e-6))
            and same_rotation_set(self.group, other.group)
        )

    def __hash__(self) -> int:
        return hash((self.kind, self.flip, len(self.group)))

    def __repr__(self) -> str:
        try:
            return f"Symmetry({self.to_spec()!r})"
        except ValueError:
            axis = self.axis.tolist()
            return f"Symmetry(kind={self.kind!r}, order={self.order}, axis={axis}, flip={self.flip})"


def parse_symmetry(spec: str) -> Symmetry:
    """Symmetry from a spec string (grammar in the module docstring), e.g. ``"revolution:z:flip"``.

    Raises:
        ValueError: the spec does not follow the grammar.
    """
    if not isinstance(spec, str):
        raise ValueError(f"symmetry spec must be a string, got {type(spec).__name__}")
    parts = [p.strip() for p in spec.strip().lower().split(":")]
    head = parts[0]

    def bad(why: str) -> ValueError:
        return ValueError(f"invalid symmetry spec {spec!r}: {why}; expected {_SPEC_GRAMMAR}")

    def axis_of(token: str) -> FloatArray:
        if token not in AXIS_NAMES:
            raise bad(f"axis {token!r} is not one of x, y, z")
        return coordinate_axis(token)

    if head in ("none", "box"):
        if len(parts) != 1:
            raise bad(f"'{head}' takes no arguments")
        return Symmetry.none() if head == "none" else Symmetry.finite(box_group())
    if head == "revolution":
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "flip"):
            raise bad("use 'revolution:<ax>' or 'revolution:<ax>:flip'")
        return Symmetry.revolution(axis_of(parts[1]), flip=len(parts) == 3)
    if head in ("cyclic", "dihedral"):
        if len(parts) != 3:
            raise bad(f"use '{head}:<ax>:<N>'")
        axis = axis_of(parts[1])
        try:
            n = int(parts[2])
        except ValueError:
            raise bad(f"N={parts[2]!r} is not an integer") from None
        if n < 2:
            raise bad(f"N must be >= 2, got {n}")
        if head == "dihedral" and n == 2:
            # D2 about any axis is the box group; one object, one name.
            return Symmetry.finite(box_group())
        group = cyclic_group(axis, n) if head == "cyclic" else dihedral_group(axis, n)
        return Symmetry.finite(group, axis=axis)
    raise bad(f"unknown kind {head!r}")


def rotation_error_deg(R_est: npt.ArrayLike, R_true: npt.ArrayLike, symmetry: Symmetry) -> float:
    """Smallest rotation between ``R_est`` (3, 3) and any pose equivalent to ``R_true`` (3, 3) under
    ``symmetry``, in degrees; for a revolution object, the angle between the two axes.

    Raises:
        ValueError: a rotation whose shape is not (3, 3).
    """
    a, b = np.asarray(R_est, dtype=np.float64), np.asarray(R_true, dtype=np.float64)
    if a.shape != (3, 3) or b.shape != (3, 3):
        raise ValueError(f"R_est and R_true must have shape (3, 3), got {a.shape} and {b.shape}")
    if symmetry.kind == "revolution":
        axis = np.asarray(symmetry.axis, dtype=np.float64)
        cos = float(np.clip((a @ axis) @ (b @ axis), -1.0, 1.0))
        if symmetry.flip:
            cos = abs(cos)
        return float(np.degrees(np.arccos(cos)))
    angles = geodesic_angle(a[None], b[None] @ np.asarray(symmetry.group))
    return float(np.degrees(np.min(angles)))


def symmetric_angles(candidates: npt.ArrayLike, R_true: npt.ArrayLike, symmetry: Symmetry) -> FloatArray:
    """:func:`rotation_error_deg` of many rotations against one, in radians.

    Args:
        candidates: ``(G, 3, 3)`` rotations.
        R_true: ``(3, 3)`` the reference rotation.
        symmetry: the object's symmetry (minimum over its group; the axis angle for revolution).

    Returns:
        ``(G,)`` angles in ``[0, pi]``.

    Raises:
        ValueError: ``candidates`` is not ``(G, 3, 3)`` or ``R_true`` not ``(3, 3)``.
    """
    cands = np.asarray(candidates, dtype=np.float64)
    ref = np.asarray(R_true, dtype=np.float64)
    if cands.ndim != 3 or cands.shape[1:] != (3, 3) or ref.shape != (3, 3):
        raise ValueError(f"candidates must be (G, 3, 3) and R_true (3, 3), got {cands.shape} and {ref.shape}")
    if symmetry.kind == "revolution":
        axis = np.asarray(symmetry.axis, dtype=np.float64)
        cos = np.clip((cands @ axis) @ (ref @ axis), -1.0, 1.0)
        return np.arccos(np.abs(cos) if symmetry.flip else cos)
    # trace(c^T R g) over the group; the largest trace is the smallest angle.
    equivalents = ref[None] @ np.asarray(symmetry.group, dtype=np.float64)  # (S, 3, 3)
    traces = np.einsum("gij,sij->gs", cands, equivalents).max(axis=1)
    return np.arccos(np.clip((traces - 1.0) / 2.0, -1.0, 1.0))
