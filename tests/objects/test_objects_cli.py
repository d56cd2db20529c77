"""``slprnet objects``: list / show through the real entry point, and ``add`` on good and bad meshes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from slprnet.cli.main import main
from slprnet.geometry.inertia import surface_inertia
from slprnet.objects import load_catalog

SLPRNET = Path(sys.executable).parent / "slprnet"


@pytest.fixture(autouse=True)
def user_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    directory = tmp_path / "user-objects"
    monkeypatch.setenv("SLPRNET_OBJECTS_DIR", str(directory))
    return directory


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def box_stl(path: Path, extents: tuple[float, float, float], offset=(0.0, 0.0, 0.0)) -> Path:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(offset)
    mesh.export(path)
    return path


def test_list_json_lists_every_symmetry_kind(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "objects", "list", "--json")
    assert code == 0
    rows = json.loads(out)
    assert len(rows) >= 8
    kinds = {row["symmetry_kind"] for row in rows}
    assert kinds == {"none", "finite", "revolution"}
    for row in rows:
        assert {"name", "symmetry", "diameter_m", "mesh_path", "Lambda", "source"} <= set(row)
        assert Path(row["mesh_path"]).is_file()
        assert len(row["Lambda"]) == 3


def test_list_json_as_a_subprocess(tmp_path: Path) -> None:
    env = {**os.environ, "SLPRNET_OBJECTS_DIR": str(tmp_path / "none-here"), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [str(SLPRNET), "objects", "list", "--json"], capture_output=True, text=True, env=env, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    names = {row["name"] for row in json.loads(proc.stdout)}
    assert {"bunny", "duck", "mug", "teddy", "candlestick", "bowl", "gear", "brick", "pin"} <= names


def test_list_table_and_show(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "objects", "list")
    assert code == 0 and "candlestick" in out and "revolution:z" in out
    code, out, _ = run(capsys, "objects", "show", "gear", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["symmetry"] == "dihedral:z:12" and len(data["symmetry_dict"]["group"]) == 24
    assert data["grasps"] and Path(data["mesh_path"]).is_file()
    code, _, err = run(capsys, "objects", "show", "nope")
    assert code == 2 and "unknown object 'nope'" in err and "bunny" in err


def test_add_a_good_mesh(tmp_path: Path, user_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # An off-centre box: registration moves it to its inertial frame.
    src = box_stl(tmp_path / "block.stl", (0.05, 0.03, 0.02), offset=(0.2, -0.1, 0.05))
    code, out, err = run(capsys, "objects", "add", str(src), "--name", "block", "--symmetry", "box", "--json")
    assert code == 0, err
    row = json.loads(out)
    assert row["name"] == "block" and row["symmetry"] == "box" and not row["shipped"]
    assert row["diameter_m"] == pytest.approx(np.sqrt(0.05**2 + 0.03**2 + 0.02**2), rel=1e-6)
    assert sorted(os.listdir(user_dir)) == ["block"]  # no temporary left behind
    spec = load_catalog().get("block")
    mesh = spec.load_mesh()
    frame = surface_inertia(mesh.vertices, mesh.faces)
    assert np.linalg.norm(frame.centroid) < 1e-7
    np.testing.assert_allclose(mesh.extents, [0.05, 0.03, 0.02], rtol=1e-6)
    np.testing.assert_allclose(spec.info["source_transform"]["centroid_m"], [0.2, -0.1, 0.05], atol=1e-7)
    # A second add under the same name needs --force, which replaces it.
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "block", "--symmetry", "box")
    assert code == 2 and "already exists" in err
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "block", "--symmetry", "none", "--force")
    assert code == 0, err
    assert load_catalog().get("block").symmetry.kind == "none"
    assert sorted(os.listdir(user_dir)) == ["block"]
    code, out, _ = run(capsys, "objects", "remove", "block")
    assert code == 0 and "block" not in load_catalog()


def test_add_rejects_a_millimetre_mesh_with_a_hint(tmp_path: Path, user_dir: Path, capsys) -> None:
    src = box_stl(tmp_path / "part_mm.stl", (60.0, 40.0, 25.0))
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "part", "--symmetry", "box")
    assert code == 2
    assert "millimetres" in err and "--scale 0.001" in err
    assert not user_dir.exists() or not os.listdir(user_dir)
    code, out, err = run(
        capsys,
        "objects",
        "add",
        str(src),
        "--name",
        "part",
        "--symmetry",
        "box",
        "--scale",
        "0.001",
        "--json",
    )
    assert code == 0, err
    assert json.loads(out)["diameter_m"] == pytest.approx(0.0763, abs=1e-4)
    assert json.loads(out)["Lambda"] == pytest.approx(load_catalog().get("brick").Lambda.tolist(), rel=1e-5)


def test_add_rejects_a_tiny_mesh_unless_forced(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = box_stl(tmp_path / "speck.stl", (0.002, 0.001, 0.0005))
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "speck", "--symmetry", "none")
    assert code == 2 and "implausibly small" in err and "--scale" in err
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "speck", "--symmetry", "none", "--force")
    assert code == 0 and "accepted: --force" in err


@pytest.mark.parametrize(
    ("filename", "content", "message"),
    [
        ("empty.stl", b"", "is empty"),
        ("notes.txt", b"just some text\n", "unsupported mesh format '.txt'"),
        ("text.stl", b"this is not a mesh\n", "not a valid STL file"),
        ("text.ply", b"this is not a mesh\n", "could not read text.ply as PLY"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        ("empty_solid.stl", b"solid x\nendsolid x\n", "not a valid STL file"),
    ],
)
def test_add_rejects_bad_files(
    tmp_path: Path,
    user_dir: Path,
    capsys: pytest.CaptureFixture[str],
    filename: str,
    content: bytes,
    message: str,
) -> None:
    src = tmp_path / filename
    src.write_bytes(content)
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "bad", "--symmetry", "none")
    assert code == 2
    assert message in err
    assert err.startswith("slprnet objects: error:") and "Traceback" not in err
    assert not user_dir.exists() or not os.listdir(user_dir)


def test_add_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = box_stl(tmp_path / "b.stl", (0.05, 0.03, 0.02))
    cases = [
        (["--name", "b", "--symmetry", "spiral:z"], "--symmetry: invalid symmetry spec"),
        (["--name", "b", "--symmetry", "cyclic:z:1"], "N must be >= 2"),
        (["--name", "bunny", "--symmetry", "none"], "taken by a shipped object"),
        (["--name", "Bad Name", "--symmetry", "none"], "invalid object name"),
        (["--name", "b", "--symmetry", "none", "--scale", "-1"], "--scale must be a positive"),
    ]
    for extra, message in cases:
        code, _, err = run(capsys, "objects", "add", str(src), *extra)
        assert code == 2 and message in err, (extra, err)
    code, _, err = run(
        capsys, "objects", "add", str(tmp_path / "missing.stl"), "--name", "b", "--symmetry", "none"
    )
    assert code == 2 and "does not exist" in err


def test_add_refuses_a_wrong_symmetry(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A 50 x 30 x 20 mm block is not invariant under quarter turns about z.
    src = box_stl(tmp_path / "b.stl", (0.05, 0.03, 0.02))
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "b", "--symmetry", "cyclic:z:4")
    assert code == 2 and "not invariant under 'cyclic:z:4'" in err


def test_add_moves_a_revolution_axis_to_z(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cylinder = trimesh.creation.cylinder(radius=0.01, height=0.08, sections=48)
    cylinder.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # axis -> x
    src = tmp_path / "rod.ply"
    cylinder.export(src)
    code, out, err = run(
        capsys, "objects", "add", str(src), "--name", "rod", "--symmetry", "revolution:x:flip", "--json"
    )
    assert code == 0, err
    assert json.loads(out)["symmetry"] == "revolution:z:flip"
    mesh = load_catalog().get("rod").load_mesh()
    np.testing.assert_allclose(mesh.extents, [0.02, 0.02, 0.08], atol=1e-4)


def test_add_warns_on_an_open_mesh(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    box = trimesh.creation.box(extents=(0.05, 0.04, 0.03))
    box.update_faces(np.arange(len(box.faces)) != 0)  # remove one triangle
    src = tmp_path / "open.obj"
    box.export(src)
    code, _, err = run(capsys, "objects", "add", str(src), "--name", "open", "--symmetry", "none")
    assert code == 0 and "not watertight" in err
    assert load_catalog().get("open").info["watertight"] is False


def test_add_decimates_a_dense_mesh(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.03)  # 20480 faces
    src = tmp_path / "ball.stl"
    sphere.export(src)
    code, out, err = run(
        capsys,
        "objects",
        "add",
        str(src),
        "--name",
        "ball",
        "--symmetry",
        "none",
        "--max-faces",
        "2000",
        "--json",
    )
    assert code == 0 and "decimated 20480 faces" in err
    assert json.loads(out)["faces"] <= 2000
    assert json.loads(out)["diameter_m"] == pytest.approx(0.06, rel=0.01)


def test_write_object_dir_never_leaves_a_half_written_object(tmp_path: Path) -> None:
    from slprnet.objects.object_dir import write_object_dir

    mesh = trimesh.creation.box(extents=(0.05, 0.04, 0.03))
    good = {"format": "slprnet-object", "format_version": 1, "name": "thing", "mesh": "mesh.ply"}
    path = write_object_dir(tmp_path, good, mesh)
    before = (path / "object.json").read_text()
    with pytest.raises(FileExistsError):
        write_object_dir(tmp_path, good, mesh)
    # A failure while writing (metadata that is not JSON) keeps the old object and leaves no temporary.
    with pytest.raises(TypeError):
        write_object_dir(tmp_path, {**good, "notes": object()}, mesh, replace=True)
    assert sorted(os.listdir(tmp_path)) == ["thing"]
    assert (path / "object.json").read_text() == before
