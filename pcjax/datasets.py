"""The dataset registry: everything pcjax knows about a dataset, in one entry.

A `Dataset` names its table file under the data root, its classes in the paper's order, the key of its section of
the paper's figures, which rows it trains on and which it evaluates (in named groups), and how its table is made:
rendered (the built-in sets) or built from a raw download (a `Builder`: the function, the download's list files and
the row rules of its report). Adding a dataset, raw ones included, is one entry of `DATASETS`: the command lines
(train.py, evaluate.py, python -m pcjax.data.build) and their help read the registry. Any other annotation table (a
CSV path) is the generic "table" kind.
"""

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pcjax.data import table as tables


def _default_train_rows(table, *, shot=None, seed=0):
    return tables.select(table, split="train", shot=shot, seed=seed)


def _default_eval_groups(table) -> dict:
    return {"val": tables.select(table, split="val")}


@dataclass(frozen=True)
class Builder:
    """How `python -m pcjax.data.build` makes a dataset's table from its raw download.

    function: "module:function", f(raw_root, *, strict, progress) -> (table, report); pcjax.data.build's builders
        collect rows and report with `pcjax.data.build.Collector`, which reads the rules below.
    inputs: the download's files the builder reads besides per-image annotations (paths under the raw root): what
        the table and report written must not overwrite.
    questionable: the row checks (names of tables.FLAG_REASONS) whose rows are kept and counted, or dropped with
        --strict.
    always_dropped: reasons of the objects always left out; images_skipped: reasons of the images skipped (counted).
    """

    function: str
    inputs: tuple = ()
    questionable: tuple = tables.FLAG_REASONS
    always_dropped: tuple = ()
    images_skipped: tuple = ()


@dataclass(frozen=True)
class Dataset:
    """One dataset.

    table_file: the annotation table under --data-root (as `python -m pcjax.data.build` writes it).
    classes: callable(table) -> class names in the paper's order (classes absent from it follow, sorted).
    paper_key: section of pcjax/paper_tables.json, or None.
    train_rows: callable(table, shot=, seed=) -> training rows, or None when the dataset is test-only.
    eval_groups: callable(table) -> {group name: rows} evaluated and reported separately (by train.py).
    test_rows: callable(table) -> the rows evaluate.py evaluates, or None: the eval groups together.
    class_groups: callable(table) -> {group name: classes} whose class means evaluate.py reports beside the mean
        over all classes (ObjectNet3D: novel, base, all).
    builder: a `Builder` making the table from the raw download, or None.
    render: "module:function" rendering the whole dataset into --data-root when its table is absent (the built-in
        synthetic sets): f(root, *, images, progress) -> table path; or None.
    """

    name: str
    table_file: str
    classes: Callable = lambda table: ()
    paper_key: str | None = None
    train_rows: Callable | None = _default_train_rows
    eval_groups: Callable = _default_eval_groups
    test_rows: Callable | None = None
    class_groups: Callable = lambda table: {}
    builder: Builder | None = None
    render: str | None = None
    test_only_reason: str = ""


def _objectnet3d_train(table, *, shot=None, seed=0):
    return tables.zero_shot_train(table) if shot is None else tables.few_shot_train(table, shot, seed)


def _synthetic_train(table, *, shot=None, seed=0):
    from pcjax.data import synthetic

    return tables.select(table, split="train", exclude=synthetic.UNSEEN_CLASSES, shot=shot, seed=seed)


def _objectnet3d_class_groups(table) -> dict:
    novel = tables.OBJECTNET3D_NOVEL_CLASSES
    return {
        "novel": novel,
        "base": tables.objectnet3d_base_classes(table),
        "all": tables.objectnet3d_classes(table),
    }


def _synthetic_class_groups(table) -> dict:
    from pcjax.data import synthetic

    present = np.unique(table["cls_name"]).tolist()
    return {"seen": [c for c in present if c not in synthetic.UNSEEN_CLASSES], "unseen": synthetic.UNSEEN_CLASSES}


def _synthetic_groups(table) -> dict:
    from pcjax.data import synthetic

    rows = tables.select(table, split="val")
    unseen = np.isin(rows["cls_name"], synthetic.UNSEEN_CLASSES)
    return {"seen": tables.rows_take(rows, np.flatnonzero(~unseen)), "unseen": tables.rows_take(rows, unseen)}


def _procedural_train(table, *, shot=None, seed=0):
    from pcjax.data import procedural

    novel = [c for c in np.unique(table["cls_name"]).tolist() if procedural.is_novel(c)]
    return tables.select(table, split="train", exclude=novel, shot=shot, seed=seed)


def _procedural_class_groups(table) -> dict:
    from pcjax.data import procedural

    present = np.unique(table["cls_name"]).tolist()
    return {
        "base": [c for c in present if not procedural.is_novel(c)],
        "novel": [c for c in present if procedural.is_novel(c)],
    }


def _procedural_groups(table) -> dict:
    from pcjax.data import procedural

    rows = tables.select(table, split="val")
    novel = np.array([procedural.is_novel(c) for c in rows["cls_name"].tolist()], dtype=bool)
    return {
        "base": tables.rows_take(rows, np.flatnonzero(~novel)),
        "novel": tables.rows_take(rows, np.flatnonzero(novel)),
    }


_VOC_LISTS = "PASCAL/VOCdevkit/VOC2012/ImageSets/Main"  # Pascal3D+'s copy of VOC2012's per-class image lists
_NOT_ZERO_VIEWPOINT = tuple(reason for reason in tables.FLAG_REASONS if reason != "zero_viewpoint")

DATASETS = {
    d.name: d
    for d in (
        Dataset(
            "pascal3d",
            "Pascal3D.csv",
            classes=lambda table: tables.PASCAL3D_CLASSES,
            paper_key="pascal3d",
            builder=Builder(  # only Pascal3D+'s reference script has an all-zero viewpoint test
                "pcjax.data.build:build_pascal3d",
                inputs=tuple(f"{_VOC_LISTS}/{cls}_val.txt" for cls in tables.PASCAL3D_CLASSES),
                always_dropped=("no_viewpoint",),
            ),
        ),
        Dataset(
            "objectnet3d",
            "ObjectNet3D.csv",
            classes=tables.objectnet3d_classes,
            paper_key="objectnet3d_novel",
            train_rows=_objectnet3d_train,
            eval_groups=lambda table: {"novel": tables.zero_shot_eval(table)},
            test_rows=lambda table: tables.select(table, split="val"),
            class_groups=_objectnet3d_class_groups,
            builder=Builder(
                "pcjax.data.build:build_objectnet3d",
                inputs=tuple(f"Image_sets/{subset}.txt" for subset in ("train", "val", "test")),
                questionable=_NOT_ZERO_VIEWPOINT,
                always_dropped=("no_viewpoint",),
                images_skipped=("missing_annotation",),
            ),
        ),
        Dataset(
            "pix3d",
            "Pix3D.csv",
            classes=lambda table: tables.PIX3D_CLASSES,
            paper_key="pix3d",
            train_rows=None,
            builder=Builder("pcjax.data.build:build_pix3d", inputs=("pix3d.json",), questionable=_NOT_ZERO_VIEWPOINT),
            test_only_reason="Pix3D is test-only in the paper: train on Pascal3D+, then run evaluate.py on Pix3D",
        ),
        Dataset(
            "synthetic",
            "annotations.csv",
            train_rows=_synthetic_train,
            eval_groups=_synthetic_groups,
            class_groups=_synthetic_class_groups,
            render="pcjax.data.synthetic:build_default",
        ),
        Dataset(
            "procedural",
            "annotations.csv",
            train_rows=_procedural_train,
            eval_groups=_procedural_groups,
            class_groups=_procedural_class_groups,
            render="pcjax.data.procedural:build_default",
        ),
    )
}
TABLE = Dataset("table", "")  # any annotation table given by its path


def _function(path: str):
    module, function = path.split(":")
    return getattr(importlib.import_module(module), function)


def renderer_of(entry: Dataset):
    """The function rendering `entry` into a folder: f(root, *, images, progress) -> table path."""
    if entry.render is None:
        raise ValueError(f"{entry.name} is not rendered: build its table with python -m pcjax.data.build")
    return _function(entry.render)


def builder_of(entry: Dataset):
    """The function building `entry`'s table from its raw download: f(raw_root, *, strict, progress) -> (table,
    report)."""
    if entry.builder is None:
        raise ValueError(f"{entry.name} has no builder")
    return _function(entry.builder.function)


def buildable() -> dict:
    """{name: Dataset} of the registered datasets built from a raw download (python -m pcjax.data.build)."""
    return {name: entry for name, entry in DATASETS.items() if entry.builder is not None}


def trainable() -> dict:
    """{name: Dataset} of the registered datasets that have training rows (train.py)."""
    return {name: entry for name, entry in DATASETS.items() if entry.train_rows is not None}


def resolve(dataset: str, data_root: str | None):
    """--dataset NAME|TABLE and --data-root -> (Dataset, table path, image root).

    A registered name reads DATA_ROOT/<table_file>; anything else must be a table file, its images relative to
    --data-root (default: the table's folder).
    """
    entry = DATASETS.get(dataset.lower())
    if entry is not None:
        if data_root is None:
            raise ValueError(f"--dataset {dataset} needs --data-root (the dataset's folder)")
        return entry, os.path.join(data_root, entry.table_file), data_root
    if not os.path.isfile(dataset):
        raise ValueError(
            f"--dataset {dataset!r} is neither a dataset name ({', '.join(DATASETS)}) nor an existing table file"
        )
    return TABLE, dataset, data_root if data_root is not None else os.path.dirname(os.path.abspath(dataset))


def training_rows(entry: Dataset, table, *, shot=None, seed=0):
    """The rows `entry` trains on; ValueError for a test-only dataset."""
    if entry.train_rows is None:
        raise ValueError(entry.test_only_reason or f"{entry.name} is test-only")
    return entry.train_rows(table, shot=shot, seed=seed)


def evaluation_rows(entry: Dataset, table):
    """All the rows `entry` evaluates (its groups concatenated, in group order)."""
    groups = list(entry.eval_groups(table).values())
    return {name: np.concatenate([g[name] for g in groups]) for name in tables.COLUMNS}


def testing_rows(entry: Dataset, table):
    """The rows evaluate.py evaluates on `entry` (ObjectNet3D: the val split of all 100 classes, as the reference's
    test script; others: the evaluation groups together)."""
    return evaluation_rows(entry, table) if entry.test_rows is None else entry.test_rows(table)


def class_order(entry: Dataset, table) -> tuple:
    """Class names of `table` in the paper's order, then the others sorted."""
    known = tuple(entry.classes(table))
    present = set(np.unique(table["cls_name"]).tolist())
    return tuple(c for c in known if c in present) + tuple(sorted(present - set(known)))
