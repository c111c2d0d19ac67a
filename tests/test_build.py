"""Raw-dataset builders on tiny Pascal3D+ / ObjectNet3D / Pix3D downloads in the real layouts."""

import json
import math
import os
import zlib

import cv2
import numpy as np
import pytest
import scipy.io
from hypothesis import given, settings
from hypothesis import strategies as st

from pcjax import datasets
from pcjax.data import build
from pcjax.data import table as tables
from pcjax.data.build.__main__ import main as build_command
from tests.support.examples import examples

EMPTY = np.zeros((0, 0))  # MATLAB [] (how the datasets mark a missing value)
OBJECT_FIELDS = ("class", "view", "bbox", "truncated", "occluded", "difficult", "viewpoint", "cad_index", "anchors")


def anchors(*names):
    """Pascal3D+ anchors struct: one {location, status} struct per keypoint name."""
    return {name: {"location": np.array([[12.0, 34.0]]), "status": 1.0} for name in names}


def viewpoint(azimuth=EMPTY, elevation=EMPTY, theta=0.0, *, azimuth_coarse=0.0, elevation_coarse=0.0, distance=5.0):
    return {
        "azimuth": azimuth,
        "elevation": elevation,
        "azimuth_coarse": azimuth_coarse,
        "elevation_coarse": elevation_coarse,
        "theta": theta,
        "distance": distance,
        "focal": 1.0,
        "px": 250.0,
        "py": 187.0,
        "viewport": 2000.0,
    }


def mat_object(cls, bbox, vp, *, truncated=0, occluded=0, difficult=0, cad_index=1.0, keypoints=EMPTY):
    return {
        "class": cls,
        "view": "Frontal",
        "bbox": np.array([bbox], dtype=np.float64),
        "truncated": np.array([[truncated]], dtype=np.uint8),
        "occluded": np.array([[occluded]], dtype=np.uint8),
        "difficult": np.array([[difficult]], dtype=np.uint8),
        "viewpoint": vp,
        "cad_index": cad_index,
        "anchors": keypoints,
    }


def write_record(path, image_name, objects):
    """Annotation .mat as the datasets store it: record (1x1 struct) with a 1xN objects struct array."""
    array = np.zeros((1, len(objects)), dtype=[(name, object) for name in OBJECT_FIELDS])
    for index, obj in enumerate(objects):
        for name in OBJECT_FIELDS:
            array[0, index][name] = obj[name]
    record = {"filename": image_name, "database": "test", "imgsize": np.array([[80.0, 70.0, 3.0]]), "objects": array}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    scipy.io.savemat(path, {"record": record})


def write_image(path, height=70, width=80):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    image = np.random.default_rng(zlib.crc32(str(path).encode())).integers(0, 256, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), image)


@pytest.fixture
def pascal_root(tmp_path):
    """Pascal3D+ layout for classes car and chair: Images/, Annotations/, PASCAL/VOCdevkit/.../Main/."""
    root = tmp_path / "Pascal3D"
    vp_fine = viewpoint(30.5, 10.25, -3.5, azimuth_coarse=45.0, elevation_coarse=15.0, distance=5.5)
    images = {
        "car_imagenet/n001.JPEG": [
            mat_object("car", [10.7, 20.2, 50.9, 60.0], vp_fine, cad_index=2.0, keypoints=anchors("wheel", "light")),
            mat_object("chair", [1, 1, 9, 9], viewpoint(20.0, 5.0)),  # other class: skipped, index still counts
            mat_object("car", [5, 6, 40, 30], viewpoint(theta=2.0, azimuth_coarse=45.0, elevation_coarse=15.0)),
        ],
        "car_imagenet/n002.JPEG": [
            mat_object("car", [3, 4, 20, 20], viewpoint(0.0, 0.0, 0.0, distance=0.0), truncated=1),  # all zero
            mat_object("car", [3, 4, 20, 20], viewpoint(100.0, 90.0, 0.0), difficult=1, occluded=1),
        ],
        "chair_imagenet/n100.JPEG": [mat_object("chair", [2, 2, 30, 40], viewpoint(200.0, -20.0, 170.0))],
        "car_pascal/2008_000001.jpg": [
            mat_object("car", [1, 2, 80, 70], viewpoint(350.0, 5.0, 1.0, distance=EMPTY), keypoints=anchors("a"))
        ],
        "car_pascal/2008_000002.jpg": [mat_object("car", [7, 8, 17, 18], viewpoint(12.0, -3.0, 4.0))],
        "chair_pascal/2008_000003.jpg": [mat_object("chair", [7, 8, 17, 18], viewpoint(13.0, -4.0, 5.0))],
    }
    for relative, objects in images.items():
        folder, image = relative.split("/")
        write_image(root / "Images" / folder / image)
        write_record(str(root / "Annotations" / folder / (image.split(".")[0] + ".mat")), image, objects)
    main = root / "PASCAL" / "VOCdevkit" / "VOC2012" / "ImageSets" / "Main"
    os.makedirs(main)
    (main / "car_val.txt").write_text("2008_000001 -1\n2008_000005  1\n")
    (main / "chair_val.txt").write_text("2008_000001 -1\n2008_000005 -1\n")
    return root


def row_dicts(table):
    return [{name: table[name][i].item() for name in tables.COLUMNS} for i in range(tables.num_rows(table))]


def test_pascal3d_rows(pascal_root):
    table, report = build.build_pascal3d(pascal_root, classes=("car", "chair"))
    rows = row_dicts(table)
    key = [(r["source"], r["set"], r["cls_name"], r["im_name"], r["object"]) for r in rows]
    assert key == [
        ("imagenet", "train", "car", "n001", 0),
        ("imagenet", "train", "car", "n001", 2),
        ("imagenet", "train", "car", "n002", 0),
        ("imagenet", "train", "car", "n002", 1),
        ("imagenet", "train", "chair", "n100", 0),
        ("pascal", "train", "car", "2008_000002", 0),
        ("pascal", "train", "chair", "2008_000003", 0),
        ("pascal", "val", "car", "2008_000001", 0),
    ]
    assert report == {
        "dataset": "pascal3d",
        "strict": False,
        "images": 6,
        "images_skipped": {},
        "rows": 8,
        "dropped": {"no_viewpoint": 0},
        "kept_questionable": {
            "zero_viewpoint": 1,
            "empty_box": 0,
            "elevation_out_of_range": 0,
            "azimuth_out_of_range": 0,
            "inplane_rotation_out_of_range": 0,
        },
    }
    first = rows[0]
    # fine viewpoint wins over coarse; 1-based MATLAB box truncated as the reference does
    assert (first["azimuth"], first["elevation"], first["inplane_rotation"]) == (30.5, 10.25, -3.5)
    assert (first["left"], first["upper"], first["right"], first["lower"]) == (10.0, 20.0, 50.0, 60.0)
    assert first["cad_index"] == "2" and first["distance"] == 5.5 and first["has_keypoints"] == 1
    assert first["im_path"] == "Images/car_imagenet/n001.JPEG"
    # empty fine azimuth -> coarse viewpoint; empty anchors -> no keypoints
    assert (rows[1]["azimuth"], rows[1]["elevation"], rows[1]["inplane_rotation"]) == (45.0, 15.0, 2.0)
    assert rows[1]["has_keypoints"] == 0
    assert (rows[3]["difficult"], rows[3]["occluded"], rows[3]["elevation"]) == (1, 1, 90.0)
    assert math.isnan(rows[7]["distance"])
    assert tables.validate_images(table, pascal_root) == []


def test_pascal3d_selection_drops_difficult_and_elevation_90(pascal_root, tmp_path):
    table, _ = build.build_pascal3d(pascal_root, classes=("car", "chair"))
    out = tmp_path / "Pascal3D.csv"
    tables.write_table(out, table)
    back = tables.read_table(out, root=pascal_root)
    train = tables.select(back, split="train")
    assert list(train["im_name"]) == ["n001", "n001", "n002", "n100", "2008_000002", "2008_000003"]
    val = tables.select(back, split="val")
    assert list(val["im_name"]) == ["2008_000001"]


def test_pascal3d_zero_viewpoint_is_kept_by_default_and_dropped_when_strict(pascal_root, tmp_path):
    """The reference's all-zero test compares the text of MATLAB doubles ("0.0") with "0": it keeps these rows."""
    table, report = build.build_pascal3d(pascal_root, classes=("car", "chair"))
    zero = [r for r in row_dicts(table) if r["im_name"] == "n002" and r["object"] == 0]
    assert len(zero) == 1 and (zero[0]["azimuth"], zero[0]["elevation"], zero[0]["inplane_rotation"]) == (0, 0, 0)
    assert report["kept_questionable"]["zero_viewpoint"] == 1 and "zero_viewpoint" not in report["dropped"]
    tables.write_table(tmp_path / "P.csv", table)
    assert "n002" in tables.select(tables.read_table(tmp_path / "P.csv"), split="train")["im_name"]
    strict_table, strict = build.build_pascal3d(pascal_root, classes=("car", "chair"), strict=True)
    assert [(r["im_name"], r["object"]) for r in row_dicts(strict_table)].count(("n002", 0)) == 0
    assert strict["dropped"]["zero_viewpoint"] == 1 and strict["kept_questionable"] == {}
    assert (strict["strict"], strict["rows"]) == (True, report["rows"] - 1)


def test_matlab_empty_boxes_and_out_of_range_angles_are_kept_by_default_dropped_when_strict(objectnet_root, tmp_path):
    objects = [
        mat_object("bed", [20.2, 5, 20.9, 40], viewpoint(10.0, 5.0, 0.0)),  # truncates to right == left
        mat_object("bed", [1, 40.5, 30, 12], viewpoint(10.0, 5.0, 0.0)),  # lower < upper
        mat_object("bed", [1, 2, 30, 40], viewpoint(10.0, 95.0, 0.0)),
        mat_object("bed", [1, 2, 30, 40], viewpoint(400.0, 5.0, 0.0)),
        mat_object("bed", [1, 2, 30, 40], viewpoint(10.0, 5.0, -200.0)),
        mat_object("bed", [1, 2, 30, 40], viewpoint(0.0, 0.0, 0.0)),  # only Pascal3D+ has the all-zero rule
    ]
    write_record(str(objectnet_root / "Annotations" / "n04.mat"), "n04.JPEG", objects)
    table, report = build.build_objectnet3d(objectnet_root)
    test_rows = table["set"] == "test"
    assert table["object"][test_rows].tolist() == [0, 1, 2, 3, 4, 5]
    assert tables.boxes_of(table)[test_rows][:2].tolist() == [[20.0, 5.0, 20.0, 40.0], [1.0, 40.0, 30.0, 12.0]]
    assert report["kept_questionable"] == {
        "empty_box": 2,
        "elevation_out_of_range": 1,
        "azimuth_out_of_range": 1,
        "inplane_rotation_out_of_range": 1,
    }
    tables.write_table(tmp_path / "O.csv", table)
    rows, dropped = tables.select_with_counts(tables.read_table(tmp_path / "O.csv"), split="all")
    assert dropped == {"empty_box": 2, "elevation_out_of_range": 1}
    assert rows["object"][rows["set"] == "test"].tolist() == [3, 4, 5]
    strict_table, strict = build.build_objectnet3d(objectnet_root, strict=True)
    assert strict_table["object"][strict_table["set"] == "test"].tolist() == [5]
    assert strict["dropped"] == {"no_viewpoint": 0, **report["kept_questionable"]}
    assert strict["rows"] == report["rows"] - 5


def test_pascal3d_coarse_fallback_when_fine_fields_are_absent(tmp_path):
    """Some records have no fine azimuth/elevation fields at all: fall back to the coarse ones."""
    root = tmp_path / "P"
    vp = {"azimuth_coarse": 75.0, "elevation_coarse": 30.0, "theta": -8.0, "distance": 3.0}
    write_image(root / "Images" / "car_imagenet" / "x.JPEG")
    write_record(str(root / "Annotations" / "car_imagenet" / "x.mat"), "x.JPEG", [mat_object("car", [1, 1, 5, 5], vp)])
    os.makedirs(root / "Images" / "car_pascal")
    main = root / "PASCAL" / "VOCdevkit" / "VOC2012" / "ImageSets" / "Main"
    os.makedirs(main)
    (main / "car_val.txt").write_text("")
    table, report = build.build_pascal3d(root, classes=("car",))
    assert tables.angles_of(table).tolist() == [[75.0, 30.0, -8.0]]
    assert report["rows"] == 1


def test_pascal3d_errors_name_the_file(pascal_root):
    os.remove(pascal_root / "Annotations" / "car_pascal" / "2008_000002.mat")
    with pytest.raises(build.BuildError, match=r"car_pascal.2008_000002.mat: annotation of image .* is missing"):
        build.build_pascal3d(pascal_root, classes=("car", "chair"))
    with pytest.raises(build.BuildError, match=r"boat_imagenet: cannot list images"):
        build.build_pascal3d(pascal_root, classes=("boat",))


def test_bad_fields_are_errors_naming_file_and_object(tmp_path):
    root = tmp_path / "O"
    (root / "Image_sets").mkdir(parents=True)
    for subset in build.OBJECTNET3D_SUBSETS:
        (root / "Image_sets" / f"{subset}.txt").write_text("a\n" if subset == "train" else "")
    obj = mat_object("bed", [1, 2, 3, 4], viewpoint(1.0, 2.0, 3.0))
    obj["bbox"] = np.array([[1.0, 2.0, 3.0]])
    write_record(str(root / "Annotations" / "a.mat"), "a.JPEG", [obj])
    with pytest.raises(build.BuildError, match=r"a.mat: object 0: bbox must hold 4 finite numbers"):
        build.build_objectnet3d(root)
    obj = mat_object("bed", [1, 2, 3, 4], viewpoint(1.0, 2.0, 3.0))
    obj["difficult"] = EMPTY
    write_record(str(root / "Annotations" / "a.mat"), "a.JPEG", [obj])
    with pytest.raises(build.BuildError, match=r"a.mat: object 0: field 'difficult' must be an integer scalar"):
        build.build_objectnet3d(root)


@pytest.mark.parametrize("content", [b"x", b"not a MATLAB file " * 10])
def test_unreadable_annotation_names_the_file(objectnet_root, content):
    (objectnet_root / "Annotations" / "n03.mat").write_bytes(content)
    with pytest.raises(build.BuildError, match=r"n03.mat: cannot read MATLAB annotation"):
        build.build_objectnet3d(objectnet_root)


@pytest.fixture
def objectnet_root(tmp_path):
    root = tmp_path / "ObjectNet3D"
    (root / "Image_sets").mkdir(parents=True)
    (root / "Image_sets" / "train.txt").write_text("n01\nn02\n")
    (root / "Image_sets" / "val.txt").write_text("n03\n")
    (root / "Image_sets" / "test.txt").write_text("n04\n")
    kp = np.zeros((1, 1), dtype=[("location", object), ("status", object)])
    kp[0, 0]["location"], kp[0, 0]["status"] = np.array([[1.0, 2.0]]), 1.0
    annotations = {
        "n01": [
            mat_object("bed", [4.9, 5, 60, 50], viewpoint(-30.0, 12.0, -10.0, distance=2.5), keypoints=kp),
            mat_object("sofa", [1, 1, 30, 30], viewpoint(170.0, 0.0, 0.0), truncated=1),
        ],
        # n02 has no annotation file: skipped, as the reference does
        "n03": [mat_object("knife", [2, 3, 20, 30], viewpoint(theta=5.0, azimuth_coarse=-90.0, elevation_coarse=-5.0))],
        "n04": [],
    }
    for name, objects in annotations.items():
        write_image(root / "Images" / f"{name}.JPEG")
        write_record(str(root / "Annotations" / f"{name}.mat"), f"{name}.JPEG", objects)
    return root


def test_objectnet3d_rows_and_azimuth_wrap(objectnet_root):
    table, report = build.build_objectnet3d(objectnet_root)
    rows = row_dicts(table)
    assert [(r["source"], r["set"], r["cls_name"], r["im_name"], r["object"]) for r in rows] == [
        ("object3d", "train", "bed", "n01", 0),
        ("object3d", "train", "sofa", "n01", 1),
        ("object3d", "val", "knife", "n03", 0),
    ]
    assert (report["images"], report["images_skipped"], report["rows"]) == (4, {"missing_annotation": 1}, 3)
    assert report["dropped"] == {"no_viewpoint": 0} and set(report["kept_questionable"].values()) == {0}
    assert (rows[0]["azimuth"], rows[0]["elevation"], rows[0]["inplane_rotation"]) == (-30.0, 12.0, -10.0)
    assert (rows[0]["left"], rows[0]["right"], rows[0]["has_keypoints"]) == (4.0, 60.0, 1)
    assert rows[2]["has_keypoints"] == 0 and rows[2]["azimuth"] == -90.0  # coarse fallback
    assert rows[0]["im_path"] == "Images/n01.JPEG"
    train = tables.select(table, split="train")
    assert train["azimuth"].tolist() == [330.0, 170.0]
    assert tables.num_rows(tables.select(table, split="val")) == 0  # the knife has no keypoints


PIX3D_ENTRY = {
    "img": "img/bed/0001.png",
    "category": "bed",
    "img_size": [80, 70],
    "2d_keypoints": [],
    "mask": "mask/bed/0001.png",
    "img_source": "ikea",
    "model": "model/bed/IKEA_MALM_2/model.obj",
    "model_raw": "model/bed/IKEA_MALM_2/malm_bed_2_obj0_object.obj",
    "model_source": "ikea",
    "3d_keypoints": "model/bed/IKEA_MALM_2/3d_keypoints.txt",
    "voxel": "model/bed/IKEA_MALM_2/voxel.mat",
    "rot_mat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
    "trans_mat": [0, 0, 2.5],
    "focal_length": 35.0,
    "cam_position": [1.0, 1.0, -1.0],
    "inplane_rotation": 0.1,
    "truncated": False,
    "occluded": False,
    "slightly_occluded": False,
    "bbox": [3, 4, 60, 65],
}

# (cam_position, final azimuth): each of the reference's quadrant cases, with x' = -x
PIX3D_QUADRANTS = [
    ([1.0, 0.0, 0.0], 270.0),  # z = 0, x' <= 0 -> 90
    ([-2.0, 0.0, 0.0], 90.0),  # z = 0, x' > 0 -> 270
    ([1.0, 0.0, -0.0], 270.0),  # z = -0 counts as 0
    ([1.0, 0.0, -1.0], 315.0),  # x' <= 0, z < 0 -> atan(x'/z) = 45
    ([0.0, 0.0, -2.0], 0.0),  # x' = 0, z < 0 -> 0
    ([-1.0, 0.0, -1.0], 45.0),  # x' > 0, z < 0 -> 360 - 45
    ([1.0, 0.0, 1.0], 225.0),  # z > 0, x' < 0 -> 180 - 45
    ([-1.0, 0.0, 1.0], 135.0),  # z > 0, x' > 0 -> 180 + 45
]


@pytest.mark.parametrize(("cam_position", "azimuth"), PIX3D_QUADRANTS)
def test_pix3d_azimuth_quadrant_cases(cam_position, azimuth):
    got, elevation = build.pix3d_azimuth_elevation(cam_position)
    assert got == pytest.approx(azimuth, abs=1e-9) and elevation == 0.0


@settings(max_examples=examples(200), deadline=None)
@given(
    st.floats(-10, 10).filter(lambda v: abs(v) > 1e-6),
    st.floats(-10, 10),
    st.floats(-10, 10).filter(lambda v: abs(v) > 1e-6),
)
def test_pix3d_angles_match_atan2(x, y, z):
    """Independent form of the quadrant rules: azimuth = atan2(-x, -z) mod 360, elevation = atan2(y, |(x, z)|)."""
    azimuth, elevation = build.pix3d_azimuth_elevation([x, y, z])
    expected = math.degrees(math.atan2(-x, -z)) % 360.0
    assert 0.0 <= azimuth < 360.0
    assert abs((azimuth - expected + 180.0) % 360.0 - 180.0) < 1e-9
    assert elevation == pytest.approx(math.degrees(math.atan(y / math.hypot(x, z))), abs=1e-9)


@pytest.fixture
def pix3d_root(tmp_path):
    root = tmp_path / "Pix3D"
    entries = []
    for index, (flags, cam) in enumerate(
        [
            ((False, False, False), [1.0, 1.0, -1.0]),
            ((True, False, True), [-1.0, -0.5, 1.0]),
            ((False, True, False), [0.0, 2.0, 0.0]),
        ]
    ):
        entry = dict(PIX3D_ENTRY, img=f"img/bed/{index:04d}.png", cam_position=cam, inplane_rotation=0.1 * (index - 1))
        entry["truncated"], entry["occluded"], entry["slightly_occluded"] = flags
        entries.append(entry)
        write_image(root / entry["img"])
    root.joinpath("pix3d.json").write_text(json.dumps(entries))
    return root


def test_pix3d_rows(pix3d_root):
    table, report = build.build_pix3d(pix3d_root)
    rows = row_dicts(table)
    assert (report["images"], report["rows"], report["dropped"]) == (3, 3, {})
    first = rows[0]
    assert (first["source"], first["set"], first["cls_name"], first["im_name"]) == (
        "ikea",
        "val",
        "bed",
        "img/bed/0000.png",
    )
    assert first["cad_index"] == "model/bed/IKEA_MALM_2/model.obj" and first["im_path"] == "img/bed/0000.png"
    assert first["azimuth"] == pytest.approx(315.0)
    assert first["elevation"] == pytest.approx(math.degrees(math.atan(1 / math.sqrt(2))))
    assert first["inplane_rotation"] == pytest.approx(-math.degrees(-0.1))
    assert (first["left"], first["upper"], first["right"], first["lower"]) == (3.0, 4.0, 60.0, 65.0)
    assert (first["object"], first["difficult"], first["has_keypoints"], first["distance"]) == (0, 0, 1, 0.0)
    assert [(r["truncated"], r["occluded"]) for r in rows] == [(0, 0), (1, 1), (0, 1)]  # occluded |= slightly
    assert rows[1]["azimuth"] == pytest.approx(135.0) and rows[1]["elevation"] < 0
    assert rows[2]["elevation"] == 90.0  # camera straight above: dropped by select like the reference's e = 90
    assert list(tables.select(table, split="val")["im_name"]) == ["img/bed/0000.png"]
    assert tables.validate_images(table, pix3d_root) == []


def test_pix3d_errors_name_the_entry(pix3d_root):
    entries = json.loads(pix3d_root.joinpath("pix3d.json").read_text())
    del entries[1]["cam_position"]
    pix3d_root.joinpath("pix3d.json").write_text(json.dumps(entries))
    with pytest.raises(build.BuildError, match=r"pix3d.json: entry 1 \(img/bed/0001.png\): missing key 'cam_position'"):
        build.build_pix3d(pix3d_root)
    pix3d_root.joinpath("pix3d.json").write_text("{not json")
    with pytest.raises(build.BuildError, match="pix3d.json: cannot read"):
        build.build_pix3d(pix3d_root)


def test_pix3d_questionable_rows_are_kept_by_default_and_dropped_when_strict(pix3d_root):
    entries = json.loads(pix3d_root.joinpath("pix3d.json").read_text())
    entries[0]["bbox"] = [50, 4, 50, 65]
    entries[1]["inplane_rotation"] = 4.0  # -229 degrees: outside [-180, 180]
    pix3d_root.joinpath("pix3d.json").write_text(json.dumps(entries))
    table, report = build.build_pix3d(pix3d_root)
    assert tables.num_rows(table) == 3
    assert report == {
        "dataset": "pix3d",
        "strict": False,
        "images": 3,
        "images_skipped": {},
        "rows": 3,
        "dropped": {},
        "kept_questionable": {
            "empty_box": 1,
            "elevation_out_of_range": 0,
            "azimuth_out_of_range": 0,
            "inplane_rotation_out_of_range": 1,
        },
    }
    strict_table, strict = build.build_pix3d(pix3d_root, strict=True)
    assert list(strict_table["im_name"]) == ["img/bed/0002.png"]
    assert strict["dropped"] == report["kept_questionable"] and strict["rows"] == 1


def test_progress_is_reported_per_image(objectnet_root):
    calls = []
    build.build_objectnet3d(objectnet_root, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_command_line_writes_a_valid_table(pix3d_root, objectnet_root, tmp_path, capsys):
    assert build_command(["pix3d", str(pix3d_root), "--check-images"]) == 0
    written = tables.read_table(pix3d_root / "Pix3D.csv", root=pix3d_root)
    assert tables.num_rows(written) == 3
    out = tmp_path / "out" / "o3d.csv"
    assert build_command(["objectnet3d", str(objectnet_root), "--out", str(out)]) == 0
    assert list(tables.read_table(out)["cls_name"]) == ["bed", "sofa", "knife"]
    captured = capsys.readouterr()
    assert "images/s" in captured.err
    assert "images 4 (skipped: missing_annotation 1), rows 3; dropped: no_viewpoint 0" in captured.out
    os.remove(objectnet_root / "Images" / "n03.JPEG")
    assert build_command(["objectnet3d", str(objectnet_root), "--out", str(out), "--check-images"]) == 1
    assert "row 3 (line 4): image" in capsys.readouterr().err
    assert build_command(["pix3d", str(tmp_path / "absent")]) == 1
    assert "pix3d.json: cannot read" in capsys.readouterr().err


def test_command_line_prints_the_counts_and_writes_them_beside_the_table(pix3d_root, tmp_path, capsys):
    entries = json.loads(pix3d_root.joinpath("pix3d.json").read_text())
    entries[0]["bbox"] = [50, 4, 50, 65]
    pix3d_root.joinpath("pix3d.json").write_text(json.dumps(entries))
    assert build_command(["pix3d", str(pix3d_root)]) == 0
    out = capsys.readouterr().out
    assert "rows 3" in out and "kept but questionable: empty_box 1, elevation_out_of_range 0" in out
    report = json.loads((pix3d_root / "Pix3D.build.json").read_text())
    assert report == build.build_pix3d(pix3d_root)[1]
    assert str(pix3d_root / "Pix3D.build.json") in out
    csv_path = tmp_path / "strict" / "p.csv"
    assert build_command(["pix3d", str(pix3d_root), "--strict", "--out", str(csv_path)]) == 0
    out = capsys.readouterr().out
    assert "rows 2" in out and "dropped: empty_box 1" in out
    report = json.loads((tmp_path / "strict" / "p.build.json").read_text())
    assert (report["strict"], report["rows"], report["dropped"]["empty_box"]) == (True, 2, 1)
    assert sorted(os.listdir(tmp_path / "strict")) == ["p.build.json", "p.csv"]  # no temporary files left


# ------------------------------------------------------------------------------- what goes wrong, via the command


def _run_build(*args):
    """`python -m pcjax.data.build ARGS` as a subprocess: (exit status, stdout, stderr)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "pcjax.data.build", *map(str, args)], capture_output=True, text=True)
    return done.returncode, done.stdout, done.stderr


def _one_line_error(code, err, *fragments):
    """Exit 1, no traceback, and the last line of stderr (progress lines come before it) the only error line."""
    lines = err.splitlines()
    assert code == 1 and "Traceback" not in err and [line for line in lines if "error" in line] == lines[-1:], err
    assert lines[-1].startswith("error: "), err
    for fragment in fragments:
        assert fragment in lines[-1], err


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"cam_position": [float("nan"), 1.0, 1.0]}, "column 'azimuth' is not finite: nan"),
        ({"inplane_rotation": float("inf")}, "column 'inplane_rotation' is not finite: -inf"),
        ({"img": "../../etc/passwd"}, "im_path escapes the dataset root: '../../etc/passwd'"),
    ],
)
def test_the_builder_refuses_rows_its_reader_would_refuse_naming_the_entry(pix3d_root, change, fragment):
    entries = json.loads(pix3d_root.joinpath("pix3d.json").read_text().replace("NaN", "null"))
    entries[1].update(change)
    pix3d_root.joinpath("pix3d.json").write_text(json.dumps(entries))
    code, out, err = _run_build("pix3d", pix3d_root)  # -m: the error class is the builders' (it was a traceback)
    _one_line_error(code, err, f"pix3d.json: entry 1 ({entries[1]['img']}): {fragment}")
    assert not (pix3d_root / "Pix3D.csv").exists() and out == ""


def test_a_number_finite_only_in_float64_is_refused_by_builder_and_reader_alike(pix3d_root, tmp_path):
    entries = json.loads(pix3d_root.joinpath("pix3d.json").read_text())
    entries[2]["bbox"] = [0, 0, 1e39, 60]
    pix3d_root.joinpath("pix3d.json").write_text(json.dumps(entries))
    with pytest.raises(build.BuildError, match=r"entry 2 \(img/bed/0002.png\): column 'right' is out of range"):
        build.build_pix3d(pix3d_root)


def test_an_unwritable_out_is_one_line(pix3d_root, tmp_path):
    (tmp_path / "file").write_text("")
    code, _, err = _run_build("pix3d", pix3d_root, "--out", tmp_path / "file" / "Pix3D.csv")  # was a traceback
    _one_line_error(code, err, f"{tmp_path / 'file'}", "cannot write the table")


def test_an_out_that_is_the_raw_annotations_is_refused_before_building(pix3d_root, tmp_path):
    before = pix3d_root.joinpath("pix3d.json").read_bytes()
    link = tmp_path / "table.csv"
    link.symlink_to(pix3d_root / "pix3d.json")
    for out in (pix3d_root / "pix3d.json", link):
        code, _, err = _run_build("pix3d", pix3d_root, "--out", out)
        _one_line_error(code, err, f"--out {out} is the input (raw download) {pix3d_root / 'pix3d.json'}")
    assert pix3d_root.joinpath("pix3d.json").read_bytes() == before


# ----------------------------------------------------------------------------------------------
# A raw dataset is one registry entry


def build_toy(root, *, strict=False, progress=None):
    """The builder of the toy download: toy.json, a list of {"image", "class", "set", "azimuth", "box"} objects;
    objects without a class are dropped (no_class)."""
    with open(os.path.join(root, "toy.json"), encoding="utf-8") as handle:
        objects = json.load(handle)
    collector = build.Collector("toy", strict, len(objects), progress)
    for index, obj in enumerate(objects):
        if obj["class"] is None:
            collector.drop("no_class")
        else:
            left, upper, right, lower = obj["box"]
            row = tables.table_row(
                source="toy", set=obj["set"], cls_name=obj["class"], im_name=obj["image"], cad_index="0",
                azimuth=obj["azimuth"], elevation=10.0, inplane_rotation=0.0, left=left, upper=upper, right=right,
                lower=lower, distance=0.0, im_path=obj["image"],
            )  # fmt: skip
            collector.add(row, f"toy.json: object {index}")
        collector.image_done()
    return collector.result()


TOY = datasets.Dataset(
    "toy",
    "Toy.csv",
    classes=lambda table: ("cube", "ball"),
    train_rows=lambda table, *, shot=None, seed=0: tables.select(table, split="train", exclude=("ball",)),
    builder=datasets.Builder(
        f"{__name__}:build_toy", inputs=("toy.json",), questionable=("empty_box",), always_dropped=("no_class",)
    ),
)


def test_a_toy_raw_dataset_registered_as_one_entry_builds_and_reads_through_the_registry(tmp_path, monkeypatch):
    monkeypatch.setitem(datasets.DATASETS, "toy", TOY)  # no other file knows about it
    raw = tmp_path / "raw"
    raw.mkdir()
    objects = [
        {"image": "a.jpg", "class": "ball", "set": "train", "azimuth": 10.0, "box": [1, 1, 9, 9]},
        {"image": "b.jpg", "class": "cube", "set": "train", "azimuth": 20.0, "box": [1, 1, 9, 9]},
        {"image": "c.jpg", "class": "cube", "set": "val", "azimuth": 30.0, "box": [5, 5, 5, 9]},  # empty: questionable
        {"image": "d.jpg", "class": None, "set": "val", "azimuth": 40.0, "box": [1, 1, 9, 9]},
        {"image": "e.jpg", "class": "ball", "set": "val", "azimuth": 50.0, "box": [1, 1, 9, 9]},
    ]
    (raw / "toy.json").write_text(json.dumps(objects))
    for name in "abcde":
        cv2.imwrite(str(raw / f"{name}.jpg"), np.zeros((12, 12, 3), np.uint8))
    assert build_command(["toy", str(raw)]) == 0  # python -m pcjax.data.build toy RAW: the choice is the registry's
    report = json.loads((raw / "Toy.build.json").read_text())
    assert report["dropped"] == {"no_class": 1} and report["kept_questionable"] == {"empty_box": 1}
    assert build_command(["toy", str(raw), "--out", str(raw / "toy.json")]) == 1  # its inputs are protected
    assert json.loads((raw / "toy.json").read_text()) == objects

    entry, table_path, root = datasets.resolve("toy", str(raw))  # --dataset toy --data-root RAW
    table = tables.read_table(table_path, root=root)
    assert entry is TOY and datasets.class_order(entry, table) == ("cube", "ball")
    assert list(datasets.training_rows(entry, table)["im_name"]) == ["b.jpg"]
    assert list(datasets.testing_rows(entry, table)["im_name"]) == ["e.jpg"]  # the empty box is never evaluated
    assert build_command(["toy", str(raw), "--strict", "--out", str(tmp_path / "strict.csv")]) == 0
    assert list(tables.read_table(tmp_path / "strict.csv")["im_name"]) == ["a.jpg", "b.jpg", "e.jpg"]
