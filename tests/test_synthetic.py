"""Synthetic renderer and dataset: camera model vs an independent implementation of docs/conventions.md
section 3, visibility vs a ray caster, recoverable poses, dataset table / files / determinism / atomic writes, the
command line."""

import math
import os

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pcjax
from pcjax.data import render as rendering
from pcjax.data import synthetic
from pcjax.data.synthetic.__main__ import main as synthetic_command
from pcjax.data.table import read_table, validate_images
from tests.support.examples import examples
from tests.support.render_check import (
    assert_renders_like_ray_casting,
    design_projection,
    mirror_invariant,
)

PSNR_JPEG_DB = 28.0  # stored JPEG (quality 90, 4:4:4) vs the rendered image; measured ≥ 31 dB

angles_strategy = st.tuples(st.floats(0.0, 359.99), st.floats(-89.0, 89.0), st.floats(-180.0, 180.0)).map(np.array)


# ----------------------------------------------------------------------------------------------
# Independent implementations of the camera model of docs/conventions.md section 3 (scipy rotations, homogeneous
# projection matrix)


@settings(max_examples=examples(50), deadline=None)
@given(
    angles=angles_strategy,
    distance=st.floats(1.5, 20.0),
    focal=st.floats(10.0, 3000.0),
    principal=st.tuples(st.floats(0.0, 500.0), st.floats(0.0, 500.0)),
    seed=st.integers(0, 2**31),
)
def test_projection_matches_the_camera_model(angles, distance, focal, principal, seed):
    points = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(7, 3)) / math.sqrt(3.0)
    pixels, depth = rendering.project(points, angles, focal=focal, distance=distance, principal_point=principal)
    expected = design_projection(points, angles, focal, distance, principal)
    np.testing.assert_allclose(pixels, expected, rtol=1e-9, atol=1e-7 * focal)
    assert np.all(depth > 0)


def test_projection_is_the_label_rotation_in_perspective():
    """Screen (x right, y up) of X is f·(R·X)_xy / (d − (R·X)_z) with R = pcjax.euler_to_matrix(labels)."""
    rng = np.random.default_rng(21)
    poses = np.stack([rng.uniform(0, 360, 64), rng.uniform(-89, 89, 64), rng.uniform(-180, 180, 64)], axis=1)
    distances = rng.uniform(1.5, 20.0, 64)
    points = rng.uniform(-0.5, 0.5, size=(64, 7, 3))
    rotations = np.asarray(pcjax.euler_to_matrix(poses), dtype=np.float64)  # (64, 3, 3), one batched call
    focal, principal = 300.0, (64.0, 40.0)
    for angles, distance, cloud, rotation in zip(poses, distances, points, rotations, strict=True):
        pixels, _ = rendering.project(cloud, angles, focal=focal, distance=distance, principal_point=principal)
        rotated = cloud @ rotation.T
        screen = focal * rotated[:, :2] / (distance - rotated[:, 2:3])
        expected = np.stack([principal[0] + screen[:, 0], principal[1] - screen[:, 1]], axis=1)
        np.testing.assert_allclose(pixels, expected, atol=1e-3)  # float32 rotation matrices


@settings(max_examples=examples(20), deadline=None)
@given(angles=angles_strategy, center=st.tuples(st.floats(20.0, 107.0), st.floats(20.0, 107.0)))
def test_object_origin_lands_on_the_principal_point(angles, center):
    pixels, _ = rendering.project(np.zeros((1, 3)), angles, focal=200.0, distance=4.0, principal_point=center)
    np.testing.assert_allclose(pixels[0], center, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Visibility: painter's algorithm vs an independent ray caster


@pytest.mark.parametrize("shape", synthetic.SHAPES)
def test_painter_order_matches_ray_casting(shape):
    rng = np.random.default_rng(sum(map(ord, shape)))
    size, scale = 96, 0.95
    for variant in range(rendering.NUM_VARIANTS):
        shape_mesh = rendering.mesh(shape, variant)
        angles = np.array([rng.uniform(0, 360), rng.uniform(-80, 85), rng.uniform(-180, 180)])
        distance = rng.uniform(1.6, 8.0)
        image, mask = rendering.render(shape, angles, size=size, scale=scale, distance=distance, variant=variant)
        assert_renders_like_ray_casting(shape_mesh, image, mask, angles, scale=scale, distance=distance)


# ----------------------------------------------------------------------------------------------
# Shapes and poses


def test_shape_catalogue():
    assert len(synthetic.SHAPES) >= 8 and len(set(synthetic.SHAPES)) == len(synthetic.SHAPES)
    assert set(synthetic.UNSEEN_CLASSES) < set(synthetic.SHAPES) and len(synthetic.UNSEEN_CLASSES) >= 2
    assert set(synthetic.MIRROR_SYMMETRIC) < set(synthetic.SHAPES)


@pytest.mark.parametrize("shape", synthetic.SHAPES)
def test_meshes_are_normalised_and_symmetric_exactly_when_declared(shape):
    for variant in range(rendering.NUM_VARIANTS):
        shape_mesh = rendering.mesh(shape, variant)
        np.testing.assert_allclose(np.linalg.norm(shape_mesh.vertices, axis=1).max(), 1.0, rtol=1e-12)
        low, high = shape_mesh.vertices.min(axis=0), shape_mesh.vertices.max(axis=0)
        np.testing.assert_allclose(low + high, 0.0, atol=1e-12)
        assert mirror_invariant(shape_mesh) == (shape in synthetic.MIRROR_SYMMETRIC)
    assert not np.allclose(rendering.mesh(shape, 1).vertices, rendering.mesh(shape, 2).vertices)


def test_same_pose_gives_identical_images():
    angles = np.array([123.4, 21.0, -7.5])
    background = synthetic.random_background(np.random.default_rng(3), 128)
    first = synthetic.render("car", angles, size=128, scale=0.8, center=(60.0, 70.0), background=background)
    second = synthetic.render("car", angles, size=128, scale=0.8, center=(60.0, 70.0), background=background)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    assert first[1].any() and not first[1].all()


@pytest.fixture(scope="module")
def distant_pose_pairs():
    """(8, 2, 3) random pose pairs whose rotations are 30° to 45° apart (pcjax.rotation_error_deg)."""
    rng = np.random.default_rng(31)
    first = np.stack([rng.uniform(0, 360, 256), rng.uniform(-30, 65, 256), rng.uniform(-180, 180, 256)], axis=-1)
    second = first + rng.uniform(-35, 35, (256, 3))
    second[:, 0] %= 360.0
    second[:, 2] = (second[:, 2] + 180.0) % 360.0 - 180.0
    error = np.asarray(pcjax.rotation_error_deg(first, second))
    keep = (error > 30.0) & (error < 45.0)
    return np.stack([first[keep], second[keep]], axis=1)[:8]


@pytest.mark.parametrize("shape", synthetic.SHAPES)
def test_poses_apart_give_different_images(shape, distant_pose_pairs):
    """Rotations 30° or more apart render differently (over 30 levels on > 10 % of the object; measured ≥ 32 %)."""
    assert len(distant_pose_pairs) == 8
    for a, b in distant_pose_pairs:
        image_a, mask_a = synthetic.render(shape, a, size=96)
        image_b, mask_b = synthetic.render(shape, b, size=96)
        union = mask_a | mask_b
        differs = np.abs(image_a.astype(int) - image_b.astype(int)).max(axis=-1) > 30
        assert differs[union].mean() > 0.1, (shape, a, b, differs[union].mean())


def test_render_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown shape"):
        synthetic.render("teapot", (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="background"):
        synthetic.render("car", (0.0, 0.0, 0.0), size=64, background=np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="distance"):
        synthetic.render("car", (0.0, 0.0, 0.0), distance=0.9)
    with pytest.raises(ValueError, match="empty mask"):
        rendering.mask_box(np.zeros((4, 4), bool))


def test_mask_box_is_tight_and_exclusive():
    mask = np.zeros((20, 30), bool)
    mask[4:9, 7:21] = True
    mask[12, 3] = True
    assert rendering.mask_box(mask) == (3, 4, 21, 13)


def test_scene_sampling_ranges():
    size = 128
    scenes = [synthetic.sample_scene(np.random.default_rng([5, k]), size) for k in range(3000)]
    angles = np.array([s["angles"] for s in scenes])
    assert np.all((angles[:, 0] >= 0) & (angles[:, 0] < 360))
    assert np.histogram(angles[:, 0], bins=8, range=(0, 360))[0].min() > 250  # ~375 each
    low, high = synthetic.ELEVATION_RANGE_DEG
    assert np.all((angles[:, 1] >= low) & (angles[:, 1] <= high)) and not np.any(angles[:, 1] == 90.0)
    assert np.all((angles[:, 2] >= -180) & (angles[:, 2] < 180))
    small = np.abs(angles[:, 2]) <= 30.0
    assert 0.7 < small.mean() < 0.9 and (np.abs(angles[:, 2]) > 90).mean() > 0.05
    assert {s["shape"] for s in scenes} == set(synthetic.SHAPES)
    for s in scenes:
        radius = s["scale"] * rendering.FILL_FRACTION * size
        for coordinate in s["center"]:
            assert radius + 1 <= coordinate <= size - 2 - radius


# ----------------------------------------------------------------------------------------------
# Dataset


def _files(root):
    return {
        os.path.relpath(os.path.join(folder, name), root): open(os.path.join(folder, name), "rb").read()
        for folder, _, names in os.walk(root)
        for name in names
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "set"
    path = synthetic.build_dataset(root, images=60, seed=7, size=64, val_fraction=0.3)
    return root, path


def test_dataset_table_is_valid_and_follows_the_split_rules(dataset):
    root, path = dataset
    assert path == os.path.join(root, "annotations.csv")
    table = read_table(path, root=root)
    assert validate_images(table, root, path) == []
    assert len(table["im_path"]) == 60
    assert set(table["source"]) == {"synthetic"} and set(table["cls_name"]) <= set(synthetic.SHAPES)
    for column, value in (("object", 1), ("truncated", 0), ("occluded", 0), ("difficult", 0), ("has_keypoints", 1)):
        assert np.all(table[column] == value), column
    unseen = np.isin(table["cls_name"], synthetic.UNSEEN_CLASSES)
    assert unseen.any() and np.all(table["set"][unseen] == "val")
    assert set(table["set"][~unseen]) == {"train", "val"}
    assert set(table["cad_index"]) <= {str(v + 1) for v in range(rendering.NUM_VARIANTS)}
    # Objects are fully inside: no box touches the border.
    assert np.all(table["left"] >= 1) and np.all(table["upper"] >= 1)
    assert np.all(table["right"] <= 63) and np.all(table["lower"] <= 63)


def test_dataset_rows_describe_their_images(dataset):
    root, path = dataset
    table = read_table(path)
    for k in range(0, 60, 7):
        scene = synthetic.sample_scene(np.random.default_rng([7, k]), 64)
        assert table["cls_name"][k] == scene["shape"] and table["cad_index"][k] == str(scene["variant"] + 1)
        np.testing.assert_array_equal(
            [table["azimuth"][k], table["elevation"][k], table["inplane_rotation"][k]], scene["angles"]
        )
        assert table["distance"][k] == scene["distance"]
        image, mask = synthetic.render(
            scene["shape"],
            scene["angles"],
            size=64,
            scale=scene["scale"],
            center=scene["center"],
            distance=scene["distance"],
            variant=scene["variant"],
        )
        box = (table["left"][k], table["upper"][k], table["right"][k], table["lower"][k])
        assert box == rendering.mask_box(mask)
        rendered, sample_box, _ = synthetic.render_sample(7, k, 64)
        assert tuple(sample_box) == box
        stored = cv2.cvtColor(cv2.imread(os.path.join(root, table["im_path"][k])), cv2.COLOR_BGR2RGB)
        error = stored.astype(float) - rendered.astype(float)
        assert 10 * np.log10(255**2 / np.mean(error**2)) > PSNR_JPEG_DB
        np.testing.assert_array_equal(rendered[mask], image[mask])  # the object is opaque over the clutter


def test_dataset_is_deterministic_by_seed(dataset, tmp_path):
    root, _ = dataset
    again = synthetic.build_dataset(tmp_path / "again", images=60, seed=7, size=64, val_fraction=0.3)
    assert _files(root) == _files(os.path.dirname(again))
    other = synthetic.build_dataset(tmp_path / "other", images=60, seed=8, size=64, val_fraction=0.3)
    assert open(other, "rb").read() != open(again, "rb").read()


def test_existing_output_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        synthetic.build_dataset(out, images=2, seed=0, size=32)
    assert os.listdir(out) == ["keep.txt"]
    synthetic.build_dataset(out, images=3, seed=0, size=32, overwrite=True)
    assert sorted(os.listdir(out)) == ["annotations.csv", "images"] and len(os.listdir(out / "images")) == 3
    assert sorted(os.listdir(tmp_path)) == ["out"]  # no temp or old folders left behind


def test_failure_leaves_no_partial_output(tmp_path, monkeypatch):
    real = synthetic.render_sample

    def failing(seed, index, size, *source):
        if index == 3:
            raise RuntimeError("disk on fire")
        return real(seed, index, size, *source)

    monkeypatch.setattr(synthetic, "render_sample", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        synthetic.build_dataset(tmp_path / "out", images=6, seed=0, size=32)
    assert os.listdir(tmp_path) == []


def test_build_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="images"):
        synthetic.build_dataset(tmp_path / "a", images=0, seed=0)
    with pytest.raises(ValueError, match="size"):
        synthetic.build_dataset(tmp_path / "c", images=2, seed=0, size=16)
    with pytest.raises(ValueError, match="val_fraction"):
        synthetic.build_dataset(tmp_path / "b", images=2, seed=0, val_fraction=1.5)


def test_command_line_writes_the_dataset_and_reports_progress(tmp_path, capsys):
    out = tmp_path / "cli"
    assert synthetic_command([str(out), "--images", "5", "--seed", "2", "--size", "48"]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == os.path.join(out, "annotations.csv")
    assert "5/5 images" in captured.err and "images/s" in captured.err and "ETA" in captured.err
    assert len(read_table(out / "annotations.csv")["im_path"]) == 5
    assert synthetic_command([str(out), "--images", "5", "--seed", "2"]) == 1  # exists: refused with a message
    assert "not empty" in capsys.readouterr().err
