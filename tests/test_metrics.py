"""pcjax.metrics against direct numpy computations on random errors and class names."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pcjax.metrics import acc_at, format_table, median_error, rotation_errors, summarize

CLASSES = np.array(["aeroplane", "bicycle", "boat", "car", "diningtable"])


def random_errors(rng, n):
    names = CLASSES[rng.integers(0, len(CLASSES), n)]
    return rng.gamma(1.5, 20.0, n), names


def test_acc_at_and_median_match_numpy():
    rng = np.random.default_rng()
    errors = rng.uniform(0, 180, 101)
    for theta in (10.0, 30.0, 45.0):
        assert acc_at(errors, theta) == pytest.approx(np.count_nonzero(errors <= theta) / 101, abs=1e-12)
    assert median_error(errors) == pytest.approx(np.sort(errors)[50], abs=1e-12)
    assert median_error(errors[:100]) == pytest.approx(np.mean(np.sort(errors[:100])[49:51]), abs=1e-12)


def test_acc_at_counts_the_threshold_itself():
    assert acc_at([30.0, 30.000001, 10.0, 90.0]) == 0.5


def test_summarize_matches_numpy_per_class_mean_and_global():
    rng = np.random.default_rng()
    errors, names = random_errors(rng, 300)
    summary = summarize(errors, names, thresholds=(15.0, 30.0))
    assert list(summary["classes"]) == sorted(set(names))
    per_class = {}
    for name in sorted(set(names)):
        members = errors[names == name]
        per_class[name] = (members.size, np.mean(members <= 15), np.mean(members <= 30), np.median(members))
        row = summary["classes"][name]
        assert row["n"] == members.size
        assert row["acc15"] == pytest.approx(per_class[name][1], abs=1e-12)
        assert row["acc30"] == pytest.approx(per_class[name][2], abs=1e-12)
        assert row["mederr"] == pytest.approx(per_class[name][3], abs=1e-12)
    values = np.array([v[1:] for v in per_class.values()])
    assert summary["mean"]["acc15"] == pytest.approx(values[:, 0].mean(), abs=1e-12)
    assert summary["mean"]["acc30"] == pytest.approx(values[:, 1].mean(), abs=1e-12)
    assert summary["mean"]["mederr"] == pytest.approx(values[:, 2].mean(), abs=1e-12)
    assert summary["global"]["n"] == 300
    assert summary["global"]["acc30"] == pytest.approx(np.mean(errors <= 30), abs=1e-12)
    assert summary["global"]["mederr"] == pytest.approx(np.median(errors), abs=1e-12)


def test_mean_over_classes_is_unweighted():
    errors = np.array([0.0, 0.0, 0.0, 90.0, 10.0])
    names = np.array(["car", "car", "car", "car", "boat"])
    summary = summarize(errors, names)
    assert summary["mean"]["acc30"] == pytest.approx((0.75 + 1.0) / 2)
    assert summary["global"]["acc30"] == pytest.approx(4 / 5)
    assert summary["mean"]["mederr"] == pytest.approx((0.0 + 10.0) / 2)


def test_format_table_has_one_row_per_class_then_mean_and_global():
    rng = np.random.default_rng()
    errors, names = random_errors(rng, 80)
    summary = summarize(errors, names)
    lines = format_table(summary).splitlines()
    assert lines[0].split() == ["class", "n", "acc30", "mederr"]
    body = [line.split() for line in lines[2:]]
    assert [row[0] for row in body] == [*summary["classes"], "mean", "global"]
    for row, (name, stats) in zip(body, summary["classes"].items(), strict=False):
        assert row == [name, str(stats["n"]), f"{stats['acc30']:.3f}", f"{stats['mederr']:.2f}"]
    assert body[-2] == ["mean", f"{summary['mean']['acc30']:.3f}", f"{summary['mean']['mederr']:.2f}"]
    assert len({len(line) for line in lines}) == 1, "fixed-width rows"


def test_rotation_errors_match_scipy():
    rng = np.random.default_rng()
    pred = np.stack([rng.uniform(0, 360, 64), rng.uniform(-90, 90, 64), rng.uniform(-180, 180, 64)], -1)
    gt = np.stack([rng.uniform(0, 360, 64), rng.uniform(-90, 90, 64), rng.uniform(-180, 180, 64)], -1)

    def rotation(angles):
        a, e, i = angles.T[:, :, None]
        return (
            Rotation.from_euler("z", i, degrees=True)
            * Rotation.from_euler("x", e - 90.0, degrees=True)
            * Rotation.from_euler("z", -a, degrees=True)
        )

    expected = np.rad2deg((rotation(pred).inv() * rotation(gt)).magnitude())
    got = rotation_errors(pred, gt)
    assert got.dtype == np.float64 and got.shape == (64,)
    np.testing.assert_allclose(got, expected, atol=1e-3)


@pytest.mark.parametrize(
    "errors, names, message",
    [
        ([], [], "empty"),
        ([1.0, np.nan], ["a", "b"], "NaN errors, first at index 1"),
        ([[1.0, 2.0]], [["a", "b"]], "1-D"),
        ([1.0, 2.0], ["a"], "does not match"),
    ],
)
def test_bad_input_raises_clear_errors(errors, names, message):
    with pytest.raises(ValueError, match=message):
        summarize(np.asarray(errors), np.asarray(names))


def test_class_mean_over_a_group_of_classes():
    from pcjax.metrics import class_mean

    summary = summarize(np.array([0.0, 90.0, 10.0, 50.0]), np.array(["car", "car", "boat", "bus"]))
    got = class_mean(summary, ["car", "boat", "absent"])
    assert got == {"classes": 2, "acc30": pytest.approx((0.5 + 1.0) / 2), "mederr": pytest.approx((45.0 + 10.0) / 2)}
    with pytest.raises(ValueError, match="none of the classes"):
        class_mean(summary, ["absent"])


def test_azimuth_errors_are_circular():
    from pcjax.metrics import azimuth_errors

    pred = np.array([[350.0, 0, 0], [10.0, 5, 5], [180.0, 0, 0], [90.0, 0, 0]])
    gt = np.array([[10.0, 0, 0], [350.0, -5, 0], [0.0, 0, 0], [90.0, 40, 40]])
    np.testing.assert_allclose(azimuth_errors(pred, gt), [20.0, 20.0, 180.0, 0.0])
