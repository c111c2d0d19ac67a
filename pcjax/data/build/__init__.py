"""Annotation tables from the raw Pascal3D+, ObjectNet3D and Pix3D downloads (the reference's semantics).

    python -m pcjax.data.build DATASET RAW_ROOT [--out CSV] [--strict] [--check-images]   # pascal3d, objectnet3d, pix3d

Rows follow the reference's create_annotation scripts: one row per annotated object, degrees as the
datasets store them, `im_path` relative to RAW_ROOT. Difficult objects and elevation = 90 rows are kept
here and dropped by `pcjax.data.table.select`, as in the reference.

Like the reference, the builders also keep questionable rows (Pascal3D+ all-zero viewpoints, empty boxes,
angles outside the usual ranges: `tables.row_flags`) and count them; with strict=True (`--strict`) they drop
them instead. Objects without a viewpoint are always dropped (the reference stops with an error on them).
Each builder returns (table, report): the report counts images and rows, and the rows dropped or kept but
questionable per reason (`new_report`). The command line prints it and writes it as JSON beside the CSV
(`report_path`). The rules per dataset: docs/row_rules.md.

Boxes: Pascal3D+ and ObjectNet3D store 1-based MATLAB boxes [x1, y1, x2, y2] (x2, y2 inclusive). Like the
reference, we truncate them to integers and use them unchanged as (left, upper, right, lower) with
right/lower exclusive: right and lower are then exact, left and upper one pixel inside the object.
Pix3D boxes are copied unchanged. This keeps crops identical to the reference's.

scipy (scipy.io.loadmat) is needed for the MATLAB datasets; it is imported only here.
"""

import json
import math
import os

import numpy as np

from pcjax import datasets
from pcjax.data import table as tables
from pcjax.files import atomic_write_bytes


class BuildError(ValueError):
    """The raw dataset does not have the expected layout or content; the message names the file."""


# ----------------------------------------------------------------------------------------------
# MATLAB record access (scipy.io.loadmat with its defaults: structs are numpy records, every
# value an array of at least two dimensions)


def _load_record(path):
    """The `record` struct of a Pascal3D+ / ObjectNet3D annotation file, as a numpy record."""
    import scipy.io

    try:
        mat = scipy.io.loadmat(path)
    except (OSError, ValueError, NotImplementedError, scipy.io.matlab.MatReadError) as error:
        raise BuildError(f"{path}: cannot read MATLAB annotation: {error}") from error
    if "record" not in mat or mat["record"].size != 1:
        raise BuildError(f"{path}: no 1x1 'record' struct")
    return mat["record"].flat[0]


def _field(struct, name):
    """Value of field `name` of a numpy record, or None when the field is absent."""
    names = struct.dtype.names or ()
    return struct[name] if name in names else None


def _scalar(value):
    """Python scalar held by a one-element array, or None when missing or empty."""
    if value is None:
        return None
    array = np.asarray(value)
    if array.size != 1:
        return None
    item = array.flat[0]
    return item.item() if isinstance(item, np.generic) else item


def _substruct(value):
    """The 1x1 struct held by `value`, or None when missing, empty or not a struct."""
    if value is None or value.size == 0 or value.dtype.names is None:
        return None
    return value.flat[0]


def _text(value):
    item = _scalar(value)
    if isinstance(item, bytes):
        return item.decode()
    return "" if item is None else str(item)


def _index_text(value) -> str:
    """CAD index as text: integral numbers without a decimal point."""
    item = _scalar(value)
    if isinstance(item, float) and item.is_integer():
        return str(int(item))
    return "" if item is None else str(item)


def _flag(value, where: str, name: str) -> int:
    item = _scalar(value)
    if isinstance(item, (bool, int, float)) and float(item).is_integer():
        return int(item)
    raise BuildError(f"{where}: field {name!r} must be an integer scalar, got {item!r}")


def _viewpoint_angles(viewpoint):
    """(azimuth, elevation, theta) in degrees: fine azimuth/elevation, else the coarse ones; None if absent."""
    azimuth, elevation = _scalar(_field(viewpoint, "azimuth")), _scalar(_field(viewpoint, "elevation"))
    if azimuth is None or elevation is None:
        azimuth = _scalar(_field(viewpoint, "azimuth_coarse"))
        elevation = _scalar(_field(viewpoint, "elevation_coarse"))
    theta = _scalar(_field(viewpoint, "theta"))
    if azimuth is None or elevation is None or theta is None:
        return None
    return float(azimuth), float(elevation), float(theta)


def _reference_box(bbox, where: str):
    """1-based MATLAB box -> (left, upper, right, lower), truncated to integers as the reference does."""
    values = np.asarray(bbox, dtype=np.float64).reshape(-1) if bbox is not None else np.zeros(0)
    if values.size != 4 or not np.isfinite(values).all():
        raise BuildError(f"{where}: bbox must hold 4 finite numbers, got {bbox!r}")
    return tuple(float(v) for v in np.trunc(values))


def _distance(viewpoint) -> float:
    value = _scalar(_field(viewpoint, "distance"))
    return math.nan if value is None else float(value)


def _pascal_has_keypoints(obj) -> int:
    """1 when `anchors` is a struct naming at least one keypoint (the reference's len(anchors) > 0)."""
    anchors = _substruct(_field(obj, "anchors"))
    return int(anchors is not None and len(anchors.dtype.names) > 0)


def _objectnet3d_has_keypoints(obj) -> int:
    """1 when the `anchors` field exists and is not empty (the reference's objects[i]['anchors'][0])."""
    anchors = _field(obj, "anchors")
    return int(anchors is not None and anchors.ndim >= 1 and anchors.shape[0] > 0)


def new_report(dataset: str, strict: bool) -> dict:
    """Zero counts of a build of the registered dataset `dataset`, the JSON-ready dict every builder returns beside
    its table; the reasons are its registry entry's (pcjax.datasets.Builder).

    images: images (Pix3D: entries) read; images_skipped: {reason: images}; rows: rows in the table;
    dropped: {reason: objects left out}; kept_questionable: {reason: rows kept although questionable}.
    Each object counts once, under its first reason. The questionable reasons are under kept_questionable
    by default and under dropped when strict.
    """
    rules = datasets.DATASETS[dataset].builder
    questionable = dict.fromkeys(rules.questionable, 0)
    return {
        "dataset": dataset,
        "strict": strict,
        "images": 0,
        "images_skipped": dict.fromkeys(rules.images_skipped, 0),
        "rows": 0,
        "dropped": {**dict.fromkeys(rules.always_dropped, 0), **(questionable if strict else {})},
        "kept_questionable": {} if strict else questionable,
    }


def _questionable_filter(table, reasons: tuple, strict: bool):
    """(table, {reason: rows}): `table` without its rows flagged for `reasons` (tables.row_flags) when strict, else
    unchanged; counts per reason."""
    flags = tables.row_flags(table, reasons)
    counts = {reason: int(mask.sum()) for reason, mask in flags.items()}
    if not strict:
        return table, counts
    questionable = np.zeros(tables.num_rows(table), dtype=bool)
    for mask in flags.values():
        questionable |= mask
    return tables.rows_take(table, ~questionable), counts


class Collector:
    """Accumulates the rows and the report of a build of the registered dataset `dataset` (`new_report`), calling
    progress(images_done, images_total): what a builder uses, whatever its download's layout.

    columns: the rows collected so far, before strict drops the questionable ones; where: the text naming each
    row's source (file and object or entry), for the row checks.
    """

    def __init__(self, dataset: str, strict: bool, total_images: int, progress):
        self.columns = {name: [] for name in tables.COLUMNS}
        self.where = []
        self.report = new_report(dataset, strict)
        self.questionable = datasets.DATASETS[dataset].builder.questionable
        self.total_images = total_images
        self.progress = progress

    def add(self, row: dict, where: str) -> None:
        for name in tables.COLUMNS:
            self.columns[name].append(row[name])
        self.where.append(where)

    def drop(self, reason: str) -> None:
        self.report["dropped"][reason] += 1

    def skip_image(self, reason: str) -> None:
        self.report["images_skipped"][reason] += 1
        self.image_done()

    def image_done(self) -> None:
        self.report["images"] += 1
        if self.progress is not None:
            self.progress(self.report["images"], self.total_images)

    def result(self):
        """(table, report) with the questionable rows counted, and dropped when strict. Every row is checked first
        with the rules of the table reader (tables.check_rows), so a table written here reads back."""
        report = self.report
        table = tables.from_columns(self.columns)
        try:
            tables.check_rows(table, lambda index: self.where[index])
        except tables.TableError as error:
            raise BuildError(str(error)) from None
        table, counts = _questionable_filter(table, self.questionable, report["strict"])
        report["dropped" if report["strict"] else "kept_questionable"].update(counts)
        report["rows"] = tables.num_rows(table)
        return table, report


def _object_row(
    obj, viewpoint, angles, where: str, *, source, subset, cls_name, im_name, index, has_keypoints, im_path
):
    """Table row of a MATLAB object whose viewpoint struct and (azimuth, elevation, theta) are given."""
    left, upper, right, lower = _reference_box(_field(obj, "bbox"), where)
    azimuth, elevation, theta = angles
    return tables.table_row(
        source=source,
        set=subset,
        cls_name=cls_name,
        im_name=im_name,
        object=index,
        cad_index=_index_text(_field(obj, "cad_index")),
        truncated=_flag(_field(obj, "truncated"), where, "truncated"),
        occluded=_flag(_field(obj, "occluded"), where, "occluded"),
        difficult=_flag(_field(obj, "difficult"), where, "difficult"),
        azimuth=azimuth,
        elevation=elevation,
        inplane_rotation=theta,
        left=left,
        upper=upper,
        right=right,
        lower=lower,
        has_keypoints=has_keypoints,
        distance=_distance(viewpoint),
        im_path=im_path,
    )


def _collect_objects(collector, mat_path, *, keep, has_keypoints, cls_name, **fields) -> None:
    """Add a row per object of a MATLAB annotation file that `keep(obj)` accepts (no viewpoint: counted as dropped),
    then count the image as done. has_keypoints / cls_name: callables of the object; fields: the other row fields."""
    record = _load_record(mat_path)
    for index, obj in enumerate(_objects(record, mat_path)):
        if not keep(obj):
            continue
        viewpoint = _substruct(_field(obj, "viewpoint"))
        angles = None if viewpoint is None else _viewpoint_angles(viewpoint)
        if angles is None:
            collector.drop("no_viewpoint")
            continue
        where = f"{mat_path}: object {index}"
        row_fields = {"cls_name": cls_name(obj), "index": index, "has_keypoints": has_keypoints(obj), **fields}
        collector.add(_object_row(obj, viewpoint, angles, where, **row_fields), where)
    collector.image_done()


def _objects(record, path):
    objects = _field(record, "objects")
    if objects is None:
        raise BuildError(f"{path}: record has no 'objects' field")
    if objects.size == 0:
        return []
    if objects.dtype.names is None:
        raise BuildError(f"{path}: record.objects is not a struct array")
    return list(objects.reshape(-1))


def _read_list(path):
    """Non-empty lines of a text file, first whitespace-separated token of each."""
    try:
        with open(path, encoding="utf-8") as handle:
            return [line.split()[0] for line in handle if line.strip()]
    except OSError as error:
        raise BuildError(f"{path}: cannot read image list: {error}") from error


def _list_images(folder):
    try:
        return sorted(name for name in os.listdir(folder) if not name.startswith("."))
    except OSError as error:
        raise BuildError(f"{folder}: cannot list images: {error}") from error


# ----------------------------------------------------------------------------------------------
# Pascal3D+


def _pascal3d_jobs(root, classes):
    """(subset, database, cls, image file) in the reference's order, with the VOC val split applied."""
    jobs = []
    for subset in ("train", "val"):
        for database in ("imagenet", "pascal"):
            if subset == "val" and database == "imagenet":
                continue
            for cls in classes:
                images = _list_images(os.path.join(root, "Images", f"{cls}_{database}"))
                if database == "pascal":
                    voc_list = os.path.join(
                        root, "PASCAL", "VOCdevkit", "VOC2012", "ImageSets", "Main", f"{cls}_val.txt"
                    )
                    val_names = set(_read_list(voc_list))
                    in_val = [name.split(".")[0] in val_names for name in images]
                    images = [name for name, val in zip(images, in_val, strict=True) if val == (subset == "val")]
                jobs.extend((subset, database, cls, name) for name in images)
    return jobs


def build_pascal3d(root, *, classes=tables.PASCAL3D_CLASSES, strict=False, progress=None):
    """Pascal3D+ table from RAW_ROOT (Images/, Annotations/, PASCAL/VOCdevkit/) -> (table, report).

    As the reference: train = every ImageNet image of each class (Pascal3D+'s imagenet_val list is not
    applied) plus the PASCAL images outside VOC2012 ImageSets/Main/<cls>_val.txt; val = the PASCAL images
    in that list. Per image, the objects of the folder's class; `object` is the index in record.objects.
    Fine azimuth/elevation, else the coarse ones. Objects whose azimuth, elevation and theta are all 0 are
    kept, as the reference does (its test compares the text of MATLAB doubles, "0.0", with "0", which
    never matches), and counted as zero_viewpoint; strict drops them with the other questionable rows.
    has_keypoints = 1 when the object has named anchors. report: see `new_report`.
    """
    jobs = _pascal3d_jobs(root, classes)
    collector = Collector("pascal3d", strict, len(jobs), progress)
    for subset, database, cls, image in jobs:
        im_name = image.split(".")[0]
        folder = f"{cls}_{database}"
        mat_path = os.path.join(root, "Annotations", folder, f"{im_name}.mat")
        if not os.path.exists(mat_path):
            raise BuildError(f"{mat_path}: annotation of image Images/{folder}/{image} is missing")
        _collect_objects(
            collector,
            mat_path,
            keep=lambda obj, cls=cls: _text(_field(obj, "class")) == cls,
            has_keypoints=_pascal_has_keypoints,
            source=database,
            subset=subset,
            cls_name=lambda obj, cls=cls: cls,
            im_name=im_name,
            im_path=f"Images/{folder}/{image}",
        )
    return collector.result()


# ----------------------------------------------------------------------------------------------
# ObjectNet3D

OBJECTNET3D_SUBSETS = ("train", "val", "test")


def build_objectnet3d(root, *, strict=False, progress=None):
    """ObjectNet3D table from RAW_ROOT (Image_sets/{train,val,test}.txt, Annotations/*.mat, Images/*.JPEG).

    As the reference: every object of every listed image, source "object3d", set from the list it is in;
    images without an annotation file are skipped (images_skipped missing_annotation); fine viewpoint,
    else coarse; azimuth stored as annotated (select() wraps it to [0, 360)); has_keypoints = 1 when the
    object has a non-empty `anchors` field. Returns (table, report), see `new_report`.
    """
    jobs = []
    for subset in OBJECTNET3D_SUBSETS:
        names = _read_list(os.path.join(root, "Image_sets", f"{subset}.txt"))
        jobs.extend((subset, name) for name in names)
    collector = Collector("objectnet3d", strict, len(jobs), progress)
    for subset, im_name in jobs:
        mat_path = os.path.join(root, "Annotations", f"{im_name}.mat")
        if not os.path.exists(mat_path):
            collector.skip_image("missing_annotation")
            continue
        _collect_objects(
            collector,
            mat_path,
            keep=lambda obj: True,
            has_keypoints=_objectnet3d_has_keypoints,
            source=tables.OBJECTNET3D_SOURCE,
            subset=subset,
            cls_name=lambda obj: _text(_field(obj, "class")),
            im_name=im_name,
            im_path=f"Images/{im_name}.JPEG",
        )
    return collector.result()


# ----------------------------------------------------------------------------------------------
# Pix3D


def pix3d_azimuth_elevation(cam_position):
    """(azimuth, elevation) in degrees of a Pix3D camera position (x, y, z), the reference's quadrant rules.

    elevation = atan(y / sqrt(x² + z²)) (±90 when x = z = 0). With x' = -x: z = 0 gives 90 (x' <= 0) or
    270; otherwise t = atan(x'/z) gives t (x' <= 0, z < 0), 360 + t (x' > 0, z < 0) or 180 + t (z > 0).
    The result is then mirrored: azimuth = (360 - that) mod 360, in [0, 360).
    """
    x, y, z = (float(v) for v in cam_position)
    elevation = math.degrees(math.atan2(y, math.hypot(x, z)))
    x = -x
    if z == 0.0:
        azimuth = 90.0 if x <= 0 else 270.0
    else:
        azimuth = math.degrees(math.atan(x / z))
        if z > 0:
            azimuth += 180.0
        elif x > 0:
            azimuth += 360.0
    return (360.0 - azimuth) % 360.0, elevation


def _pix3d_row(entry: dict, where: str):
    try:
        azimuth, elevation = pix3d_azimuth_elevation(entry["cam_position"])
        left, upper, right, lower = (float(v) for v in entry["bbox"])
        return tables.table_row(
            source=str(entry["img_source"]),
            set="val",
            cls_name=str(entry["category"]),
            im_name=str(entry["img"]),
            cad_index=str(entry["model"]),
            truncated=int(bool(entry["truncated"])),
            occluded=int(bool(entry["occluded"]) or bool(entry["slightly_occluded"])),
            azimuth=azimuth,
            elevation=elevation,
            inplane_rotation=-math.degrees(float(entry["inplane_rotation"])),
            left=left,
            upper=upper,
            right=right,
            lower=lower,
            distance=0.0,
            im_path=str(entry["img"]),
        )
    except KeyError as error:
        raise BuildError(f"{where}: missing key {error}") from None
    except (TypeError, ValueError) as error:
        raise BuildError(f"{where}: bad value: {error}") from None


def build_pix3d(root, *, strict=False, progress=None):
    """Pix3D table from RAW_ROOT/pix3d.json -> (table, report). Every entry is a "val" row (test only).

    As the reference: source = img_source, im_name = im_path = img, cad_index = model, occluded =
    occluded or slightly_occluded, azimuth/elevation from cam_position (`pix3d_azimuth_elevation`),
    in-plane = -inplane_rotation converted from radians to degrees, object 0, difficult 0, has_keypoints 1,
    distance 0. report: see `new_report`.
    """
    path = os.path.join(root, "pix3d.json")
    try:
        with open(path, encoding="utf-8") as handle:
            entries = json.load(handle)
    except (OSError, ValueError) as error:
        raise BuildError(f"{path}: cannot read Pix3D annotations: {error}") from error
    if not isinstance(entries, list):
        raise BuildError(f"{path}: expected a JSON list of annotations")
    collector = Collector("pix3d", strict, len(entries), progress)
    for index, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise BuildError(f"{path}: entry {index} is not an object")
        where = f"{path}: entry {index} ({entry.get('img', '?')})"
        collector.add(_pix3d_row(entry, where), where)
        collector.image_done()
    return collector.result()


def report_path(csv_path) -> str:
    """Path of the build report beside `csv_path`: Pascal3D.csv -> Pascal3D.build.json."""
    return os.path.splitext(os.fspath(csv_path))[0] + ".build.json"


def write_report(path, report: dict) -> None:
    """Write a build report as indented JSON, atomically (pcjax.files.atomic_write_bytes)."""
    atomic_write_bytes(path, (json.dumps(report, indent=2) + "\n").encode("utf-8"))


def _format_counts(counts: dict) -> str:
    return ", ".join(f"{reason} {count}" for reason, count in counts.items()) or "none"


def format_report(report: dict) -> str:
    """One line of a build report: images, rows, then the counts per reason."""
    skipped = f" (skipped: {_format_counts(report['images_skipped'])})" if report["images_skipped"] else ""
    kept = f"; kept but questionable: {_format_counts(report['kept_questionable'])}" if not report["strict"] else ""
    return (
        f"images {report['images']}{skipped}, rows {report['rows']}; dropped: {_format_counts(report['dropped'])}{kept}"
    )
