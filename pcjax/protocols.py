"""The evaluate command's work, as library calls: the paper's protocols on a dataset, and prediction on images.

`evaluate.py` parses the command line into `EvaluateOptions` and calls `evaluate_dataset` or `predict_images`;
users can call them the same way. Messages go through `say` (default: print); errors are raised.
"""

import math
import os
from dataclasses import dataclass

from pcjax.cli import at_least, check_fields, option
from pcjax.limits import MIN_IMAGE_SIZE

SPLITS = ("val", "all")
PRECISIONS = ("f32", "bf16")


def _degrees(value) -> bool | str:
    """Field check of an angle threshold or bin: in (0, 180] degrees."""
    return 0 < value <= 180 or "must be in (0, 180] degrees"


@dataclass(frozen=True)
class EvaluateOptions:
    """What to evaluate and how: one field per option of evaluate.py, whose command line is generated from them
    (pcjax.cli.add_field_options); docs/evaluation.md. Checked when built: ValueError naming the option."""

    weights: str = option(help="weights file, checkpoint folder or run folder")
    dataset: str | None = option(
        None, "a registered dataset name (a wrong one is refused with the list) or TABLE.csv", metavar="DATASET"
    )
    data_root: str | None = option(None, "dataset folder (image paths in the table are relative to it)")
    split: str = option("val", "rows to evaluate (val: the dataset's protocol)", choices=SPLITS)
    classes: list[str] | None = option(None, "evaluate only these classes", nargs="+")
    images: list[str] | None = option(None, "predict on these images instead of a dataset", nargs="+", metavar="IMAGE")
    boxes: str | None = option(None, "COCO-style detections to crop with", metavar="DETECTIONS.json")
    min_score: float = option(0.0, "ignore detections scored below this")
    flip_aggregation: bool = option(
        False, "also predict on the mirrored crop, keep the more confident azimuth (the reference's --AggFlip)"
    )
    thresholds: list[float] = option(
        [], "also report Acc at these thresholds in degrees (Acc30 always)", check=_degrees, nargs="+", metavar="DEG"
    )
    tsne: bool = option(False, "t-SNE of encoder features (needs pcjax[tsne])")
    tsne_bin: float = option(15.0, "azimuth bin of the t-SNE colours (deg)", check=_degrees)
    skip_bad: bool = option(False, "leave out missing or undecodable images (counted)")
    drop_outside_boxes: bool = option(False, "leave out objects whose box is not inside their image (counted)")
    image_size: int | None = option(
        None, "crop size (default: the training size, else 224)", check=at_least(MIN_IMAGE_SIZE)
    )
    bs: int = option(64, "batch size", check=at_least(1))
    workers: int = option(2, "image loading threads", check=at_least(1))
    fold: bool = option(True, "fold batch norm into the convolutions (--no-fold keeps them apart)")
    precision: str = option(
        "f32", "bf16: the network in bfloat16 (weights and activations; bins decoded in float32)", choices=PRECISIONS
    )
    out: str | None = option(
        None, "output folder (default: eval-<dataset>-<split>[-flip][-<detections>]/ beside the weights; viewpoints/)"
    )
    paper_tables: str | None = option(None, "paper figures JSON (default: the copy shipped with pcjax)")

    def __post_init__(self):
        check_fields(self)
        if (self.dataset is None) == (self.images is None):
            raise ValueError("give either --dataset (evaluate on a dataset) or --images (predict on images)")
        if self.images and self.tsne:
            raise ValueError("--tsne needs --dataset (it colours objects by their ground-truth azimuth)")


def default_out(weights: str, dataset: str, split: str, flip: bool = False, boxes: str | None = None) -> str:
    """eval-<dataset name or table stem>-<split>[-flip][-<detections stem>]/ beside the weights (inside a run or
    checkpoint folder): each dataset and protocol keeps its own report."""
    folder = weights if os.path.isdir(weights) else os.path.dirname(os.path.abspath(weights))
    name = f"eval-{os.path.splitext(os.path.basename(dataset))[0].lower()}-{split}"
    name += "-flip" if flip else ""
    name += f"-{os.path.splitext(os.path.basename(boxes))[0]}" if boxes else ""
    return os.path.join(folder, name)


DATASET_OUTPUTS = ("eval.json", "report.md", "predictions.csv", "eval.png", "azimuth_errors.png")
DATASET_OUTPUTS += ("error_vs_azimuth.png", "tsne.png")
IMAGE_OUTPUTS = ("viewpoints.csv", "viewpoints.json")


def check_outputs_apart(out: str, names, inputs) -> None:
    """ValueError before any work when a file evaluate writes (OUT/name for each of `names`) is one of `inputs`
    ((option, path) pairs), symlinks resolved (pcjax.cli.check_outputs_apart)."""
    from pcjax.cli import check_outputs_apart

    check_outputs_apart([("output", os.path.join(out, name)) for name in names], inputs)


def prepare_out(out: str) -> None:
    """Create the output folder and check that files can be written there, before any long work."""
    import tempfile

    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as error:
        raise OSError(f"{out}: cannot write the outputs there ({error.strerror or error})") from None


def check_tsne() -> None:
    import importlib.util

    if importlib.util.find_spec("sklearn") is None:
        raise ValueError("--tsne needs scikit-learn: pip install 'pcjax[tsne]'")


# ------------------------------------------------------------------------------------------------- datasets


def select_rows(args, entry, table, table_path):
    """The rows to evaluate: the dataset's protocol (or every row with --split all), --classes applied."""
    import numpy as np

    from pcjax import datasets
    from pcjax.data import table as tables

    rows = datasets.testing_rows(entry, table) if args.split == "val" else tables.select(table, split="all")
    if args.classes:
        known = set(np.unique(table["cls_name"]).tolist())
        unknown = [name for name in args.classes if name not in known]
        if unknown:
            listed = ", ".join(sorted(known)[:12]) + (", …" if len(known) > 12 else "")
            raise ValueError(
                f"{table_path}: unknown class {unknown[0]!r} in --classes (the table has {len(known)}: {listed})"
            )
        rows = tables.rows_take(rows, np.isin(rows["cls_name"], args.classes))
    if tables.num_rows(rows) == 0:
        raise ValueError(f"{table_path}: no rows to evaluate (split {args.split}, classes {args.classes})")
    return rows


def leave_out_bad_rows(args, rows, root, table_path):
    """Startup image checks (headers only) -> (rows kept, {"outside_boxes": n, "bad_images": [paths],
    "bad_image_objects": n}); ValueError naming the table and the first bad object unless the option allows."""
    from pcjax.data import table as tables

    check = tables.check_images(rows, root, table_path)
    unreadable, outside = check.reasons == "missing_image", check.reasons == "box_outside_image"
    total = tables.num_rows(rows)
    first = lambda mask: check.message(int(mask.argmax()))
    if unreadable.any() and not args.skip_bad:
        raise ValueError(
            f"{first(unreadable)}; {int(unreadable.sum())} of {total} objects have a "
            "missing or unreadable image (--skip-bad leaves them out)"
        )
    if outside.any() and not args.drop_outside_boxes:
        raise ValueError(
            f"{first(outside)}; {int(outside.sum())} of {total} boxes are not inside "
            "their image (--drop-outside-boxes leaves them out)"
        )
    left_out = {
        "outside_boxes": int(outside.sum()),
        "bad_images": sorted({os.path.join(root, p) for p in rows["im_path"][unreadable]}),
        "bad_image_objects": int(unreadable.sum()),
    }
    return tables.rows_take(rows, ~(outside | unreadable)), left_out


def match_detections(args, table, rows, root):
    """--boxes: each object's detection (pcjax.detections.match_objects); detections are looked up in the whole
    table, so one of an image the table lacks is an error, and so is a box more than limits.MAX_BOX_AREA_RATIO
    times its image's area (from the image header; crops are clipped to the image)."""
    from pcjax import detections, limits
    from pcjax.data import table as tables

    found = detections.read_detections(args.boxes)
    images = detections.resolve_images(found, table["im_path"], table["im_name"], path=args.boxes)
    kept = [(d, image) for d, image in zip(found, images, strict=True) if d["score"] >= args.min_score]
    sizes = {}
    for d, image in kept:
        size = sizes.setdefault(image, tables.image_size(os.path.join(root, image)))
        if size is not None:  # unreadable images are reported (or left out) by leave_out_bad_rows
            limits.check_box_area(d["box"], size, f"{args.boxes}: entry {d['entry']} (image {image!r})")
    by_image = detections.group_by_image([d for d, _ in kept], [image for _, image in kept])
    return detections.match_objects(tables.boxes_of(rows), rows["im_path"], by_image)


def evaluate_dataset(args: EvaluateOptions, say=print) -> int:
    from pcjax import datasets, evaluation, report
    from pcjax.data import loader
    from pcjax.data import table as tables
    from pcjax.files import atomic_write_bytes, atomic_write_json
    from pcjax.runlog import Progress

    # every input read and every output prepared before the long work
    entry, table_path, root = datasets.resolve(args.dataset, args.data_root)
    out = args.out or default_out(args.weights, args.dataset, args.split, args.flip_aggregation, args.boxes)
    inputs = [("--dataset", table_path), ("--weights", args.weights), ("--boxes", args.boxes)]
    check_outputs_apart(out, DATASET_OUTPUTS, [*inputs, ("--paper-tables", args.paper_tables)])
    paper = evaluation.read_paper_tables(args.paper_tables, entry.paper_key)
    if args.tsne:
        check_tsne()
    table = tables.read_table(table_path, root=root)
    if repeated := tables.duplicate_rows(table):
        say(f"warning: {table_path}: {repeated} rows repeat an earlier row exactly (each is counted as often)")
    rows = select_rows(args, entry, table, table_path)
    params, state, info = evaluation.load_weights(args.weights, args.image_size)
    image_size = info["image_size"]
    prepare_out(out)
    rows, left_out = leave_out_bad_rows(args, rows, root, table_path)
    matches = match_detections(args, table, rows, root) if args.boxes else None
    order = datasets.class_order(entry, table)
    thresholds = sorted({30.0, *args.thresholds})
    say(
        f"weights {info['source']} ({info['arch']}), {tables.num_rows(rows)} objects of {table_path}, "
        f"{image_size} px, {'detected boxes ' + args.boxes if args.boxes else 'ground-truth boxes'}"
        f"{', flip aggregation' if args.flip_aggregation else ''}"
    )

    count = tables.num_rows(rows) if matches is None else int(matches["matched"].sum())
    try:
        evaluated = evaluation.evaluate_protocol(
            params,
            state,
            rows,
            root,
            order=order,
            thresholds=thresholds,
            matches=matches,
            batch_size=args.bs,
            image_size=image_size,
            workers=args.workers,
            flip_aggregation=args.flip_aggregation,
            features=args.tsne,
            skip_bad=args.skip_bad,
            fold_batch_norm=args.fold,
            precision=args.precision,
            progress=Progress(count, label="evaluating", every_s=5.0, skip_first=True),
        )
    except loader.BadImageError as error:
        raise ValueError(f"{error} (--skip-bad leaves such images out)") from None
    left_out["bad_images"] = sorted({*left_out["bad_images"], *evaluated["bad_paths"]})
    left_out["bad_image_objects"] += evaluated["bad_objects"]

    summary = evaluated["summary"]
    layout = report_layout(args, entry, table, paper, evaluated, info, table_path, image_size, left_out)
    markdown = report.evaluation_markdown(layout)
    say("\n" + markdown)
    result = {
        "weights": info["source"],
        "arch": info["arch"],
        "table": table_path,
        "split": args.split,
        "image_size": image_size,
        "precision": args.precision,
        "boxes": args.boxes or "ground truth",
        "flip_aggregation": args.flip_aggregation,
        "thresholds": thresholds,
        "summary": summary,
        "class_groups": layout["class_groups"],
        "paper": layout["paper"],
        "detection": layout["detection"],
        "left_out": left_out,
        "images_per_s": None if math.isnan(evaluated["images_per_s"]) else evaluated["images_per_s"],
    }
    atomic_write_json(os.path.join(out, "eval.json"), result)
    atomic_write_bytes(os.path.join(out, "report.md"), markdown.encode())
    records = evaluation.object_records(evaluated)
    report.write_csv(os.path.join(out, "predictions.csv"), records)
    write_figures(args, out, evaluated, order, layout, os.path.basename(table_path))
    say(f"wrote {out}/: report.md, eval.json, predictions.csv and figures")
    return 0


def report_layout(args, entry, table, paper, evaluated, info, table_path, image_size, left_out) -> dict:
    """report.evaluation_markdown's input (report.report_content plus title and settings) and "detection"."""
    from pcjax import detections, evaluation, report

    summary = evaluated["summary"]
    label = f"this run ({'pred' if args.boxes else 'GT'} boxes{', flip' if args.flip_aggregation else ''})"
    layout = report.report_content(
        summary,
        paper_classes=evaluation.paper_classes(paper, entry.paper_key),
        paper=evaluation.paper_rows(paper, entry.paper_key, prefix=None),
        class_groups=entry.class_groups(table),
        label=label,
    )
    settings = [
        ("weights", f"{info['source']} ({info['arch']})"),
        ("table", f"{table_path} (split {args.split})"),
        ("objects evaluated", str(summary["global"]["n"])),
        ("crop size", f"{image_size} px"),
    ]
    layout["detection"] = None
    if evaluated["matches"] is not None:
        matched = evaluated["matches"]["matched"]
        acc_d = detections.detection_accuracy(evaluated["matches"]["iou"])
        layout["detection"] = {"acc_d50": acc_d, "matched": int(matched.sum()), "unmatched": int((~matched).sum())}
        settings += [("boxes", f"detections {args.boxes} (score >= {args.min_score:g})"), ("Acc_D0.5", f"{acc_d:.3f}")]
        layout["notes"].append(
            f"{int((~matched).sum())} objects have no overlapping detection: each counts as a 180° error"
        )
    else:
        settings.append(("boxes", "ground truth"))
    settings.append(("flip aggregation", "yes" if args.flip_aggregation else "no"))
    rate = evaluated["images_per_s"]
    settings.append(("speed", "–" if math.isnan(rate) else f"{rate:.1f} crops/s"))
    if left_out["bad_image_objects"] or left_out["outside_boxes"]:
        settings.append(
            (
                "left out",
                f"{left_out['bad_image_objects']} objects in {len(left_out['bad_images'])} "
                f"bad images; {left_out['outside_boxes']} boxes outside their image",
            )
        )
        layout["notes"] += [f"bad image: {path}" for path in left_out["bad_images"][:20]]
    name = entry.name if entry.name != "table" else os.path.basename(table_path)
    return {**layout, "title": f"{name}: viewpoint evaluation", "settings": settings}


def write_figures(args, out, evaluated, order, layout, title) -> None:
    """eval.png (bar chart beside the paper's PoseContrast rows), azimuth_errors.png, error_vs_azimuth.png and
    with --tsne tsne.png."""
    from pcjax import metrics, report
    from pcjax.data import table as tables

    rows, errors, predicted = evaluated["rows"], evaluated["errors"], evaluated["predicted"]
    gt = tables.angles_of(rows)
    paper = {name: row for name, row in layout["paper"].items() if name.startswith("PoseContrast")}
    report.bar_chart(os.path.join(out, "eval.png"), {layout["label"]: evaluated["summary"]}, title, paper)
    azimuth = metrics.azimuth_errors(evaluated["angles"][predicted], gt[predicted])
    report.azimuth_histograms(os.path.join(out, "azimuth_errors.png"), azimuth, rows["cls_name"][predicted], order)
    report.error_against_azimuth(os.path.join(out, "error_vs_azimuth.png"), gt[:, 0], errors)
    if args.tsne:
        feats = evaluated["features"][predicted]
        report.tsne_plot(os.path.join(out, "tsne.png"), feats, gt[predicted, 0], bin_deg=args.tsne_bin, title=title)


# --------------------------------------------------------------------------------------------------- images


def predict_images(args: EvaluateOptions, say=print) -> int:
    import numpy as np

    from pcjax import detections, drawing, evaluation, fold, inference, model, report
    from pcjax.data import loader
    from pcjax.data import table as tables
    from pcjax.files import atomic_write_bytes, atomic_write_json

    out = args.out or "viewpoints"
    names = set()  # one drawing per image, named after it (-2, -3, … for repeated names)
    pngs = [
        unique_name(os.path.splitext(os.path.basename(path))[0] + "_viewpoint", names) + ".png" for path in args.images
    ]
    inputs = [("--weights", args.weights), ("--boxes", args.boxes), *(("--images", path) for path in args.images)]
    check_outputs_apart(out, [*IMAGE_OUTPUTS, *pngs], inputs)
    params, state, info = evaluation.load_weights(args.weights, args.image_size)
    if args.fold:
        params, state = fold.fold_model(params, state)
    params = model.cast_floats(params, model.PRECISIONS[args.precision])
    image_size = info["image_size"]
    prepare_out(out)
    bad = [path for path in args.images if tables.image_size(path) is None]
    if bad and not args.skip_bad:
        raise ValueError(f"{bad[0]}: image is missing or unreadable (--skip-bad leaves such images out)")
    by_image = {}
    if args.boxes:
        found = detections.read_detections(args.boxes)
        images = detections.resolve_images(found, args.images, path=args.boxes)
        kept = [(d, image) for d, image in zip(found, images, strict=True) if d["score"] >= args.min_score]
        by_image = detections.group_by_image([d for d, _ in kept], [image for _, image in kept])

    records = []
    for path, png in zip(args.images, pngs, strict=True):
        if path in bad:
            continue
        try:
            image = loader.load_image(path)
        except loader.BadImageError as error:
            if not args.skip_bad:
                raise ValueError(f"{error} (--skip-bad leaves such images out)") from None
            bad.append(path)
            continue
        boxes = None
        if args.boxes:
            boxes = by_image.get(path, {"boxes": np.zeros((0, 4))})["boxes"]
            inference.check_boxes(boxes, image.shape, where=f"{args.boxes}: detections of {path}")
        got = inference.predict_objects(
            params,
            state,
            image,
            boxes,
            image_size=image_size,
            batch_size=args.bs,
            flip_aggregation=args.flip_aggregation,
        )
        drawn = drawing.draw_viewpoints(image, got["boxes"], got["angles"])
        atomic_write_bytes(os.path.join(out, png), encode_png(drawn))
        for k in range(len(got["boxes"])):
            record = image_record(path, k, got, png)
            records.append(record)
            say(
                f"{path} object {k}: azimuth {record['azimuth']:.1f}° elevation {record['elevation']:.1f}° "
                f"in-plane {record['inplane']:.1f}° (confidences {record['conf_azimuth']:.2f} "
                f"{record['conf_elevation']:.2f} {record['conf_inplane']:.2f})"
            )
        if len(got["boxes"]) == 0:
            say(f"{path}: no detection")
    report.write_csv(os.path.join(out, "viewpoints.csv"), records, IMAGE_COLUMNS)
    atomic_write_json(
        os.path.join(out, "viewpoints.json"),
        {
            "weights": info["source"],
            "image_size": image_size,
            "precision": args.precision,
            "flip_aggregation": args.flip_aggregation,
            "boxes": args.boxes or "whole image",
            "objects": records,
            "bad_images": bad,
        },
    )
    if bad:
        say(f"left out {len(bad)} bad images: {', '.join(bad[:10])}{' …' if len(bad) > 10 else ''}")
    say(f"wrote {out}/: viewpoints.csv, viewpoints.json and {len(args.images) - len(bad)} PNG")
    return 0


IMAGE_COLUMNS = (
    "image",
    "object",
    "left",
    "upper",
    "right",
    "lower",
    "azimuth",
    "elevation",
    "inplane",
    "conf_azimuth",
    "conf_elevation",
    "conf_inplane",
    "mirrored",
    "drawing",
)


def image_record(path, k, got, png) -> dict:
    values = (path, k, *got["boxes"][k], *got["angles"][k], *got["confidence"][k], bool(got["mirrored"][k]), png)
    return {name: float(v) if hasattr(v, "dtype") else v for name, v in zip(IMAGE_COLUMNS, values, strict=True)}


def unique_name(stem: str, taken: set) -> str:
    name, k = stem, 1
    while name in taken:
        k += 1
        name = f"{stem}-{k}"
    taken.add(name)
    return name


def encode_png(image_rgb) -> bytes:
    import cv2

    ok, data = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("cannot encode PNG")
    return data.tobytes()
