"""Annotation tables: one format for Pascal3D+, ObjectNet3D, Pix3D and the synthetic set.

A table is a plain dict {column: numpy array of length N}, with exactly the columns of
the reference CSV files (``COLUMNS``). Strings are numpy ``str`` arrays, flags and indices
int64, angles (degrees), boxes (pixels) and distances float64. Boxes are (left, upper,
right, lower) with right/lower exclusive: the crop is ``image[upper:lower, left:right]``.
``im_path`` is relative to the dataset root.

read_table / write_table move tables to and from CSV; table_row makes one row; select applies the
reference's training and evaluation filters (plus zero-shot / few-shot helpers) and drops the rows training
cannot use; validate_images (whole tables) and check_images (selections) check images and boxes. Which rows
are kept where: docs/row_rules.md.
"""

import csv
import io
import math
import os
from typing import NamedTuple

import numpy as np

from pcjax import limits
from pcjax.files import atomic_write_bytes

COLUMNS = (
    "source",
    "set",
    "cls_name",
    "im_name",
    "object",
    "cad_index",
    "truncated",
    "occluded",
    "difficult",
    "azimuth",
    "elevation",
    "inplane_rotation",
    "left",
    "upper",
    "right",
    "lower",
    "has_keypoints",
    "distance",
    "im_path",
)

# cad_index is text: Pascal3D+ and ObjectNet3D store a CAD model number, Pix3D a model path.
STRING_COLUMNS = ("source", "set", "cls_name", "im_name", "cad_index", "im_path")
INT_COLUMNS = ("object", "truncated", "occluded", "difficult", "has_keypoints")
FLOAT_COLUMNS = ("azimuth", "elevation", "inplane_rotation", "left", "upper", "right", "lower", "distance")
ANGLE_COLUMNS = ("azimuth", "elevation", "inplane_rotation")
BOX_COLUMNS = ("left", "upper", "right", "lower")

# Usual stored ranges in degrees (inclusive). Azimuth may be negative in the reference's ObjectNet3D
# table (it is wrapped to [0, 360) at selection time, see `wrap_object3d_azimuth`). Tables may hold
# angles outside them, as the reference's do (see `row_flags`); select drops elevations outside.
ANGLE_RANGES = {"azimuth": (-360.0, 360.0), "elevation": (-90.0, 90.0), "inplane_rotation": (-180.0, 180.0)}
_RANGE_TOLERANCE = 1e-6

# Values of the columns that `table_row` fills in when they are not given.
ROW_DEFAULTS = {"object": 0, "truncated": 0, "occluded": 0, "difficult": 0, "has_keypoints": 1}

# Row problems, in the order a row is counted under (a row with several counts under the first):
# viewpoint (azimuth, elevation, in-plane) all 0; right <= left or lower <= upper; angles outside ANGLE_RANGES.
FLAG_REASONS = (
    "zero_viewpoint",
    "empty_box",
    "elevation_out_of_range",
    "azimuth_out_of_range",
    "inplane_rotation_out_of_range",
)
# The problems that make a row unusable for training and evaluation: nothing to crop, or an elevation
# outside the 12 elevation bins. select() drops these rows.
UNUSABLE_REASONS = ("empty_box", "elevation_out_of_range")

# Columns where an empty cell is allowed (read as NaN: the camera distance is unknown for some objects).
_OPTIONAL_FLOAT_COLUMNS = ("distance",)
_BOOL_WORDS = {"true": 1, "false": 0}


class TableError(ValueError):
    """Invalid annotation table; the message names the file and the row at fault."""


def table_row(**fields) -> dict:
    """One table row {column: value} in COLUMNS order, ROW_DEFAULTS filling the flag columns not given.

    Values are kept as given (from_columns casts them). Raises TypeError naming unknown or missing columns.
    """
    unknown = [name for name in fields if name not in COLUMNS]
    if unknown:
        raise TypeError(f"table_row: unknown columns {unknown}")
    row = {**ROW_DEFAULTS, **fields}
    missing = [name for name in COLUMNS if name not in row]
    if missing:
        raise TypeError(f"table_row: missing columns {missing}")
    return {name: row[name] for name in COLUMNS}


def num_rows(table) -> int:
    """Number of rows of a table."""
    return len(table["im_path"])


def rows_take(table, indices):
    """Table of the rows `indices` (int array or boolean mask), in that order."""
    indices = np.asarray(indices)
    return {name: table[name][indices] for name in COLUMNS}


def concat(parts):
    """One table of the rows of `parts` (an iterable of one or more tables), in order."""
    parts = list(parts)
    return {name: np.concatenate([part[name] for part in parts]) for name in COLUMNS}


def duplicate_rows(table) -> int:
    """Rows identical in every column to an earlier row (NaN equal to NaN): each is trained on and counted in the
    metrics as often as it appears, which is seldom meant."""
    n = num_rows(table)
    if n < 2:
        return 0
    codes = np.stack([np.unique(table[name], return_inverse=True)[1].reshape(n) for name in COLUMNS], axis=1)
    return n - len(np.unique(codes, axis=0))


def angles_of(table):
    """(N, 3) float64 degrees [azimuth, elevation, inplane_rotation]."""
    return np.stack([table[name].astype(np.float64) for name in ANGLE_COLUMNS], axis=1)


def boxes_of(table):
    """(N, 4) float64 pixels (left, upper, right, lower), right/lower exclusive."""
    return np.stack([table[name].astype(np.float64) for name in BOX_COLUMNS], axis=1)


def _where(path, row: int, line: int | None = None) -> str:
    """Location text for data row `row` (1-based) at CSV line `line` (default row + 1: one header line)."""
    return f"{path}: row {row} (line {row + 1 if line is None else line})"


def _parse_float(text: str, where: str, column: str) -> float:
    if text.strip() == "" and column in _OPTIONAL_FLOAT_COLUMNS:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise TableError(f"{where}: column {column!r} is not a number: {text!r}") from None


def _parse_int(text: str, where: str, column: str) -> int:
    word = text.strip()
    if word.lower() in _BOOL_WORDS:
        return _BOOL_WORDS[word.lower()]
    try:
        value = float(word)
    except ValueError:
        raise TableError(f"{where}: column {column!r} is not an integer: {text!r}") from None
    if not value.is_integer():
        raise TableError(f"{where}: column {column!r} is not an integer: {text!r}")
    return int(value)


def _path_problem(im_path: str):
    """Why `im_path` is not a path inside the dataset root, or None."""
    if im_path == "":
        return "empty im_path"
    normalized = im_path.replace("\\", "/")
    if os.path.isabs(im_path) or normalized.startswith("/") or (len(normalized) > 1 and normalized[1] == ":"):
        return f"im_path must be relative to the dataset root: {im_path!r}"
    if ".." in normalized.split("/"):
        return f"im_path escapes the dataset root: {im_path!r}"
    return None


def _numeric_column(texts: list, name: str, path, lines: list):
    """Column of CSV cells -> float64 / int64 array; vectorised, with a per-cell pass to name a bad cell."""
    dtype = np.float64 if name in FLOAT_COLUMNS else np.int64
    try:
        return np.array(texts, dtype=dtype)
    except (ValueError, OverflowError):
        parse = _parse_float if dtype is np.float64 else _parse_int
        return np.array(
            [parse(text, _where(path, row, lines[row - 1]), name) for row, text in enumerate(texts, start=1)],
            dtype=dtype,
        )


def check_rows(table, where, shown=None) -> None:
    """The rules every row of a table meets, wherever it comes from (`read_table`, the builders of
    pcjax.data.build): angles and boxes finite in float32 (pcjax.limits.finite_float32: 1e39 is finite only as a
    float64), a distance finite in float32 or unknown (NaN), im_path relative and inside the dataset root.

    where(index) -> text naming row `index` (0-based) for the message; shown(column, index) -> how to show a bad
    cell (default: its value). Raises TableError "WHERE: …" for the first row that breaks a rule.
    """
    shown = shown or (lambda name, index: repr(float(table[name][index])))
    bad = {}  # first bad row of each rule -> message
    for name in FLOAT_COLUMNS:
        values = table[name]
        broken = ~limits.finite_float32(values)
        if name in _OPTIONAL_FLOAT_COLUMNS:
            broken &= ~np.isnan(values)
        rows = np.flatnonzero(broken)
        if len(rows):
            index = int(rows[0])
            what = "is not finite" if not np.isfinite(values[index]) else "is out of range (beyond float32's ±3.4e38)"
            bad.setdefault(index, f"column {name!r} {what}: {shown(name, index)}")
    first = min(bad, default=num_rows(table))
    for index, im_path in enumerate(table["im_path"][:first].tolist()):
        if problem := _path_problem(im_path):
            bad.setdefault(index, problem)
            break
    if bad:
        index = min(bad)
        raise TableError(f"{where(index)}: {bad[index]}")


def parse_columns(texts: dict, path="<table>", lines=None):
    """Validated table from {column: list of CSV cell texts}; errors name `path`, the row and its line.

    lines: CSV line number of each row (default row + 1).
    """
    n = len(texts["im_path"])
    lines = list(range(2, n + 2)) if lines is None else lines
    table = {}
    for name in COLUMNS:
        if name in STRING_COLUMNS:
            table[name] = np.array(texts[name], dtype=str) if n else np.zeros(0, dtype="<U1")
        else:
            table[name] = _numeric_column(texts[name], name, path, lines)
    check_rows(table, lambda index: _where(path, index + 1, lines[index]), lambda name, index: repr(texts[name][index]))
    return table


def from_columns(columns: dict):
    """Table from {column: list of values} with every name of COLUMNS, cast to the table's dtypes."""
    table = {}
    for name in COLUMNS:
        if name in STRING_COLUMNS:
            table[name] = np.array(columns[name], dtype=str) if columns[name] else np.zeros(0, dtype="<U1")
        elif name in INT_COLUMNS:
            table[name] = np.array(columns[name], dtype=np.int64)
        else:
            table[name] = np.array(columns[name], dtype=np.float64)
    return table


def _read_text(path) -> str:
    """The table file as text (UTF-8, optional byte-order mark); TableError naming the line of a bad byte."""
    try:
        with open(path, "rb") as handle:
            data = handle.read()
    except OSError as error:
        raise TableError(f"{path}: cannot open annotation table: {error}") from error
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        line_start = data.rfind(b"\n", 0, error.start) + 1
        line = data.count(b"\n", 0, error.start) + 1
        raise TableError(
            f"{path}: line {line}: not UTF-8 text (byte 0x{data[error.start]:02x} at column "
            f"{error.start - line_start + 1}); save the table as UTF-8"
        ) from None


def _header_positions(header: list, path) -> dict:
    """{column: index in the header} for COLUMNS; TableError for a missing or repeated column."""
    missing = [name for name in COLUMNS if name not in header]
    if missing:
        raise TableError(f"{path}: line 1 (header): missing columns {missing}")
    repeated = next((name for name in header if name and header.count(name) > 1), None)
    if repeated is not None:
        raise TableError(f"{path}: line 1 (header): column {repeated!r} appears twice")
    return {name: header.index(name) for name in COLUMNS}


def read_table(path, root=None):
    """Read and validate an annotation CSV -> table.

    Checks: UTF-8 text; every column of COLUMNS present once (extra columns, e.g. the reference's pandas
    index, are ignored); no row longer than the header; integer flags; angles and boxes finite in float32, im_path
    relative and not escaping the root with ".." (`check_rows`). Rows the reference's tables hold are accepted even when
    training cannot use them (empty boxes, angles outside ANGLE_RANGES: see `row_flags`); `select` drops those.
    When `root` is given, it must be an existing folder (image contents are checked separately by
    `validate_images` and `check_images`, which open the files). Raises TableError naming the file and the row
    (1-based data row and CSV line number).
    """
    if root is not None and not os.path.isdir(root):
        raise TableError(f"{path}: dataset root {root!r} is not a folder")
    reader = csv.reader(io.StringIO(_read_text(path), newline=""))
    header = next(reader, [])
    positions = _header_positions(header, path)
    width = max(positions.values()) + 1
    rows, lines = [], []
    for cells in reader:
        if not cells:
            continue
        rows.append(cells)
        lines.append(reader.line_num)
        if len(cells) > len(header):
            where = _where(path, len(rows), reader.line_num)
            raise TableError(f"{where}: {len(cells)} values, the header has {len(header)} columns")
        if len(cells) < width:
            absent = min((p, name) for name, p in positions.items() if p >= len(cells))[1]
            raise TableError(f"{_where(path, len(rows), reader.line_num)}: missing value for column {absent!r}")
    texts = {name: [cells[p] for cells in rows] for name, p in positions.items()}
    return parse_columns(texts, path, lines)


def write_table(path, table) -> None:
    """Write `table` as CSV with columns COLUMNS, atomically (pcjax.files.atomic_write_bytes)."""
    missing = [name for name in COLUMNS if name not in table]
    if missing:
        raise TableError(f"{path}: table to write lacks columns {missing}")
    n = num_rows(table)
    for name in COLUMNS:
        if len(table[name]) != n:
            raise TableError(f"{path}: column {name!r} has {len(table[name])} rows, expected {n}")
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer)
    writer.writerow(COLUMNS)
    cells = [_format_column(name, table[name]) for name in COLUMNS]
    writer.writerows(zip(*cells, strict=True))
    atomic_write_bytes(path, buffer.getvalue().encode("utf-8"))


def _format_column(name: str, values):
    if name in STRING_COLUMNS:
        return [str(v) for v in values]
    if name in INT_COLUMNS:
        return [str(int(v)) for v in values]
    return ["" if math.isnan(v) else repr(float(v)) for v in values]


# ----------------------------------------------------------------------------------------------
# Row problems


def _outside(values, low: float, high: float):
    """Mask of values (degrees) outside [low, high], with _RANGE_TOLERANCE."""
    return (values < low - _RANGE_TOLERANCE) | (values > high + _RANGE_TOLERANCE)


def row_flags(table, reasons=FLAG_REASONS) -> dict:
    """{reason: boolean mask over rows} for `reasons` (names of FLAG_REASONS, in that order).

    A row is marked under the first of `reasons` that applies only, so the counts add up to the rows marked.
    """
    unknown = [reason for reason in reasons if reason not in FLAG_REASONS]
    if unknown:
        raise ValueError(f"unknown row flags {unknown}; expected names of {FLAG_REASONS}")
    conditions = {
        "zero_viewpoint": (angles_of(table) == 0.0).all(axis=1),
        "empty_box": (table["right"] <= table["left"]) | (table["lower"] <= table["upper"]),
        **{f"{name}_out_of_range": _outside(table[name], *ANGLE_RANGES[name]) for name in ANGLE_COLUMNS},
    }
    taken = np.zeros(num_rows(table), dtype=bool)
    flags = {}
    for reason in (reason for reason in FLAG_REASONS if reason in reasons):
        flags[reason] = conditions[reason] & ~taken
        taken |= flags[reason]
    return flags


# ----------------------------------------------------------------------------------------------
# Selections (the reference's PoseContrast dataset filters)

PASCAL3D_CLASSES = (
    "aeroplane",
    "bicycle",
    "boat",
    "bottle",
    "bus",
    "car",
    "chair",
    "diningtable",
    "motorbike",
    "sofa",
    "train",
    "tvmonitor",
)

# The 20 ObjectNet3D classes kept out of zero-shot training and evaluated as "novel".
OBJECTNET3D_NOVEL_CLASSES = (
    "bed",
    "bookshelf",
    "calculator",
    "cellphone",
    "computer",
    "door",
    "filing_cabinet",
    "guitar",
    "iron",
    "knife",
    "microwave",
    "pen",
    "pot",
    "rifle",
    "shoe",
    "slipper",
    "stove",
    "toilet",
    "tub",
    "wheelchair",
)

# Pix3D is test only (models trained on Pascal3D+); the reference's evaluation order.
PIX3D_CLASSES = ("tool", "misc", "bookcase", "wardrobe", "desk", "bed", "table", "sofa", "chair")

OBJECTNET3D_SOURCE = "object3d"
SPLITS = ("train", "val", "all")


def wrap_object3d_azimuth(table):
    """Table with ObjectNet3D rows (source "object3d") mapped to azimuth (360 + a) mod 360, degrees.

    ObjectNet3D stores azimuths in (-360, 360); the reference aligns them with Pascal3D+'s [0, 360).
    Other rows are unchanged.
    """
    rows = table["source"] == OBJECTNET3D_SOURCE
    if not rows.any():
        return table
    azimuth = table["azimuth"].copy()
    azimuth[rows] = np.mod(360.0 + azimuth[rows], 360.0)
    return {**table, "azimuth": azimuth}


def select(table, *, split="train", classes=None, exclude=None, shot=None, seed=0):
    """Rows the reference trains or evaluates on, in table order; `select_with_counts` without the counts."""
    return select_with_counts(table, split=split, classes=classes, exclude=exclude, shot=shot, seed=seed)[0]


def select_with_counts(table, *, split="train", classes=None, exclude=None, shot=None, seed=0):
    """(rows, dropped): the rows the reference trains or evaluates on, in table order (k-shot: by class, then
    table order), and {reason: rows dropped} for UNUSABLE_REASONS.

    Always: drop difficult == 1 and elevation == 90, wrap ObjectNet3D azimuths (`wrap_object3d_azimuth`).
    Beyond the reference, drop the rows it cannot use either (UNUSABLE_REASONS: an empty box, which has nothing
    to crop, or an elevation outside [-90, 90], outside the elevation bins); `dropped` counts them among the rows
    the other filters keep, before k-shot sampling, each row once.
    split: "train" -> set == "train"; "val" -> set == "val" and not truncated, not occluded, with
    keypoints (the reference applies these evaluation filters to every dataset); "all" -> no set filter.
    classes / exclude: keep only / drop these cls_name values.
    shot: keep `shot` rows per remaining class, drawn without replacement by np.random.default_rng(seed)
    (classes in sorted order); raises ValueError when a class has fewer rows.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    keep = (table["difficult"] != 1) & (table["elevation"] != 90.0)
    if split == "train":
        keep &= table["set"] == "train"
    elif split == "val":
        keep &= (table["set"] == "val") & (table["truncated"] == 0) & (table["occluded"] == 0)
        keep &= table["has_keypoints"] == 1
    if classes is not None:
        keep &= np.isin(table["cls_name"], list(classes))
    if exclude is not None:
        keep &= ~np.isin(table["cls_name"], list(exclude))
    unusable = row_flags(table, UNUSABLE_REASONS)
    dropped = {reason: int((keep & mask).sum()) for reason, mask in unusable.items()}
    for mask in unusable.values():
        keep &= ~mask
    indices = np.flatnonzero(keep)
    if shot is not None:
        indices = _sample_per_class(table["cls_name"], indices, shot, seed)
    return wrap_object3d_azimuth(rows_take(table, indices)), dropped


def _sample_per_class(cls_names, indices, shot: int, seed: int):
    if shot < 1:
        raise ValueError(f"shot must be >= 1, got {shot}")
    rng = np.random.default_rng(seed)
    chosen = []
    for name in np.unique(cls_names[indices]):
        rows = indices[cls_names[indices] == name]
        if len(rows) < shot:
            raise ValueError(f"class {str(name)!r} has {len(rows)} selectable rows, fewer than shot={shot}")
        chosen.append(np.sort(rng.choice(rows, size=shot, replace=False)))
    return np.concatenate(chosen) if chosen else indices[:0]


def objectnet3d_base_classes(table):
    """Sorted ObjectNet3D classes of `table` that are not novel (the 80 zero-shot training classes)."""
    return tuple(name for name in np.unique(table["cls_name"]) if name not in OBJECTNET3D_NOVEL_CLASSES)


def zero_shot_train(table):
    """ObjectNet3D zero-shot training rows: the train split without the novel classes."""
    return select(table, split="train", exclude=OBJECTNET3D_NOVEL_CLASSES)


def zero_shot_eval(table):
    """ObjectNet3D zero-shot evaluation rows: the val split of the novel classes only."""
    return select(table, split="val", classes=OBJECTNET3D_NOVEL_CLASSES)


def few_shot_train(table, shot: int = 10, seed: int = 0):
    """ObjectNet3D few-shot fine-tuning rows: `shot` train rows of every class (base and novel), seeded."""
    return select(table, split="train", shot=shot, seed=seed)


def objectnet3d_classes(table):
    """ObjectNet3D's class order in the reference's per-class evaluation: the base classes of `table` (sorted), then
    the 20 novel ones."""
    return objectnet3d_base_classes(table) + OBJECTNET3D_NOVEL_CLASSES


# ----------------------------------------------------------------------------------------------
# Image checks (open the files: kept out of read_table so reading stays fast)

_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE_MARKERS = frozenset(range(0xD0, 0xD8)) | {0x01, 0xD8}


def _jpeg_size(handle):
    handle.seek(2)
    while True:
        byte = handle.read(1)
        while byte and byte != b"\xff":
            byte = handle.read(1)
        while byte == b"\xff":
            byte = handle.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker in _STANDALONE_MARKERS:
            continue
        length_bytes = handle.read(2)
        if len(length_bytes) < 2:
            return None
        length = int.from_bytes(length_bytes, "big")
        if marker in _SOF_MARKERS:
            header = handle.read(5)
            if len(header) < 5:
                return None
            return int.from_bytes(header[1:3], "big"), int.from_bytes(header[3:5], "big")
        handle.seek(length - 2, os.SEEK_CUR)


def image_size(path):
    """(height, width) in pixels as stored (no EXIF rotation, like PIL's Image.open) or None if unreadable.

    JPEG and PNG sizes come from the file header; other formats are decoded with cv2.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(24)
            if head[:2] == b"\xff\xd8":
                return _jpeg_size(handle)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    except OSError:
        return None
    import cv2

    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    return None if image is None else image.shape[:2]


IMAGE_REASONS = ("missing_image", "box_outside_image")


class ImageCheck(NamedTuple):
    """Result of `check_images`: usable (N,) bool mask, problems (one message per bad row, in row order),
    counts {reason of IMAGE_REASONS: bad rows} and reasons (N,) str (the row's reason, "" when usable)."""

    usable: np.ndarray
    problems: list
    counts: dict
    reasons: np.ndarray

    def message(self, index: int) -> str:
        """The problem message of bad row `index`."""
        return self.problems[int(np.searchsorted(np.flatnonzero(~self.usable), index))]


def _image_problems(table, root, where):
    """[(row index, reason, message)] for rows whose image is missing or unreadable or whose box is not inside
    it (left, upper >= 0; right <= width; lower <= height). Reads only image headers, each image once.
    where(index) -> the text that starts a row's message."""
    problems, sizes = [], {}
    boxes = boxes_of(table)
    for index, im_path in enumerate(table["im_path"].tolist()):
        if im_path not in sizes:
            sizes[im_path] = image_size(os.path.join(root, im_path))
        size = sizes[im_path]
        if size is None:
            message = f"{where(index)}: image {os.path.join(root, im_path)!r} is missing or unreadable"
            problems.append((index, "missing_image", message))
            continue
        height, width = size
        left, upper, right, lower = boxes[index]
        if left < 0 or upper < 0 or right > width or lower > height:
            message = (
                f"{where(index)}: box ({left:g}, {upper:g}, {right:g}, {lower:g}) outside image {im_path!r} "
                f"of width {width} and height {height}"
            )
            problems.append((index, "box_outside_image", message))
    return problems


def validate_images(table, root, path="<table>"):
    """Problems with the images of `table` (a whole table file) under `root`: list of messages, empty when all
    is well. See `_image_problems`. Messages name `path` and the row (1-based data row, CSV line = row + 1)."""
    return [message for _, _, message in _image_problems(table, root, lambda index: _where(path, index + 1))]


def check_images(table, root, path="<table>") -> ImageCheck:
    """Which rows of `table` (any selection of a table file) have a readable image with the box inside it.

    Like `validate_images`, but rows are named by image and object ("PATH: image 'NAME' object K"), since a
    selection's row numbers are not the file's; the caller decides whether to drop the bad rows (see ImageCheck).
    """
    names, objects = table["im_name"].tolist(), table["object"].tolist()
    found = _image_problems(table, root, lambda index: f"{path}: image {names[index]!r} object {objects[index]}")
    usable = np.ones(num_rows(table), dtype=bool)
    usable[[index for index, _, _ in found]] = False
    reasons = np.full(num_rows(table), "", dtype=f"<U{max(map(len, IMAGE_REASONS))}")
    reasons[[index for index, _, _ in found]] = [reason for _, reason, _ in found]
    counts = {reason: int((reasons == reason).sum()) for reason in IMAGE_REASONS}
    return ImageCheck(usable, [message for _, _, message in found], counts, reasons)
