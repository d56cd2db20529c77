"""Frames as real cells produce them: distractors labelled background, and real sensors' artefacts
(projector shadow, flying pixels, holes, disparity quantisation) that do what they model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from slprnet.cli.main import main
from slprnet.scenes.camera import KINECT_V2_DEPTH, look_down_pose
from slprnet.scenes.container import BinSpec
from slprnet.scenes.distractors import DistractorConfig, clutter_object, shares_a_face, sorted_extents
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.noise import NoiseConfig, apply_depth_noise
from slprnet.scenes.presets import CELL_NOISE, apply_preset
from slprnet.scenes.render import DepthRenderer
from slprnet.scenes.scene_object import SceneObject, load_scene_objects
from slprnet.scenes.shard import Dataset, load_dataset

NAMES = ["brick", "gear"]
BIN = BinSpec(0.3, 0.3, 0.3)


def _config(distractors: DistractorConfig | None, noise: NoiseConfig | None = None) -> GeneratorConfig:
    return GeneratorConfig(
        mode="mixed",
        min_objects=6,
        max_objects=10,
        n_points=4096,
        bin=BIN,
        camera_height_m=0.8,
        noise=noise,
        distractors=distractors,
    )


@pytest.fixture(scope="module")
def cluttered(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("cluttered")
    config = _config(DistractorConfig(min_count=4, max_count=4), CELL_NOISE)
    generate_dataset(out, load_scene_objects(NAMES), config, n_scenes=2, base_seed=7)
    return load_dataset(out, verify=True)


def test_distractors_are_background_and_told_apart_in_the_instance_image(cluttered: Dataset) -> None:
    assert cluttered.manifest["generator"]["distractors"]["max_count"] == 4
    seen_any = False
    for scene in cluttered:
        names = scene.info["distractors"]
        assert len(names) == 4 and all(n not in NAMES for n in names)
        img = scene.instance_image
        assert img.min() >= -2 - (len(names) - 1)
        on_distractor = img.reshape(-1)[scene.pixel_index] <= -2
        seen_any |= bool(on_distractor.any())
        # The network's labels: distractor points are background, like the bin.
        assert np.all(scene.class_id[on_distractor] == 0) and np.all(scene.instance_id[on_distractor] == -1)
        assert np.all(scene.visibility[on_distractor] == 0)
        # Parts keep consecutive ids and their own classes.
        parts = scene.instance_id >= 0
        np.testing.assert_array_equal(scene.class_id[parts], scene.inst_class[scene.instance_id[parts]])
        assert scene.num_instances == len(scene.inst_visible_pixels)
    assert seen_any, "no distractor in view in either scene"


def test_a_configuration_without_distractors_makes_the_scenes_it_made_before(tmp_path: Path) -> None:
    objects = load_scene_objects(NAMES)
    generate_dataset(tmp_path / "none", objects, _config(None), n_scenes=1, base_seed=3)
    generate_dataset(tmp_path / "zero", objects, _config(DistractorConfig(0, 0)), n_scenes=1, base_seed=3)
    a, b = load_dataset(tmp_path / "none")[0], load_dataset(tmp_path / "zero")[0]
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.inst_t, b.inst_t)


def test_procedural_clutter_never_shows_a_class_face() -> None:
    brick = load_scene_objects(["brick"])
    rng = np.random.default_rng(0)
    want = sorted_extents(brick[0].vertices)
    assert shares_a_face(want, want, 0.01) and shares_a_face([0.062, 0.041, 0.09], want, 0.2)
    assert not shares_a_face([0.12, 0.09, 0.025], want, 0.2)
    for kind in ("carton", "tile", "rod", "ball"):
        for _ in range(10):
            obj = clutter_object(kind, rng, brick, 0.2)
            assert not shares_a_face(sorted_extents(obj.vertices), want, 0.2)
    twin = SceneObject.from_mesh("twin", trimesh.creation.box(extents=(0.1, 0.08, 0.04)))
    with pytest.raises(ValueError, match="no ball unlike"):
        # Every ball of 3-7 cm has a face within 100 % of one of a 4-10 cm box's.
        clutter_object("ball", rng, [twin], 1.0)
    with pytest.raises(ValueError, match="clutter kind"):
        clutter_object("anvil", rng)


def _one_box_frame(baseline: float) -> tuple[DepthRenderer, np.ndarray, np.ndarray, np.ndarray]:
    renderer = DepthRenderer(KINECT_V2_DEPTH, look_down_pose(0.8), BIN, max_part_diameter_m=0.1, nthreads=1)
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.8 - 0.03  # on the floor, in the camera frame
    frame = renderer.render([(box.vertices, box.faces)], T[None], shadow_baseline_m=baseline)
    return renderer, frame.depth, frame.instance, frame.shadow


def test_the_projector_shadow_falls_beside_a_part_on_the_side_away_from_the_projector() -> None:
    _, _, _, none = _one_box_frame(0.0)
    assert not none.any()
    _, depth, instance, shadow = _one_box_frame(0.05)
    assert shadow.any() and np.all(depth[shadow] > 0)
    assert np.all(instance[shadow] == -1), "the box's own top is lit"
    part_u = np.nonzero(instance == 0)[1]
    shadow_u = np.nonzero(shadow)[1]
    # The projector sits at +x: the floor it cannot light lies at smaller u than the box.
    assert shadow_u.max() <= part_u.max() and np.median(shadow_u) < part_u.min()
    # A 6 cm box 74 cm from a 5 cm baseline shades about 0.05 * 0.06 / 0.74 m of floor: ~4 mm, 2 px.
    rows = np.unique(np.nonzero(shadow)[0])
    widths = [int(shadow[r].sum()) for r in rows]
    assert 1 <= np.median(widths) <= 4


def test_flying_pixels_holes_and_disparity_steps_do_what_they_model() -> None:
    _, depth, instance, shadow = _one_box_frame(0.05)
    rng = np.random.default_rng(1)
    base = NoiseConfig(sigma_base_m=0.0, sigma_quadratic_m=0.0, edge_dropout=0.0, pixel_dropout=0.0)

    fly = apply_depth_noise(depth, rng, NoiseConfig(**{**base.to_dict(), "flying_pixels": 1.0}))
    near, far = depth[instance == 0].min(), depth[(instance == -1) & (depth > 0)].max()
    moved = (fly != depth) & (depth > 0)
    assert moved.any() and np.all((fly[moved] >= near - 1e-6) & (fly[moved] <= far + 1e-6))

    surfaces = instance == 0
    holes = apply_depth_noise(
        depth, rng, NoiseConfig(**{**base.to_dict(), "hole_fraction": 0.2}), surfaces=surfaces
    )
    lost = (holes == 0) & (depth > 0)
    assert not lost[~surfaces].any()
    assert lost[surfaces].mean() == pytest.approx(0.2, abs=0.02)

    steps = NoiseConfig(**{**base.to_dict(), "shadow_baseline_m": 0.05, "disparity_step_px": 0.5})
    q = apply_depth_noise(depth, rng, steps, shadow=shadow, fx=KINECT_V2_DEPTH.fx)
    assert not (q[shadow] > 0).any()
    levels = np.unique(q[(q > 0) & (instance == -1)]).astype(np.float64)
    assert len(levels) > 5
    # Neighbouring levels lie one disparity step apart: dz = z^2 * step / (fx * b) (17.5 mm at 0.8 m).
    mid = (levels[1:] + levels[:-1]) / 2
    np.testing.assert_allclose(np.diff(levels), mid**2 * 0.5 / (KINECT_V2_DEPTH.fx * 0.05), rtol=0.05)
    with pytest.raises(ValueError, match="focal length"):
        apply_depth_noise(depth, rng, steps)
    with pytest.raises(ValueError, match="baseline"):
        NoiseConfig(disparity_step_px=0.1)
    with pytest.raises(ValueError, match="flying_pixels"):
        NoiseConfig(flying_pixels=1.5)


def test_the_cell_preset_has_distractors_and_artefacts_and_the_cli_refuses_bad_counts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = apply_preset("cell", load_scene_objects(NAMES))
    assert config.distractors is not None and config.noise is not None and config.noise.artefacts
    assert GeneratorConfig.from_dict(config.to_dict()).distractors == config.distractors
    assert not apply_preset("hard", load_scene_objects(NAMES)).noise.artefacts  # type: ignore[union-attr]
    for bad, message in (
        ("5,2", "0 <= min <= max"),
        ("two", "MIN,MAX|2 comma-separated"),
        ("1.5,3", "whole"),
    ):
        code = main(["data", "generate", "--out", str(tmp_path / "x"), "--scenes", "1", "--objects", "brick",
                     "--distractors", bad, "--no-progress"])  # fmt: skip
        err = capsys.readouterr().err
        assert code == 2 and any(m in err for m in message.split("|")), err
        assert not (tmp_path / "x").exists()
