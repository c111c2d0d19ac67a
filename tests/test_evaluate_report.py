"""The evaluation report's layout (the paper's tables with this run's row) and the dataset protocols behind it."""

import numpy as np

from pcjax import datasets, evaluation, metrics, report
from pcjax.data import table as tables


def summary_of(classes_and_errors: dict):
    names = [name for name, errors in classes_and_errors.items() for _ in errors]
    errors = [e for values in classes_and_errors.values() for e in values]
    return metrics.summarize(np.array(errors, float), np.array(names))


def test_pix3d_rows_are_the_papers_methods_then_this_run_with_mean_and_global():
    paper = evaluation.read_paper_tables(section="pix3d")
    summary = summary_of({c: [10.0, 40.0] if c == "tool" else [5.0] for c in tables.PIX3D_CLASSES})
    content = report.report_content(
        summary,
        paper_classes=evaluation.paper_classes(paper, "pix3d"),
        paper=evaluation.paper_rows(paper, "pix3d", prefix=None),
        label="this run (GT boxes)",
    )
    assert content["columns"] == [*tables.PIX3D_CLASSES, "mean", "global"]
    markdown = report.evaluation_markdown({**content, "title": "pix3d", "settings": [("boxes", "ground truth")]})
    acc30 = markdown.split("## Acc30")[1].split("##")[0].strip().splitlines()
    assert acc30[2].split(" | ")[0] == "| method"  # header, separator, then the rows
    assert [line.split(" | ")[0] for line in acc30[4:]] == [
        "| PoseContrast (GT boxes)",
        "| PoseContrast (pred boxes)",
        "| PoseFromShape (GT boxes, uses 3D)",
        "| PoseFromShape (pred boxes, uses 3D)",
        "| 3DPoseLite (GT boxes, uses 3D)",
        "| **this run (GT boxes)**",
    ]
    gt_row = acc30[4].strip("| ").split(" | ")
    assert gt_row[1:] == ["0.09", "0.18", "0.81", "0.68", "0.78", "0.68", "0.54", "0.97", "0.86", "0.62", "0.80"]
    ours = acc30[-1].strip("| ").split(" | ")
    assert ours[1] == "0.500" and ours[-2] == f"{(0.5 + 8) / 9:.3f}" and ours[-1] == f"{9 / 10:.3f}"
    mederr = markdown.split("## MedErr")[1].split("##")[0]
    assert "| PoseContrast (GT boxes) | – |" in mederr  # the paper reports no Pix3D MedErr


def test_pascal3d_has_no_global_column_and_a_missing_class_is_noted():
    paper = evaluation.read_paper_tables()
    summary = summary_of({c: [20.0] for c in tables.PASCAL3D_CLASSES[1:]})
    content = report.report_content(
        summary,
        paper_classes=evaluation.paper_classes(paper, "pascal3d"),
        paper=evaluation.paper_rows(paper, "pascal3d", prefix=None),
    )
    assert content["columns"] == [*tables.PASCAL3D_CLASSES, "mean"]
    assert content["ours"]["mean"]["classes"] == 11
    assert any("1 of the paper's 12 classes are not in this run (aeroplane)" in note for note in content["notes"])
    assert list(content["paper"])[0] == "PoseContrast"


def objectnet3d_table():
    rows = []
    for k, (name, split) in enumerate([("bed", "val"), ("knife", "val"), ("chair", "val"), ("chair", "train")]):
        rows.append(tables.table_row(
            source="object3d", set=split, cls_name=name, im_name=f"{k}", object=0, cad_index="1",
            im_path=f"{k}.jpg", azimuth=10.0, elevation=5.0, inplane_rotation=0.0, left=0, upper=0, right=10,
            lower=10, distance=1.0,
        ))  # fmt: skip
    return tables.from_columns({c: [row[c] for row in rows] for c in tables.COLUMNS})


def test_objectnet3d_evaluates_every_val_class_and_reports_novel_base_and_all_means():
    entry, table = datasets.DATASETS["objectnet3d"], objectnet3d_table()
    assert sorted(datasets.testing_rows(entry, table)["cls_name"]) == ["bed", "chair", "knife"]
    assert list(entry.eval_groups(table)) == ["novel"]  # train.py's validation is unchanged: novel classes only
    summary = summary_of({"bed": [10.0], "knife": [50.0], "chair": [20.0]})
    paper = evaluation.read_paper_tables()
    content = report.report_content(
        summary,
        paper_classes=evaluation.paper_classes(paper, "objectnet3d_novel"),
        paper=evaluation.paper_rows(paper, "objectnet3d_novel", prefix=None),
        class_groups=entry.class_groups(table),
    )
    assert content["columns"] == [*tables.OBJECTNET3D_NOVEL_CLASSES, "mean"]
    assert content["ours"]["mean"] == {"classes": 2, "acc30": 0.5, "mederr": 30.0}  # over the novel classes
    groups = content["class_groups"]
    assert list(groups) == ["novel", "base", "all"]
    assert groups["base"] == {"classes": 1, "acc30": 1.0, "mederr": 20.0}
    assert groups["all"]["classes"] == 3 and groups["all"]["mederr"] == (10.0 + 50.0 + 20.0) / 3
    assert "## Class means" in report.evaluation_markdown({**content, "title": "o", "settings": []})


def test_without_a_paper_section_the_columns_are_the_run_classes_mean_and_global():
    content = report.report_content(summary_of({"b": [1.0], "a": [50.0]}))
    assert content["columns"] == ["a", "b", "mean", "global"] and content["paper"] == {}
    assert content["metrics"] == ["acc30", "mederr"]
