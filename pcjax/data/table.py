"""Annotation tables: one format for Pascal3D+, ObjectNet3D, Pix3D and the synthetic set.

A table is a plain dict {column: numpy array of length N}, with exactly the columns of
the reference CSV files (``COLUMNS``). Strings are numpy ``str`` arrays, flags and indices
int64, angles (degrees), boxes (pixels) and distances float64. Boxes are (left, upper,
right, lower) with right/lower exclusive: the crop is ``image[upper:lower, left:right]``.
``im_path`` is relative to the dataset root.
"""

import csv
import math
import os
import tempfile

import numpy as np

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

STRING_COLUMNS = ("source", "set", "cls_name", "im_name", "im_path")
INT_COLUMNS = ("object", "cad_index", "truncated", "occluded", "difficult", "has_keypoints")
FLOAT_COLUMNS = ("azimuth", "elevation", "inplane_rotation", "left", "upper", "right", "lower", "distance")
ANGLE_COLUMNS = ("azimuth", "elevation", "inplane_rotation")
BOX_COLUMNS = ("left", "upper", "right", "lower")

# Accepted stored ranges in degrees (inclusive). Azimuth may be negative in the reference's
# ObjectNet3D table (it is wrapped to [0, 360) at selection time, see `wrap_azimuth`).
ANGLE_RANGES = {"azimuth": (-360.0, 360.0), "elevation": (-90.0, 90.0), "inplane_rotation": (-180.0, 180.0)}
_RANGE_TOLERANCE = 1e-6

# Columns where an empty cell is allowed (the reference's tables leave them blank for some datasets).
_OPTIONAL_FLOAT_COLUMNS = ("distance",)
_OPTIONAL_INT_DEFAULT = {"cad_index": -1, "object": -1}
_BOOL_WORDS = {"true": 1, "false": 0}


class TableError(ValueError):
    """Invalid annotation table; the message names the file and the row at fault."""


def num_rows(table) -> int:
    """Number of rows of a table."""
    return len(table["im_path"])


def rows_take(table, indices):
    """Table of the rows `indices` (int array or boolean mask), in that order."""
    indices = np.asarray(indices)
    return {name: table[name][indices] for name in COLUMNS}


def angles_of(table):
    """(N, 3) float64 degrees [azimuth, elevation, inplane_rotation]."""
    return np.stack([table[name].astype(np.float64) for name in ANGLE_COLUMNS], axis=1)


def boxes_of(table):
    """(N, 4) float64 pixels (left, upper, right, lower), right/lower exclusive."""
    return np.stack([table[name].astype(np.float64) for name in BOX_COLUMNS], axis=1)


def _where(path, row: int) -> str:
    """Location text for data row `row` (1-based; the CSV header is line 1)."""
    return f"{path}: row {row} (line {row + 1})"


def _parse_float(text: str, path, row: int, column: str) -> float:
    if text.strip() == "" and column in _OPTIONAL_FLOAT_COLUMNS:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise TableError(f"{_where(path, row)}: column {column!r} is not a number: {text!r}") from None
    if column not in _OPTIONAL_FLOAT_COLUMNS and not math.isfinite(value):
        raise TableError(f"{_where(path, row)}: column {column!r} is not finite: {text!r}")
    return value


def _parse_int(text: str, path, row: int, column: str) -> int:
    word = text.strip()
    if word == "" and column in _OPTIONAL_INT_DEFAULT:
        return _OPTIONAL_INT_DEFAULT[column]
    if word.lower() in _BOOL_WORDS:
        return _BOOL_WORDS[word.lower()]
    try:
        value = float(word)
    except ValueError:
        raise TableError(f"{_where(path, row)}: column {column!r} is not an integer: {text!r}") from None
    if not value.is_integer():
        raise TableError(f"{_where(path, row)}: column {column!r} is not an integer: {text!r}")
    return int(value)


def _check_path(im_path: str, path, row: int) -> None:
    if im_path == "":
        raise TableError(f"{_where(path, row)}: empty im_path")
    normalized = im_path.replace("\\", "/")
    if os.path.isabs(im_path) or normalized.startswith("/") or (len(normalized) > 1 and normalized[1] == ":"):
        raise TableError(f"{_where(path, row)}: im_path must be relative to the dataset root: {im_path!r}")
    if ".." in normalized.split("/"):
        raise TableError(f"{_where(path, row)}: im_path escapes the dataset root: {im_path!r}")


def _check_row(values: dict, path, row: int) -> None:
    for column, (low, high) in ANGLE_RANGES.items():
        value = values[column]
        if not (low - _RANGE_TOLERANCE <= value <= high + _RANGE_TOLERANCE):
            raise TableError(f"{_where(path, row)}: {column} = {value} outside [{low}, {high}] degrees")
    if values["right"] <= values["left"]:
        raise TableError(f"{_where(path, row)}: box right ({values['right']}) <= left ({values['left']})")
    if values["lower"] <= values["upper"]:
        raise TableError(f"{_where(path, row)}: box lower ({values['lower']}) <= upper ({values['upper']})")
    _check_path(values["im_path"], path, row)


def parse_rows(records, path="<table>"):
    """Table from an iterable of {column: text} mappings, validated (errors name `path` and row)."""
    columns = {name: [] for name in COLUMNS}
    for row, record in enumerate(records, start=1):
        values = {}
        for name in COLUMNS:
            text = record[name]
            if text is None:
                raise TableError(f"{_where(path, row)}: missing value for column {name!r}")
            if name in FLOAT_COLUMNS:
                values[name] = _parse_float(text, path, row, name)
            elif name in INT_COLUMNS:
                values[name] = _parse_int(text, path, row, name)
            else:
                values[name] = text
        _check_row(values, path, row)
        for name in COLUMNS:
            columns[name].append(values[name])
    return _as_arrays(columns)


def _as_arrays(columns: dict):
    table = {}
    for name in COLUMNS:
        if name in STRING_COLUMNS:
            table[name] = np.array(columns[name], dtype=str) if columns[name] else np.zeros(0, dtype="<U1")
        elif name in INT_COLUMNS:
            table[name] = np.array(columns[name], dtype=np.int64)
        else:
            table[name] = np.array(columns[name], dtype=np.float64)
    return table


def read_table(path, root=None):
    """Read and validate an annotation CSV -> table.

    Checks: every column of COLUMNS present (extra columns, e.g. the reference's pandas index,
    are ignored); numeric angles, boxes, flags; right > left and lower > upper; angles in
    ANGLE_RANGES; im_path relative and not escaping the root with "..". When `root` is given,
    it must be an existing folder (image contents are checked separately by `validate_images`,
    which opens the files). Raises TableError naming the file and the row (1-based data row and
    CSV line number).
    """
    if root is not None and not os.path.isdir(root):
        raise TableError(f"{path}: dataset root {root!r} is not a folder")
    try:
        handle = open(path, newline="", encoding="utf-8")
    except OSError as error:
        raise TableError(f"{path}: cannot open annotation table: {error}") from error
    with handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames or []
        missing = [name for name in COLUMNS if name not in header]
        if missing:
            raise TableError(f"{path}: line 1 (header): missing columns {missing}")
        return parse_rows(reader, path)


def write_table(path, table) -> None:
    """Write `table` as CSV with columns COLUMNS, atomically (temp file in the same folder + os.replace)."""
    missing = [name for name in COLUMNS if name not in table]
    if missing:
        raise TableError(f"{path}: table to write lacks columns {missing}")
    n = num_rows(table)
    for name in COLUMNS:
        if len(table[name]) != n:
            raise TableError(f"{path}: column {name!r} has {len(table[name])} rows, expected {n}")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, temp = tempfile.mkstemp(prefix=".tmp-", suffix=".csv", dir=folder)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(COLUMNS)
            cells = [_format_column(name, table[name]) for name in COLUMNS]
            writer.writerows(zip(*cells, strict=True))
        os.replace(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.remove(temp)
        raise


def _format_column(name: str, values):
    if name in STRING_COLUMNS:
        return [str(v) for v in values]
    if name in INT_COLUMNS:
        return [str(int(v)) for v in values]
    return ["" if math.isnan(v) else repr(float(v)) for v in values]
