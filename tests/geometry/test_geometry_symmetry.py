"""Symmetry specs, groups, serialisation and validation."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest

from slprnet.geometry.rotations import axis_angle_to_matrix, random_rotations
from slprnet.geometry.symmetry import Symmetry, parse_symmetry, rotation_error_deg

EX, EY, EZ = np.eye(3)

SPECS = [
    # spec, kind, order, axis, flip
    ("none", "none", 1, np.zeros(3), False),
    ("box", "finite", 4, np.zeros(3), False),
    ("revolution:z", "revolution", 1, EZ, False),
    ("revolution:x", "revolution", 1, EX, False),
    ("revolution:z:flip", "revolution", 2, EZ, True),
    ("revolution:y:flip", "revolution", 2, EY, True),
    ("cyclic:z:6", "finite", 6, EZ, False),
    ("cyclic:x:2", "finite", 2, EX, False),
    ("cyclic:y:5", "finite", 5, EY, False),
    ("dihedral:z:6", "finite", 12, EZ, True),
    ("dihedral:x:3", "finite", 6, EX, True),
]


def in_group(M: np.ndarray, group: np.ndarray) -> bool:
    return any(np.allclose(M, g, atol=1e-9) for g in group)


def octahedral_group() -> np.ndarray:
    """The 24 rotations of a cube: signed permutation matrices with det +1."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product([1.0, -1.0], repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.array(mats)


@pytest.mark.parametrize(("spec", "kind", "order", "axis", "flip"), SPECS)
def test_parse_specs(spec: str, kind: str, order: int, axis: np.ndarray, flip: bool) -> None:
    sym = parse_symmetry(spec)
    assert sym.kind == kind
    assert sym.order == order == sym.group.shape[0]
    assert sym.group.shape == (order, 3, 3)
    np.testing.assert_allclose(sym.axis, axis, atol=1e-15)
    assert sym.flip is flip
    np.testing.assert_allclose(sym.group[0], np.eye(3), atol=1e-15)
    for g in sym.group:
        np.testing.assert_allclose(g.T @ g, np.eye(3), atol=1e-12)
        assert np.linalg.det(g) == pytest.approx(1.0)
    for a, b in itertools.product(sym.group, repeat=2):  # closed (independent check)
        assert in_group(a @ b, sym.group)
    assert sym.to_spec() == spec
    assert parse_symmetry(spec) == sym
    assert parse_symmetry(f"  {spec.upper()} ") == sym


def test_group_contents() -> None:
    cyc = parse_symmetry("cyclic:z:4")
    for k in range(4):
        assert in_group(axis_angle_to_matrix(EZ * (np.pi / 2 * k)), cyc.group)
    dih = parse_symmetry("dihedral:z:3")
    flips = [g for g in dih.group if np.allclose(g @ EZ, -EZ)]
    assert len(flips) == 3
    assert any(np.allclose(g, axis_angle_to_matrix(EX * np.pi)) for g in flips)  # first flip about x
    box = parse_symmetry("box")
    for axis in (EX, EY, EZ):
        assert in_group(axis_angle_to_matrix(axis * np.pi), box.group)
    rev = parse_symmetry("revolution:z:flip")
    np.testing.assert_allclose(rev.group[1], axis_angle_to_matrix(EX * np.pi), atol=1e-12)
    np.testing.assert_allclose(parse_symmetry("revolution:x:flip").group[1] @ EX, -EX, atol=1e-12)


def test_dihedral_two_is_box() -> None:
    assert parse_symmetry("dihedral:z:2") == parse_symmetry("box")
    assert parse_symmetry("dihedral:x:2").to_spec() == "box"


@pytest.mark.parametrize("spec", [s[0] for s in SPECS])
def test_dict_json_round_trip(spec: str) -> None:
    sym = parse_symmetry(spec)
    data = json.loads(json.dumps(sym.to_dict()))
    assert data["spec"] == spec
    assert isinstance(data["group"], list)
    back = Symmetry.from_dict(data)
    assert back == sym
    np.testing.assert_allclose(back.group, sym.group, atol=1e-15)
    assert Symmetry.from_dict({"spec": spec}) == sym


def test_explicit_group_without_spec() -> None:
    rng = np.random.default_rng(5)
    mats = octahedral_group()[rng.permutation(24)]
    sym = Symmetry.finite(mats)
    assert sym.kind == "finite"
    assert sym.order == 24
    np.testing.assert_allclose(sym.group[0], np.eye(3))
    np.testing.assert_allclose(sym.axis, 0.0)  # three 4-fold axes tie
    with pytest.raises(ValueError, match="no spec string"):
        sym.to_spec()
    data = json.loads(json.dumps(sym.to_dict()))
    assert data["spec"] is None
    assert Symmetry.from_dict(data) == sym
    assert "order=24" in repr(sym)


def test_finite_recognises_named_groups_and_axis() -> None:
    rng = np.random.default_rng(3)
    group = parse_symmetry("dihedral:y:5").group
    sym = Symmetry.finite(group[rng.permutation(len(group))])
    assert sym.to_spec() == "dihedral:y:5"
    np.testing.assert_allclose(sym.axis, EY, atol=1e-12)
    assert sym.flip
    noisy = group + 1e-7 * rng.standard_normal(group.shape)  # JSON-rounded matrices are accepted
    assert Symmetry.finite(noisy) == parse_symmetry("dihedral:y:5")
    assert Symmetry.finite([np.eye(3)]) == Symmetry.none()
    np.testing.assert_array_equal(Symmetry.finite(group, axis=[0.0, 0.0, 0.0]).axis, 0.0)
    np.testing.assert_allclose(Symmetry.finite(group, axis=[0.0, -3.0, 0.0]).axis, EY)


def test_finite_rejects_non_groups() -> None:
    quarter = axis_angle_to_matrix(EZ * (np.pi / 2))
    with pytest.raises(ValueError, match="not closed"):
        Symmetry.finite([np.eye(3), quarter])
    with pytest.raises(ValueError, match="identity"):
        Symmetry.finite([axis_angle_to_matrix(EZ * np.pi)])
    with pytest.raises(ValueError, match="proper rotation"):
        Symmetry.finite([np.eye(3), np.diag([1.0, 1.0, -1.0])])
    with pytest.raises(ValueError, match="proper rotation"):
        Symmetry.finite([np.eye(3), 2 * np.eye(3)])
    with pytest.raises(ValueError, match="twice"):
        Symmetry.finite([np.eye(3), np.eye(3)])
    with pytest.raises(ValueError, match=r"shape \(G, 3, 3\)"):
        Symmetry.finite(np.eye(3))
    with pytest.raises(ValueError, match="matrices must have shape"):
        Symmetry.finite(np.zeros((2, 2, 2)))


def test_constructor_validation() -> None:
    with pytest.raises(ValueError, match="kind must be one of"):
        Symmetry("bogus", np.eye(3)[None], np.zeros(3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind 'none'"):
        Symmetry("none", parse_symmetry("box").group, np.zeros(3))
    with pytest.raises(ValueError, match="unit axis"):
        Symmetry("revolution", np.eye(3)[None], np.zeros(3))
    with pytest.raises(ValueError, match="map axis to -axis"):
        Symmetry("revolution", parse_symmetry("cyclic:z:2").group, EZ, True)
    with pytest.raises(ValueError, match="contradicts"):
        Symmetry("finite", parse_symmetry("dihedral:z:3").group, EZ, False)
    with pytest.raises(ValueError, match="axis of one of its rotations"):
        Symmetry("finite", parse_symmetry("cyclic:z:3").group, EX, False)
    with pytest.raises(ValueError, match=r"axis must have shape \(\.\.\., 3\)"):
        Symmetry("none", np.eye(3)[None], np.zeros(2))
    with pytest.raises(ValueError, match="lacks"):
        Symmetry.from_dict({"kind": "none"})


def test_revolution_about_arbitrary_axis() -> None:
    sym = Symmetry.revolution([0.0, -2.0, -2.0], flip=True)
    np.testing.assert_allclose(sym.axis, np.array([0.0, 1.0, 1.0]) / np.sqrt(2), atol=1e-15)
    np.testing.assert_allclose(sym.group[1] @ sym.axis, -sym.axis, atol=1e-12)
    with pytest.raises(ValueError, match="no spec string"):
        sym.to_spec()
    assert Symmetry.from_dict(json.loads(json.dumps(sym.to_dict()))) == sym
    with pytest.raises(ValueError, match="nonzero"):
        Symmetry.revolution([0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "foo",
        "revolution",
        "revolution:w",
        "revolution:z:flop",
        "revolution:z:flip:x",
        "cyclic:z",
        "cyclic:z:1",
        "cyclic:z:x",
        "cyclic:q:3",
        "dihedral:z:0",
        "box:z",
        "none:z",
    ],
)
def test_bad_specs(spec: str) -> None:
    with pytest.raises(ValueError, match="invalid symmetry spec"):
        parse_symmetry(spec)


def test_frozen_and_read_only() -> None:
    sym = parse_symmetry("cyclic:z:3")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sym.kind = "none"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        sym.group[0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="read-only"):
        sym.axis[0] = 1.0
    # Equal symmetries hash alike, so they work as dict keys.
    assert {parse_symmetry("box"): 1}[Symmetry.finite(parse_symmetry("box").group[::-1])] == 1


def test_group_is_symmetry_of_rotated_frame_invariants() -> None:
    # Group elements commute with the covariance they must preserve (used by the pose distance).
    lam = np.diag([1.0, 1.0, 3.0])
    for spec in ("cyclic:z:7", "dihedral:z:4", "revolution:z:flip"):
        for g in parse_symmetry(spec).group:
            np.testing.assert_allclose(g @ lam @ g.T, lam, atol=1e-12)
    R = random_rotations(1, np.random.default_rng(0))[0]
    assert not in_group(R, parse_symmetry("box").group)


def test_rotation_error_is_taken_up_to_the_symmetry() -> None:
    R = axis_angle_to_matrix(np.array([0.3, -0.2, 0.5]))
    box = parse_symmetry("box")
    turn = axis_angle_to_matrix(np.array([0.0, 0.0, 0.4]))
    assert rotation_error_deg(R @ box.group[2] @ turn, R, box) == pytest.approx(np.degrees(0.4), abs=1e-6)
    assert rotation_error_deg(R @ turn, R, parse_symmetry("revolution:z")) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(R @ turn, R, Symmetry.none()) == pytest.approx(np.degrees(0.4), abs=1e-6)
    with pytest.raises(ValueError, match=r"must have shape \(3, 3\), got \(3,\) and \(3, 3\)"):
        rotation_error_deg(np.zeros(3), R, box)
