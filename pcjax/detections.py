"""Detected boxes for coupled detection + viewpoint evaluation (the paper's Table 2 "pred boxes" rows).

Input: a COCO-style results file from any class-agnostic detector, a JSON list of
`{"image_id" or "file_name": …, "bbox": [x, y, w, h] (pixels), "score": …}`. Each detection's image is found
among the evaluated images by its path, then its name (`im_name`), then its file name, then its file name without
extension; a name that fits several images is refused (give the path).

Matching rule: each ground-truth object takes the detection of its image with the highest IoU (a tie goes to the
higher score, then to the earlier entry of the file); several objects may take the same detection. An object whose
image has no detection overlapping it (IoU 0) is unmatched and counts as a pose failure (rotation error 180°).
Acc_D0.5 is the fraction of objects whose matched IoU exceeds 0.5.
"""

import json
import math
import os

import numpy as np

UNMATCHED_ERROR_DEG = 180.0  # rotation error of an object without a detection


def _entry_box(entry, where: str):
    """(left, upper, right, lower) from a COCO bbox [x, y, w, h]; ValueError naming `where`."""
    bbox = entry["bbox"]
    if not isinstance(bbox, list) or len(bbox) != 4 or not all(_is_number(v) for v in bbox):
        raise ValueError(f"{where}: bbox must be 4 numbers [x, y, w, h], got {bbox!r}")
    x, y, w, h = (float(v) for v in bbox)
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise ValueError(f"{where}: bbox {bbox} is not finite")
    if w <= 0 or h <= 0:
        raise ValueError(f"{where}: bbox {bbox} has a negative or zero {'width' if w <= 0 else 'height'}")
    return (x, y, x + w, y + h)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def parse_detections(entries, path="<detections>") -> list:
    """Decoded COCO results (a list of dicts) -> list of {"entry": index, "image": key (str), "box": (left, upper,
    right, lower) pixels, "score": float}; ValueError naming `path` and the first bad entry."""
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected a JSON list of detections, got a {type(entries).__name__}")
    detections = []
    for index, entry in enumerate(entries):
        where = f"{path}: entry {index}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object with image_id or file_name, bbox and score, got {entry!r}")
        key = entry.get("file_name", entry.get("image_id"))
        if key is None or isinstance(key, bool | dict | list):
            raise ValueError(f"{where}: missing key 'image_id' or 'file_name'")
        for name in ("bbox", "score"):
            if name not in entry:
                raise ValueError(f"{where}: missing key {name!r}")
        if not _is_number(entry["score"]) or not math.isfinite(entry["score"]):
            raise ValueError(f"{where}: score must be a finite number, got {entry['score']!r}")
        box = _entry_box(entry, where)
        detections.append({"entry": index, "image": str(key), "box": box, "score": float(entry["score"])})
    return detections


def read_detections(path) -> list:
    """COCO-style results JSON file -> parse_detections; ValueError naming the file (and the entry)."""
    try:
        with open(path, encoding="utf-8") as f:
            entries = json.load(f)
    except OSError as error:
        raise ValueError(f"{path}: cannot read detections ({error.strerror or error})") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: detections are not UTF-8 text ({error.reason} at byte {error.start})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON (line {error.lineno} column {error.colno}: {error.msg})") from None
    return parse_detections(entries, path)


def _aliases(image: str, name: str | None):
    """Names a detection may use for an image, most specific first: its path, its name, file name, stem."""
    normalized = image.replace("\\", "/")
    base = os.path.basename(normalized)
    return (normalized, name, base, os.path.splitext(base)[0])


def resolve_images(detections, images, names=None, path="<detections>") -> list:
    """The image (an element of `images`) of each detection, by the rule of the module docstring.

    images: image paths (e.g. the table's im_path); names: their names (e.g. im_name), or None. ValueError naming
    `path` and the entry for a detection of an unknown image or of a name several images share.
    """
    images = [str(image) for image in images]
    names = [None] * len(images) if names is None else [str(name) for name in names]
    levels = [{}, {}, {}, {}]
    for image, name in dict(zip(images, names, strict=True)).items():
        for level, alias in zip(levels, _aliases(image, name), strict=True):
            if alias:
                level.setdefault(alias, set()).add(image)
    resolved = []
    for detection in detections:
        key = detection["image"].replace("\\", "/")
        found = next((level[key] for level in levels if key in level), None)
        where = f"{path}: entry {detection['entry']}"
        if found is None:
            raise ValueError(f"{where}: image {detection['image']!r} is not among the {len(set(images))} images")
        if len(found) > 1:
            raise ValueError(f"{where}: image {detection['image']!r} fits {len(found)} images, e.g. "
                             f"{sorted(found)[:2]}; give its path")  # fmt: skip
        resolved.append(next(iter(found)))
    return resolved


def group_by_image(detections, images) -> dict:
    """Detections and their resolved images -> {image: {"boxes": (M, 4), "scores": (M,), "entries": (M,)}}."""
    groups = {}
    for detection, image in zip(detections, images, strict=True):
        groups.setdefault(image, []).append(detection)
    return {
        image: {
            "boxes": np.array([d["box"] for d in group], np.float64).reshape(-1, 4),
            "scores": np.array([d["score"] for d in group], np.float64),
            "entries": np.array([d["entry"] for d in group], np.int64),
        }
        for image, group in groups.items()
    }


def box_iou(boxes_a, boxes_b):
    """(N, 4) and (M, 4) boxes (left, upper, right, lower) pixels -> (N, M) intersection over union."""
    a = np.asarray(boxes_a, np.float64).reshape(-1, 1, 4)
    b = np.asarray(boxes_b, np.float64).reshape(1, -1, 4)
    width = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
    height = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
    inter = width * height
    area = lambda box: (box[..., 2] - box[..., 0]) * (box[..., 3] - box[..., 1])
    union = area(a) + area(b) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def match_objects(gt_boxes, gt_images, by_image: dict) -> dict:
    """Each ground-truth object's detection, by the module's matching rule.

    gt_boxes: (N, 4) pixels; gt_images: (N,) image of each object; by_image: group_by_image's dict (detections of
    images absent from gt_images are ignored). Returns {"boxes": (N, 4) matched boxes (NaN when unmatched),
    "iou": (N,) IoU with the matched box (0 when unmatched), "matched": (N,) bool, "entry": (N,) index of the
    detection in its file (-1 when unmatched), "score": (N,) its score (NaN when unmatched)}.
    """
    gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
    count = len(gt_boxes)
    result = {
        "boxes": np.full((count, 4), np.nan),
        "iou": np.zeros(count),
        "matched": np.zeros(count, bool),
        "entry": np.full(count, -1, np.int64),
        "score": np.full(count, np.nan),
    }
    for k, (box, image) in enumerate(zip(gt_boxes, np.asarray(gt_images).astype(str), strict=True)):
        group = by_image.get(image)
        if group is None:
            continue
        iou = box_iou(box, group["boxes"])[0]
        best = np.lexsort((group["entries"], -group["scores"], -iou))[0]  # IoU, then score, then file order
        if iou[best] <= 0.0:
            continue
        result["boxes"][k], result["iou"][k], result["matched"][k] = group["boxes"][best], iou[best], True
        result["entry"][k], result["score"][k] = group["entries"][best], group["scores"][best]
    return result


def detection_accuracy(iou, threshold: float = 0.5) -> float:
    """Acc_D at `threshold`: the fraction of objects whose matched IoU exceeds it (unmatched objects have 0)."""
    iou = np.asarray(iou, np.float64)
    if iou.size == 0:
        raise ValueError("detection_accuracy: no objects")
    return float(np.mean(iou > threshold))
