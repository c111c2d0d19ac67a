"""The procedural classes (pcjax.data.procedural): the canonical-frame rule at random poses, the renderer against a
ray caster on their meshes, the symmetry measure, the base/novel split and the dataset entry."""

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcjax import datasets, euler_to_matrix
from pcjax.data import procedural, synthetic
from pcjax.data import render as rendering
from pcjax.data import table as tables
from pcjax.data.synthetic.__main__ import main as synthetic_command
from tests.support.examples import examples
from tests.support.render_check import assert_renders_like_ray_casting, mirror_invariant

CLASSES = 10  # generate(0, 10): 8 base, 2 novel; a few seconds
KEPT, REJECTED = procedural.generate(0, CLASSES)

instances = st.tuples(st.integers(0, CLASSES - 1), st.integers(0, procedural.INSTANCES - 1))
poses = st.tuples(st.floats(0.0, 359.99), st.floats(-30.0, 65.0), st.floats(-180.0, 179.99)).map(np.array)


def _plate_front_face(shape_mesh):
    """Index of the face plate's front face: the plate is the last part, its front face the one facing −y."""
    start, stop = shape_mesh.part_faces[-1]
    return start + int(np.argmin(shape_mesh.normals[start:stop, 1]))


def _ground_faces(shape_mesh):
    """Faces lying in the lowest plane z = min z, facing down."""
    low = shape_mesh.vertices[:, 2].min()
    return np.flatnonzero((shape_mesh.normals[:, 2] < -1 + 1e-9) & (np.abs(shape_mesh.centres[:, 2] - low) < 1e-9))


def test_generator_is_seeded_and_names_base_then_novel():
    again, _ = procedural.generate.__wrapped__(0, CLASSES)
    assert [c.template for c in again] == [c.template for c in KEPT]
    other, _ = procedural.generate(1, CLASSES)
    assert [c.template for c in other] != [c.template for c in KEPT]
    names = [c.name for c in KEPT]
    assert names == [f"b{k:03d}" for k in range(8)] + ["n000", "n001"]
    assert [procedural.is_novel(n) for n in names] == [False] * 8 + [True] * 2
    structures = {
        (c.template.section, c.template.base, c.template.top, c.template.sides, c.template.rear) for c in KEPT
    }
    assert len(structures) == CLASSES  # every class has its own part structure
    assert procedural.novel_count(100) == 20 and procedural.novel_count(1) == 0 and procedural.novel_count(2) == 1


def test_instances_are_distinct_and_deterministic():
    template = KEPT[3].template
    meshes = [procedural.instance_mesh(template, k) for k in range(procedural.INSTANCES)]
    for a in range(len(meshes)):
        for b in range(a + 1, len(meshes)):
            assert meshes[a].vertices.shape != meshes[b].vertices.shape or not np.allclose(
                meshes[a].vertices, meshes[b].vertices, atol=1e-3
            )
    sizes, colours = procedural.instance_parameters(template, 4)
    assert (sizes, colours) == procedural.instance_parameters(template, 4)
    with pytest.raises(ValueError, match="instance must be in"):
        procedural.instance_parameters(template, procedural.INSTANCES)


@pytest.mark.parametrize("index", range(CLASSES))
def test_meshes_are_normalised_and_mirror_symmetric(index):
    for instance in (0, 7):
        shape_mesh = procedural.instance_mesh(KEPT[index].template, instance)
        np.testing.assert_allclose(np.linalg.norm(shape_mesh.vertices, axis=1).max(), 1.0, rtol=1e-12)
        assert mirror_invariant(shape_mesh)


@settings(max_examples=examples(40), deadline=None)
@given(which=instances, angles=poses, distance=st.floats(2.5, 8.0))
def test_canonical_frame_rule_at_random_poses(which, angles, distance):
    """Front: the face plate stands out of the body furthest towards −y, centred on the mirror plane, and its front
    face is seen exactly when the camera is in front of it. Up: the object rests on its lowest plane, which is seen
    only from below it."""
    shape_mesh = procedural.instance_mesh(KEPT[which[0]].template, which[1])
    plate = _plate_front_face(shape_mesh)
    np.testing.assert_allclose(shape_mesh.normals[plate], [0.0, -1.0, 0.0], atol=1e-12)
    plate_y = shape_mesh.centres[plate, 1]
    plate_vertices = shape_mesh.vertices[shape_mesh.faces[plate]]
    assert abs(plate_vertices[:, 0].max() + plate_vertices[:, 0].min()) < 1e-9  # centred on x = 0
    body = shape_mesh.vertices[: shape_mesh.part_vertex_starts[1]]  # the body is part 0
    assert plate_y < body[:, 1].min() - 1e-6  # stands out of the body's front wall
    camera = rendering.camera_centre(angles[0], angles[1], distance)
    cosines = rendering.face_cosines(shape_mesh, camera)
    assert (cosines[plate] > 0) == (camera[1] < plate_y)
    ground = _ground_faces(shape_mesh)
    assert len(ground)
    low = shape_mesh.vertices[:, 2].min()
    assert np.all((cosines[ground] > 0) == (camera[2] < low))
    # the label's rotation takes the object's up axis to the image's up direction rotated by the in-plane angle
    rotation = np.asarray(euler_to_matrix(angles), dtype=np.float64)
    up_on_screen = rotation @ [0.0, 0.0, 1.0]
    e, i = math.radians(angles[1]), math.radians(angles[2])
    np.testing.assert_allclose(up_on_screen[:2], math.cos(e) * np.array([-math.sin(i), math.cos(i)]), atol=1e-5)


@pytest.mark.parametrize("index", [0, 4, 9])
def test_painter_order_matches_ray_casting(index):
    rng = np.random.default_rng(index)
    size, scale = 96, 0.95
    for instance in (1, 10):
        shape_mesh = procedural.instance_mesh(KEPT[index].template, instance)
        angles = np.array([rng.uniform(0, 360), rng.uniform(-80, 85), rng.uniform(-180, 180)])
        distance = rng.uniform(1.6, 8.0)
        image, mask = rendering.render_mesh(shape_mesh, angles, size=size, scale=scale, distance=distance)
        assert_renders_like_ray_casting(shape_mesh, image, mask, angles, scale=scale, distance=distance)


def test_euler_from_matrix_inverts_the_rotation():
    rng = np.random.default_rng(3)
    angles = np.stack([rng.uniform(0, 360, 200), rng.uniform(-89.5, 89.5, 200), rng.uniform(-180, 180, 200)], 1)
    for pose in angles:
        back = procedural.euler_from_matrix(np.asarray(euler_to_matrix(pose), dtype=np.float64))
        np.testing.assert_allclose(np.asarray(euler_to_matrix(back)), np.asarray(euler_to_matrix(pose)), atol=1e-5)
        np.testing.assert_allclose(back, pose, atol=1e-3)


def test_symmetry_measure_flags_symmetric_objects_and_keeps_only_asymmetric_classes(monkeypatch):
    # an untinted square prism is exactly symmetric under quarter turns about z (the light is fixed in the camera)
    monkeypatch.setattr(rendering, "_TINTS", dict.fromkeys(rendering._TINTS, (0.0, 0.0, 0.0)))
    prism = rendering.assemble([rendering.box(-0.5, 0.5, -0.5, 0.5, 0.0, 1.3, (200, 80, 40))], symmetric=True, name="p")
    scores = procedural.symmetry_score(prism, poses=6)
    assert max(scores["z90"], scores["z180"], scores["z270"]) < 0.5 and scores["x180"] > 3.0, scores
    monkeypatch.undo()
    car = procedural.symmetry_score(rendering.mesh("car"), poses=16)
    assert car["z180"] < procedural.MIN_SYMMETRY_SCORE  # the nearly 180°-symmetric hand-made car is rejected
    for kept in KEPT:
        assert kept.min_symmetry >= procedural.MIN_SYMMETRY_SCORE
        assert {name for name, _ in kept.symmetry} == {f"{a}{int(d)}" for a, d in procedural.SYMMETRY_ROTATIONS}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("procedural")
    path = procedural.build_dataset(root, images=160, classes=CLASSES, size=48)
    return root, tables.read_table(path)


def test_split_keeps_novel_classes_and_held_out_instances_out_of_training(dataset):
    _, table = dataset
    entry = datasets.DATASETS["procedural"]
    instance = table["cad_index"].astype(int) - 1
    novel = np.array([procedural.is_novel(c) for c in table["cls_name"]])
    assert novel.any() and (~novel).any()
    assert np.all(table["set"][novel] == "val")
    assert np.all((table["set"][~novel] == "train") == (instance[~novel] < procedural.TRAIN_INSTANCES))
    train = datasets.training_rows(entry, table)
    assert not any(procedural.is_novel(c) for c in train["cls_name"])
    assert np.all(train["cad_index"].astype(int) - 1 < procedural.TRAIN_INSTANCES)
    groups = entry.eval_groups(table)
    assert set(groups) == {"base", "novel"}
    assert all(procedural.is_novel(c) for c in groups["novel"]["cls_name"])
    assert not any(procedural.is_novel(c) for c in groups["base"]["cls_name"])
    assert np.all(groups["base"]["cad_index"].astype(int) - 1 >= procedural.TRAIN_INSTANCES)
    trained = {(c, k) for c, k in zip(train["cls_name"], train["cad_index"], strict=True)}
    validated = {(c, k) for c, k in zip(groups["base"]["cls_name"], groups["base"]["cad_index"], strict=True)}
    assert not trained & validated  # validation instances are instances training never saw
    assert tables.num_rows(train) + sum(tables.num_rows(g) for g in groups.values()) == tables.num_rows(table)


def test_dataset_rows_describe_their_images(dataset):
    root, table = dataset
    source = procedural.scene_source(KEPT)
    for k in (0, 17, 101):
        image, box, scene = synthetic.render_sample(0, k, 48, source)
        assert table["cls_name"][k] == scene["shape"] and table["cad_index"][k] == str(scene["variant"] + 1)
        np.testing.assert_allclose(tables.angles_of(table)[k], scene["angles"])
        assert tuple(tables.boxes_of(table)[k].astype(int)) == box
        assert (root / table["im_path"][k]).is_file()


def test_worker_processes_give_the_same_classes_and_bytes(dataset, tmp_path):
    root, _ = dataset
    kept, rejected = procedural.generate.__wrapped__(0, CLASSES, 2)
    assert [c.template for c in kept] == [c.template for c in KEPT] and rejected == REJECTED
    assert [c.symmetry for c in kept] == [c.symmetry for c in KEPT]
    seen = []
    path = procedural.build_dataset(
        tmp_path / "parallel", images=160, classes=CLASSES, size=48, workers=2, progress=lambda d, t: seen.append(d)
    )
    assert (tmp_path / "parallel" / "annotations.csv").read_bytes() == (root / "annotations.csv").read_bytes()
    for name in sorted(os.listdir(root / "images"))[::23]:
        assert (tmp_path / "parallel" / "images" / name).read_bytes() == (root / "images" / name).read_bytes()
    assert seen[-1] == 160 and path.endswith("annotations.csv")


def test_command_line_builds_the_procedural_set(dataset, tmp_path, capsys):
    root, table = dataset
    out = tmp_path / "cli"
    args = [str(out), "--images", "20", "--seed", "0", "--procedural", str(CLASSES), "--size", "48"]
    assert synthetic_command(args) == 0
    assert capsys.readouterr().out.strip() == os.path.join(out, "annotations.csv")
    built = tables.read_table(out / "annotations.csv")
    first = tables.rows_take(table, np.arange(20))  # image k depends only on (seed, classes, k)
    for column in tables.COLUMNS:
        assert np.array_equal(built[column], first[column]), column
