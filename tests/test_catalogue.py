"""The procedural benchmark's catalogue command: its table, picture and timing on a small generator run."""

import json

import cv2
import pytest

from pcjax.data import procedural
from pcjax.experiments.catalogue.__main__ import main as catalogue_command


def test_catalogue_lists_every_class_with_its_scores_and_draws_fronts_at_azimuth_0(tmp_path):
    args = ["--out", str(tmp_path), "--classes", "5", "--images", "6", "--size", "32", "--workers", "1"]
    assert catalogue_command(args) == 0
    kept, rejected = procedural.generate(0, 5)
    text = (tmp_path / "catalogue.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| b") or line.startswith("| n")]
    assert [row.split(" | ")[0][2:] for row in rows] == [c.name for c in kept]
    for row, cls in zip(rows, kept, strict=True):
        assert f"| {cls.min_symmetry:.1f} |" in row and cls.template.structure in row
    assert f"{rejected} candidate templates rejected" in text
    picture = cv2.imread(str(tmp_path / "azimuth0.png"))
    assert picture.shape == (3 * 96, 5 * 96, 3)  # 4 base and 1 novel class, three instances each
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["classes"] == 5 and timing["render_images_per_s"] > 0 and timing["generate_s"] >= 0


def test_bad_arguments_are_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        catalogue_command(["--out", "x", "--classes", "0"])
    assert stop.value.code == 2
    error = capsys.readouterr().err
    assert "--classes" in error and len(error.strip().splitlines()) == 1
