"""Annotation tables: CSV round trip, every validation error, the reference's selections, image checks."""

import csv
import os

import cv2
import numpy as np
import pytest

from pcjax import datasets
from pcjax.data import table as tables


def random_table(rng, n, *, classes=("car", "chair", "bed"), sets=("train", "val"), source="pascal"):
    """Valid table of n rows with random values (floats with many digits, to test exact round trips)."""
    left = rng.uniform(0, 100, n)
    upper = rng.uniform(0, 100, n)
    return tables.table_row(
        source=np.array([source] * n),
        set=rng.choice(np.array(sets), n),
        cls_name=rng.choice(np.array(classes), n),
        im_name=np.array([f"im_{i:04d}" for i in range(n)]),
        object=rng.integers(0, 5, n),
        cad_index=np.array([str(v) for v in rng.integers(1, 10, n)]),
        truncated=rng.integers(0, 2, n),
        occluded=rng.integers(0, 2, n),
        difficult=rng.integers(0, 2, n),
        azimuth=rng.uniform(0, 360, n),
        elevation=rng.uniform(-90, 90, n),
        inplane_rotation=rng.uniform(-180, 180, n),
        left=left,
        upper=upper,
        right=left + rng.uniform(1, 50, n),
        lower=upper + rng.uniform(1, 50, n),
        has_keypoints=rng.integers(0, 2, n),
        distance=rng.uniform(1, 10, n),
        im_path=np.array([f"Images/dir/im_{i:04d}.jpg" for i in range(n)]),
    )


def write_csv(path, header, rows):
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


def valid_record(**changes):
    """CSV cell texts of a valid row, with `changes` (texts) applied."""
    row = tables.table_row(
        source="pascal",
        set="val",
        cls_name="car",
        im_name="2008_000001",
        cad_index=3,
        azimuth=30.5,
        elevation=10,
        inplane_rotation=-5,
        left=10,
        upper=20,
        right=50,
        lower=60,
        distance=4.2,
        im_path="Images/car_pascal/2008_000001.jpg",
    )
    return {**{name: str(value) for name, value in row.items()}, **changes}


def test_write_read_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    table = random_table(rng, 40)
    path = tmp_path / "t.csv"
    tables.write_table(path, table)
    back = tables.read_table(path)
    assert set(back) == set(tables.COLUMNS)
    for name in tables.COLUMNS:
        assert back[name].dtype.kind == {"U": "U", "i": "i", "f": "f"}[table[name].dtype.kind], name
        np.testing.assert_array_equal(back[name], table[name], err_msg=name)
    with open(path) as handle:
        assert handle.readline().strip().split(",") == list(tables.COLUMNS)


def test_accessors_and_rows_take():
    rng = np.random.default_rng(2)
    table = random_table(rng, 10)
    angles, boxes = tables.angles_of(table), tables.boxes_of(table)
    assert angles.shape == (10, 3) and boxes.shape == (10, 4)
    np.testing.assert_array_equal(angles[:, 1], table["elevation"])
    np.testing.assert_array_equal(boxes[:, 2], table["right"])
    sub = tables.rows_take(table, [7, 2])
    assert tables.num_rows(sub) == 2
    np.testing.assert_array_equal(tables.angles_of(sub), angles[[7, 2]])
    assert list(sub["im_name"]) == ["im_0007", "im_0002"]


def test_write_is_atomic_and_leaves_no_temp_file(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "t.csv"
    tables.write_table(path, random_table(rng, 5))
    before = path.read_bytes()
    broken = random_table(rng, 5)
    broken["azimuth"] = broken["azimuth"][:3]
    with pytest.raises(tables.TableError, match="azimuth"):
        tables.write_table(path, broken)
    missing = random_table(rng, 5)
    del missing["distance"]
    with pytest.raises(tables.TableError, match="distance"):
        tables.write_table(path, missing)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["t.csv"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # a normal file, not a private temp file


def test_reads_a_header_with_byte_order_mark(tmp_path):
    path = tmp_path / "bom.csv"
    write_csv(path, tables.COLUMNS, [[valid_record()[c] for c in tables.COLUMNS]])
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert tables.read_table(path)["source"].tolist() == ["pascal"]


def test_reads_reference_style_cells(tmp_path):
    """Pix3D's reference CSV writes flags as True/False and model paths as cad_index; blank distance is NaN."""
    path = tmp_path / "pix3d.csv"
    record = valid_record(truncated="True", occluded="False", cad_index="model/bed/IKEA_MALM_2/model.obj", distance="")
    write_csv(path, ["extra", *tables.COLUMNS], [["x", *(record[c] for c in tables.COLUMNS)]])
    table = tables.read_table(path)
    assert table["truncated"][0] == 1 and table["occluded"][0] == 0
    assert table["cad_index"][0] == "model/bed/IKEA_MALM_2/model.obj"
    assert np.isnan(table["distance"][0])


BAD_CELLS = [
    ({"azimuth": "north"}, "'azimuth' is not a number"),
    ({"elevation": ""}, "'elevation' is not a number"),
    ({"inplane_rotation": "nan"}, "'inplane_rotation' is not finite"),
    ({"left": "1O"}, "'left' is not a number"),
    ({"lower": "abc"}, "'lower' is not a number"),
    ({"truncated": "maybe"}, "'truncated' is not an integer"),
    ({"difficult": "0.5"}, "'difficult' is not an integer"),
    ({"right": "inf"}, "'right' is not finite"),
    ({"azimuth": "-inf"}, "'azimuth' is not finite"),
    ({"azimuth": "1e39"}, r"'azimuth' is out of range \(beyond float32's ±3.4e38\): '1e39'"),  # inf as float32
    ({"lower": "-3.5e38"}, "'lower' is out of range"),
    ({"distance": "inf"}, "'distance' is not finite"),  # an empty distance is unknown, an infinite one wrong
    ({"im_path": "/data/Images/a.jpg"}, "must be relative"),
    ({"im_path": "C:/data/a.jpg"}, "must be relative"),
    ({"im_path": "Images/../../etc/passwd"}, "escapes the dataset root"),
    ({"im_path": "..\\secret.jpg"}, "escapes the dataset root"),
    ({"im_path": ""}, "empty im_path"),
]


@pytest.mark.parametrize(("changes", "message"), BAD_CELLS)
def test_bad_cells_name_file_row_and_line(tmp_path, changes, message):
    path = tmp_path / "bad.csv"
    rows = [[valid_record()[c] for c in tables.COLUMNS] for _ in range(3)]
    rows.append([valid_record(**changes)[c] for c in tables.COLUMNS])
    write_csv(path, tables.COLUMNS, rows)
    with pytest.raises(tables.TableError, match=message) as info:
        tables.read_table(path)
    assert f"{path}: row 4 (line 5)" in str(info.value)


def test_short_row_names_the_missing_value(tmp_path):
    path = tmp_path / "short.csv"
    write_csv(path, tables.COLUMNS, [[valid_record()[c] for c in tables.COLUMNS], ["pascal", "val"]])
    with pytest.raises(tables.TableError, match=r"row 2 \(line 3\): missing value for column 'cls_name'"):
        tables.read_table(path)


def test_missing_columns_name_the_file_and_the_columns(tmp_path):
    path = tmp_path / "cols.csv"
    header = [c for c in tables.COLUMNS if c not in ("azimuth", "im_path")]
    write_csv(path, header, [[valid_record()[c] for c in header]])
    with pytest.raises(
        tables.TableError, match=r"cols.csv: line 1 \(header\): missing columns \['azimuth', 'im_path'\]"
    ):
        tables.read_table(path)


def test_missing_file_and_missing_root(tmp_path):
    with pytest.raises(tables.TableError, match="nope.csv: cannot open"):
        tables.read_table(tmp_path / "nope.csv")
    path = tmp_path / "ok.csv"
    write_csv(path, tables.COLUMNS, [[valid_record()[c] for c in tables.COLUMNS]])
    assert tables.num_rows(tables.read_table(path, root=tmp_path)) == 1
    with pytest.raises(tables.TableError, match="is not a folder"):
        tables.read_table(path, root=tmp_path / "absent")


# Rows the reference's tables hold although training cannot use all of them: read_table accepts them
REFERENCE_ROWS = [
    {"azimuth": "0.0", "elevation": "0.0", "inplane_rotation": "0.0"},  # Pascal3D+ all-zero viewpoint
    {"right": "10"},  # right == left
    {"right": "5"},  # right < left
    {"lower": "19"},  # lower < upper
    {"azimuth": "361"},
    {"azimuth": "-400"},
    {"elevation": "90.5"},
    {"elevation": "-91"},
    {"inplane_rotation": "181"},
]


@pytest.mark.parametrize("changes", REFERENCE_ROWS)
def test_read_table_accepts_rows_the_reference_keeps(tmp_path, changes):
    path = tmp_path / "reference.csv"
    write_csv(path, tables.COLUMNS, [[valid_record(**changes)[c] for c in tables.COLUMNS]])
    table = tables.read_table(path)
    for name, text in changes.items():
        assert table[name].tolist() == [float(text)], name


def test_table_row_fills_defaults_and_rejects_unknown_or_missing_columns():
    required = {name: valid_record()[name] for name in tables.COLUMNS if name not in tables.ROW_DEFAULTS}
    row = tables.table_row(**required)
    assert list(row) == list(tables.COLUMNS)
    assert {name: row[name] for name in tables.ROW_DEFAULTS} == {
        "object": 0,
        "truncated": 0,
        "occluded": 0,
        "difficult": 0,
        "has_keypoints": 1,
    }
    assert tables.table_row(**required, difficult=1)["difficult"] == 1
    with pytest.raises(TypeError, match=r"unknown columns \['colour'\]"):
        tables.table_row(**required, colour="red")
    without = {name: value for name, value in required.items() if name not in ("azimuth", "im_path")}
    with pytest.raises(TypeError, match=r"missing columns \['azimuth', 'im_path'\]"):
        tables.table_row(**without)


# ----------------------------------------------------------------------------------------------
# Selections, against a plain per-row reading of the reference's filters


def reference_rows(table, split, classes=None, exclude=None):
    """Row indices the reference's dataset keeps, one row at a time."""
    keep = []
    for i in range(tables.num_rows(table)):
        if table["elevation"][i] == 90 or table["difficult"][i] != 0:
            continue
        if split == "train" and table["set"][i] != "train":
            continue
        if split == "val" and not (
            table["set"][i] == "val"
            and table["truncated"][i] == 0
            and table["occluded"][i] == 0
            and table["has_keypoints"][i] == 1
        ):
            continue
        if classes is not None and table["cls_name"][i] not in classes:
            continue
        if exclude is not None and table["cls_name"][i] in exclude:
            continue
        keep.append(i)
    return keep


@pytest.mark.parametrize("split", ["train", "val", "all"])
def test_select_matches_reference_filters(split):
    rng = np.random.default_rng(4)
    table = random_table(rng, 1500)
    table["elevation"][rng.choice(1500, 150, replace=False)] = 90.0
    for kwargs in ({}, {"classes": ["car", "bed"]}, {"exclude": ["chair"]}):
        chosen = tables.select(table, split=split, **kwargs)
        expected = reference_rows(table, split, **kwargs)
        assert len(expected) > 10
        np.testing.assert_array_equal(chosen["im_name"], table["im_name"][expected])
    selected = tables.select(table, split=split)
    assert (selected["difficult"] == 0).all() and (selected["elevation"] != 90).all()


def test_select_drops_empty_boxes_and_unencodable_elevations_and_counts_them():
    rng = np.random.default_rng(10)
    table = random_table(rng, 200)
    table["difficult"][:] = 0
    table["right"][:5] = table["left"][:5]  # empty boxes
    table["lower"][5:8] = table["upper"][5:8] - 1.0
    table["elevation"][8:12] = [90.5, -91.0, 120.0, -90.0 - 1e-3]  # outside the 12 elevation bins
    table["elevation"][12:14] = [90.0 - 1e-9, -90.0]  # edges: usable (90.0 - 1e-9 is not the reference's 90)
    table["right"][8] = table["left"][8]  # both problems: counted once, as an empty box
    table["azimuth"][14:16] = [400.0, -380.0]  # periodic: kept
    table["inplane_rotation"][16] = 200.0
    rows, dropped = tables.select_with_counts(table, split="all")
    assert dropped == {"empty_box": 9, "elevation_out_of_range": 3}
    np.testing.assert_array_equal(rows["im_name"], table["im_name"][12:])
    np.testing.assert_array_equal(tables.select(table, split="all")["im_name"], rows["im_name"])
    train, dropped_train = tables.select_with_counts(table, split="train")
    usable_train = table["set"][12:] == "train"
    np.testing.assert_array_equal(train["im_name"], table["im_name"][12:][usable_train])
    assert sum(dropped_train.values()) == int((table["set"][:12] == "train").sum())
    table["cls_name"][:14] = "pen"  # 2 usable pen rows: k-shot samples from the usable rows only
    few = tables.select(table, split="all", shot=2, seed=0)
    assert list(few["im_name"][few["cls_name"] == "pen"]) == list(table["im_name"][12:14])
    with pytest.raises(ValueError, match="'pen' has 2 selectable rows"):
        tables.select(table, split="all", shot=3)


def test_select_rejects_unknown_split():
    with pytest.raises(ValueError, match="split"):
        tables.select(random_table(np.random.default_rng(0), 3), split="test")


def test_objectnet3d_azimuth_is_wrapped_only_for_object3d_rows():
    rng = np.random.default_rng(5)
    table = random_table(rng, 50, source="object3d")
    table["difficult"][:] = 0
    table["elevation"] = rng.uniform(-80, 80, 50)
    table["azimuth"] = rng.uniform(-180, 180, 50)
    table["source"][:10] = "pascal"
    chosen = tables.select(table, split="all")
    expected = np.where(np.arange(50) < 10, table["azimuth"], (360.0 + table["azimuth"]) % 360.0)
    np.testing.assert_allclose(chosen["azimuth"], expected, rtol=0, atol=1e-12)
    assert (chosen["azimuth"][10:] >= 0).all() and (chosen["azimuth"][10:] < 360).all()


def test_k_shot_is_deterministic_per_class_and_seed():
    rng = np.random.default_rng(6)
    table = random_table(rng, 400, classes=("car", "chair", "bed", "pen"))
    first = tables.select(table, split="train", shot=5, seed=11)
    again = tables.select(table, split="train", shot=5, seed=11)
    other = tables.select(table, split="train", shot=5, seed=12)
    np.testing.assert_array_equal(first["im_name"], again["im_name"])
    assert list(first["im_name"]) != list(other["im_name"])
    names, counts = np.unique(first["cls_name"], return_counts=True)
    assert list(names) == ["bed", "car", "chair", "pen"] and (counts == 5).all()
    pool = set(table["im_name"][reference_rows(table, "train")])
    assert set(first["im_name"]) <= pool and len(set(first["im_name"])) == 20
    with pytest.raises(ValueError, match="fewer than shot=1000"):
        tables.select(table, split="train", shot=1000)


def test_zero_and_few_shot_helpers():
    rng = np.random.default_rng(7)
    classes = ("car", "sofa", "bed", "knife", "pen")
    table = random_table(rng, 600, classes=classes, source="object3d")
    train = tables.zero_shot_train(table)
    novel = set(tables.OBJECTNET3D_NOVEL_CLASSES)
    assert set(train["cls_name"]) == {"car", "sofa"}
    assert set(tables.zero_shot_eval(table)["cls_name"]) == {"bed", "knife", "pen"}
    assert (tables.zero_shot_eval(table)["set"] == "val").all()
    few = tables.few_shot_train(table, shot=3, seed=0)
    assert tables.num_rows(few) == 15 and set(few["cls_name"]) == set(classes)
    assert tables.objectnet3d_base_classes(table) == ("car", "sofa")
    order = tables.objectnet3d_classes(table)
    assert order[:2] == ("car", "sofa") and set(order[2:]) == novel and len(order) == 22


def test_class_lists():
    assert len(tables.PASCAL3D_CLASSES) == 12 and len(set(tables.PASCAL3D_CLASSES)) == 12
    assert len(tables.PIX3D_CLASSES) == 9 and len(set(tables.PIX3D_CLASSES)) == 9
    assert len(set(tables.OBJECTNET3D_NOVEL_CLASSES)) == 20
    assert datasets.DATASETS["pix3d"].classes(None) == tables.PIX3D_CLASSES  # the registry names each class list
    assert datasets.DATASETS["pascal3d"].classes(None) == tables.PASCAL3D_CLASSES
    assert datasets.DATASETS["objectnet3d"].classes is tables.objectnet3d_classes


# ----------------------------------------------------------------------------------------------
# Image checks


@pytest.mark.parametrize(("suffix", "shape"), [(".jpg", (37, 53, 3)), (".png", (41, 29, 3)), (".jpg", (23, 31))])
def test_image_size_reads_headers_like_cv2(tmp_path, suffix, shape):
    rng = np.random.default_rng(8)
    path = str(tmp_path / f"im{suffix}")
    assert cv2.imwrite(path, rng.integers(0, 256, shape, dtype=np.uint8))
    assert tables.image_size(path) == cv2.imread(path, cv2.IMREAD_UNCHANGED).shape[:2]


def test_image_size_of_other_and_broken_files(tmp_path):
    bmp = str(tmp_path / "im.bmp")
    cv2.imwrite(bmp, np.full((9, 14, 3), 7, np.uint8))
    assert tables.image_size(bmp) == (9, 14)
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8\xff\xe0\x00")
    assert tables.image_size(broken) is None
    assert tables.image_size(tmp_path / "absent.jpg") is None


def test_validate_images_reports_missing_images_and_outside_boxes(tmp_path):
    rng = np.random.default_rng(9)
    os.makedirs(tmp_path / "Images")
    cv2.imwrite(str(tmp_path / "Images" / "a.jpg"), rng.integers(0, 256, (40, 60, 3), dtype=np.uint8))
    table = tables.from_columns(
        {
            **{name: [valid_record()[name]] * 4 for name in tables.STRING_COLUMNS},
            **{name: [0] * 4 for name in tables.INT_COLUMNS},
            **{name: [0.0] * 4 for name in ("azimuth", "elevation", "inplane_rotation", "distance")},
            "left": [0.0, 10.0, -1.0, 0.0],
            "upper": [0.0, 5.0, 0.0, 0.0],
            "right": [60.0, 61.0, 20.0, 10.0],
            "lower": [40.0, 20.0, 20.0, 10.0],
            "im_path": ["Images/a.jpg", "Images/a.jpg", "Images/a.jpg", "Images/b.jpg"],
        }
    )
    problems = tables.validate_images(table, tmp_path, "ann.csv")
    assert len(problems) == 3
    assert problems[0].startswith("ann.csv: row 2 (line 3): box (10, 5, 61, 20) outside image 'Images/a.jpg'")
    assert "width 60 and height 40" in problems[0]
    assert problems[1].startswith("ann.csv: row 3 (line 4): box (-1, 0, 20, 20) outside")
    assert problems[2].startswith("ann.csv: row 4 (line 5): image") and "missing or unreadable" in problems[2]


def test_line_numbers_follow_multiline_cells_and_blank_lines(tmp_path):
    path = tmp_path / "lines.csv"
    rows = [
        [valid_record(im_name="two\nlines")[c] for c in tables.COLUMNS],
        [],
        [valid_record(azimuth="x")[c] for c in tables.COLUMNS],
    ]
    write_csv(path, tables.COLUMNS, rows)
    with pytest.raises(tables.TableError, match=r"lines.csv: row 2 \(line 5\): column 'azimuth' is not a number"):
        tables.read_table(path)


def test_non_utf8_table_names_the_file_and_the_line(tmp_path):
    path = tmp_path / "latin1.csv"
    rows = [[valid_record()[c] for c in tables.COLUMNS], [valid_record(cls_name="caf\xe9")[c] for c in tables.COLUMNS]]
    with open(path, "w", newline="", encoding="latin-1") as handle:
        writer = csv.writer(handle)
        writer.writerow(tables.COLUMNS)
        writer.writerows(rows)
    with pytest.raises(tables.TableError, match=r"latin1.csv: line 3: not UTF-8 text \(byte 0xe9 at column 15\)"):
        tables.read_table(path)


def test_duplicate_header_columns_are_refused(tmp_path):
    path = tmp_path / "dup.csv"
    header = [*tables.COLUMNS, "azimuth"]
    write_csv(path, header, [[valid_record()[c] for c in header]])
    with pytest.raises(tables.TableError, match=r"dup.csv: line 1 \(header\): column 'azimuth' appears twice"):
        tables.read_table(path)


def test_rows_longer_than_the_header_are_refused(tmp_path):
    path = tmp_path / "long.csv"
    rows = [[valid_record()[c] for c in tables.COLUMNS]] * 2
    write_csv(path, tables.COLUMNS, [rows[0], [*rows[1], "stray"]])
    with pytest.raises(tables.TableError, match=r"long.csv: row 2 \(line 3\): 20 values, the header has 19 columns"):
        tables.read_table(path)


def test_check_images_names_rows_by_image_and_object_and_counts_by_reason(tmp_path):
    rng = np.random.default_rng(9)
    os.makedirs(tmp_path / "Images")
    cv2.imwrite(str(tmp_path / "Images" / "a.jpg"), rng.integers(0, 256, (40, 60, 3), dtype=np.uint8))
    table = tables.from_columns(
        {
            **{name: [valid_record()[name]] * 4 for name in tables.STRING_COLUMNS},
            **{name: [0] * 4 for name in tables.INT_COLUMNS},
            **{name: [0.0] * 4 for name in ("azimuth", "elevation", "inplane_rotation", "distance")},
            "object": [0, 1, 2, 0],
            "left": [0.0, 10.0, -1.0, 0.0],
            "upper": [0.0, 5.0, 0.0, 0.0],
            "right": [60.0, 61.0, 20.0, 10.0],
            "lower": [40.0, 20.0, 20.0, 10.0],
            "im_name": ["a", "a", "a", "b"],
            "im_path": ["Images/a.jpg", "Images/a.jpg", "Images/a.jpg", "Images/b.jpg"],
        }
    )
    check = tables.check_images(table, tmp_path, "ann.csv")
    assert check.usable.tolist() == [True, False, False, False]
    assert check.counts == {"missing_image": 1, "box_outside_image": 2}
    assert check.problems[0].startswith("ann.csv: image 'a' object 1: box (10, 5, 61, 20) outside image 'Images/a.jpg'")
    assert (
        check.problems[2].startswith("ann.csv: image 'b' object 0: image")
        and "missing or unreadable" in check.problems[2]
    )
    assert tables.num_rows(tables.rows_take(table, check.usable)) == 1
    assert tables.check_images(tables.rows_take(table, check.usable), tmp_path).problems == []
