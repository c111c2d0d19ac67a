"""The shared rules of the boundaries: pcjax.limits (numbers, boxes), pcjax.cli (options, outputs apart from
inputs) and pcjax.files.lock_folder, each against an independent statement of what it must do."""

import os
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pcjax import cli, files, limits


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_finite_in_float32_is_what_survives_the_cast(x):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the overflow of the cast is the point
        as_float32 = np.float32(x)
    assert bool(limits.finite_float32(x)) == bool(np.isfinite(as_float32))


@pytest.mark.parametrize(
    ("value", "kwargs", "message"),
    [
        (1e39, {}, "must be a finite number"),
        (10**400, {}, "must be a finite number"),
        (True, {}, "must be a number"),
        ("3", {}, "must be a number"),
        (2.5, {"integer": True}, "must be an integer"),
        (-1, {"low": 0}, "must be >= 0, got -1"),
        (0.0, {"above": 0}, "must be > 0, got 0.0"),
        (181, {"high": 180}, "must be <= 180, got 181"),
    ],
)
def test_check_number_names_what_and_the_rule(value, kwargs, message):
    with pytest.raises(ValueError, match=f"^W {message}"):
        limits.check_number(value, "W", **kwargs)


@given(
    st.tuples(*[st.floats(-200, 200) for _ in range(4)]).filter(lambda b: b[2] > b[0] and b[3] > b[1]),
    st.integers(1, 100),
    st.integers(1, 100),
)
def test_a_box_is_clipped_to_the_pixels_it_shares_with_the_image(box, height, width):
    left, upper, right, lower = box
    inside = right > 0 and lower > 0 and left < width and upper < height
    huge = (right - left) * (lower - upper) > limits.MAX_BOX_AREA_RATIO * width * height
    if not inside or huge:
        with pytest.raises(ValueError, match="^b: box "):
            limits.check_box(box, (height, width), "b")
        return
    got = limits.check_box(box, (height, width), "b")
    ys, xs = np.mgrid[0:height, 0:width] + 0.5  # the image pixels (centres) the box covers, before and after
    covered = lambda b: (xs > b[0]) & (xs < b[2]) & (ys > b[1]) & (ys < b[3])
    np.testing.assert_array_equal(covered(got), covered(box))
    assert 0 <= got[0] < got[2] <= width and 0 <= got[1] < got[3] <= height


def test_outputs_apart_resolves_symlinks_and_hard_links_and_covers_folders(tmp_path):
    source = tmp_path / "table.csv"
    source.write_text("x")
    (tmp_path / "link.csv").symlink_to(source)
    os.link(source, tmp_path / "hard.csv")
    for out in ("link.csv", "hard.csv"):
        with pytest.raises(ValueError, match=f"^--out {tmp_path / out} is the input --dataset {source}: "):
            cli.check_outputs_apart([("--out", str(tmp_path / out))], [("--dataset", str(source))])
    with pytest.raises(ValueError, match=f"--out {tmp_path}/ holds the input --dataset {source}"):
        cli.check_outputs_apart([("--out", f"{tmp_path}/")], [("--dataset", str(source))])
    cli.check_outputs_apart([("--out", str(tmp_path))], [("--dataset", str(source))])  # a folder, not replaced
    cli.check_outputs_apart([("--out", str(tmp_path / "other.csv"))], [("--dataset", str(source)), ("--x", None)])


def test_a_folder_lock_is_exclusive_until_released(tmp_path):
    first = files.lock_folder(tmp_path / "run", "--out")
    assert first.note is None
    with pytest.raises(OSError, match=f"--out {tmp_path / 'run'} is in use by process {os.getpid()} on "):
        files.lock_folder(tmp_path / "run", "--out")  # another open file: another holder, even in this process
    first.release()
    assert not (tmp_path / "run" / ".lock").exists()
    again = files.lock_folder(tmp_path / "run", "--out")
    assert again.note is None
    again.release()
