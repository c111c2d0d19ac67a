"""Training and evaluation batches from an annotation table: decode, augment, batch, in a thread pool.

Every sample draws its randomness from its own generator seeded by (seed, epoch, row index), and the epoch's
order from (seed, epoch): batches are identical whatever the number of workers, a resumed epoch equals the tail
of the full one, and the shards of several processes put together are the one-process batch. Images are decoded
by OpenCV, which releases the GIL, as do the numpy operations on whole images; so threads share the work
(benchmarks/bench_loader.py compares them with processes).
"""

import collections
import concurrent.futures
import os

import cv2
import numpy as np

from pcjax import limits
from pcjax.data import augment
from pcjax.data import table as tables
from pcjax.pose import pose_views

_PERMUTATION_STREAM = 1
_SAMPLE_STREAM = 2


class BadImageError(OSError):
    """An image file that is missing or cannot be decoded; `path` names it."""

    def __init__(self, path, reason: str):
        super().__init__(f"{reason}: {path}")
        self.path = str(path)


def load_image(path):
    """Image file -> (H, W, 3) uint8 RGB, stored orientation (EXIF ignored, as PIL). Raises BadImageError."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as error:
        raise BadImageError(path, f"cannot read image ({error.strerror or error})") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise BadImageError(path, "cannot decode image")
    return image


def local_batch(bs: int, process_count: int = 1, local_devices: int = 1) -> int:
    """Samples per process of a global batch of `bs`. ValueError naming --bs unless it splits evenly over
    process_count processes of local_devices devices each (the one check of the batch size's split)."""
    if bs % (process_count * local_devices):
        raise ValueError(f"--bs {bs} must split evenly over {process_count} processes x {local_devices} local devices")
    return bs // process_count


def steps_per_epoch(num_rows: int, bs: int) -> int:
    """Number of full batches of `bs` rows in an epoch (the last incomplete batch is dropped)."""
    return num_rows // bs


def epoch_permutation(num_rows: int, seed: int, epoch: int):
    """(num_rows,) int64 order of the rows in epoch `epoch`, a function of (seed, epoch) only."""
    return np.random.default_rng([seed, epoch, 0, 0, _PERMUTATION_STREAM]).permutation(num_rows)


def sample_rng(seed: int, epoch: int, row: int, attempt: int = 0):
    """Generator of the augmentations of table row `row` in epoch `epoch` (attempt > 0: a replacement sample)."""
    return np.random.default_rng([seed, epoch, row, attempt, _SAMPLE_STREAM])


def train_views(image, box, angles_deg, rng, *, image_size=224, flip=True, rot=15.0, out=None):
    """The reference's training views of one object -> dict of (S, S, 3) float32 normalised images + labels.

    "original": box-jittered crop of the image, blurred first when both box sides exceed
    `augment.BLUR_MIN_BOX_SIDE` (with probability 0.5); "positive": an independent box-jittered crop of the unblurred
    image; "flipped" (if flip) and "rotated" (if rot, degrees, is not 0) are made from the original's crop, rotated
    by ±rot (sign drawn with probability 1/2). Each view is resized-and-padded then gets its own
    `augment.appearance_jitter`.
    Labels "angles_original", "angles_flipped", "angles_rotated": (3,) float64 degrees.
    out: optional dict of (S, S, 3) float32 arrays the views are written into (e.g. slots of a batch).
    """
    angles = np.asarray(angles_deg, dtype=np.float64)
    hw = image.shape[:2]
    source = image
    if min(box[2] - box[0], box[3] - box[1]) > augment.BLUR_MIN_BOX_SIDE:
        source = augment.gaussian_blur(image, rng)
    query = augment.crop(source, augment.jitter_box(box, hw, rng))
    positive = augment.crop(image, augment.jitter_box(box, hw, rng))

    def finish(view, name):
        destination = None if out is None else out[name]
        return augment.appearance_jitter(augment.resize_pad(view, image_size), rng, out=destination)

    views = {"positive": finish(positive, "positive")}
    if rot:
        phi = rot if rng.random() < 0.5 else -rot
        rotated, views["angles_rotated"] = augment.rotate(query, angles, phi)
        views["rotated"] = finish(rotated, "rotated")
    if flip:
        flipped, views["angles_flipped"] = augment.hflip(query, angles)
        views["flipped"] = finish(flipped, "flipped")
    views["original"] = finish(query, "original")
    views["angles_original"] = angles
    return views


def _run_batches(batch_specs, allocate, fill, workers: int, prefetch: int):
    """Yields (batch arrays, per-sample results) for each list of sample specs in batch_specs, in order.

    allocate(n) -> dict of arrays for n samples; fill(arrays, j, spec) writes sample j and returns a result.
    Samples run on `workers` threads (0: in the calling thread), at most `prefetch` batches ahead (>= 1).
    """
    if workers <= 0:
        for specs in batch_specs:
            arrays = allocate(len(specs))
            yield arrays, [fill(arrays, j, spec) for j, spec in enumerate(specs)]
        return
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pcjax-loader")
    pending = collections.deque()
    try:
        for specs in batch_specs:
            arrays = allocate(len(specs))
            pending.append((arrays, [pool.submit(fill, arrays, j, spec) for j, spec in enumerate(specs)]))
            if len(pending) > max(1, prefetch):
                arrays, futures = pending.popleft()
                yield arrays, [future.result() for future in futures]
        while pending:
            arrays, futures = pending.popleft()
            yield arrays, [future.result() for future in futures]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class BatchIterator:
    """Iterator over a loader's batches; `stats` reports bad images skipped in the batches yielded so far:
    {"skipped": number of samples replaced, "bad_paths": sorted list of the paths that failed}."""

    def __init__(self, batches, stats):
        self._batches = batches
        self.stats = stats

    def __iter__(self):
        return self

    def __next__(self):
        return next(self._batches)

    def close(self):
        """Stops the workers (pending samples are cancelled)."""
        self._batches.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


def _image_paths(table, data_root):
    return [os.path.join(data_root, path) for path in table["im_path"]]


def train_batches(
    table,
    data_root,
    *,
    bs,
    seed,
    epoch,
    image_size=224,
    flip=True,
    rot=15.0,
    start_step=0,
    workers=2,
    prefetch=4,
    process_index=0,
    process_count=1,
    skip_bad=False,
):
    """Training batches of epoch `epoch`, from step `start_step`, this process's shard -> BatchIterator of dicts.

    Each global batch holds bs rows of the epoch permutation; process p gets its p-th slice of
    b = bs // process_count samples (`local_batch`). A batch: "original", "positive", "flipped" (if flip), "rotated"
    (if rot, degrees, is not 0): (b, S, S, 3) float32 normalised; "angles_original", "angles_flipped",
    "angles_rotated": (b, 3) float32 degrees, dataset convention; "index": (b,) int64 table rows. See `train_views`.

    A missing or undecodable image raises BadImageError naming it, unless skip_bad: then the sample is replaced
    by the next readable row of the table (with its own augmentation generator) and counted in `.stats`.
    """
    num_rows = tables.num_rows(table)
    steps = steps_per_epoch(num_rows, bs)
    local = local_batch(bs, process_count)
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    if steps == 0:
        raise ValueError(f"table has {num_rows} rows, fewer than one batch of {bs}")
    if not 0 <= start_step <= steps:
        raise ValueError(f"start_step {start_step} not in [0, {steps}]")
    paths = _image_paths(table, data_root)
    boxes = tables.boxes_of(table)
    angles = tables.angles_of(table)
    order = epoch_permutation(num_rows, seed, epoch)
    posed = pose_views(flip=flip, rot=rot)
    views = [*posed, "positive"]
    labels = [f"angles_{name}" for name in posed]

    def allocate(n):
        arrays = {name: np.empty((n, image_size, image_size, 3), np.float32) for name in views}
        arrays.update({name: np.empty((n, 3), np.float32) for name in labels})
        arrays["index"] = np.empty((n,), np.int64)
        return arrays

    def fill(arrays, j, row):
        row, attempt, bad = int(row), 0, []
        while True:
            used = (row + attempt) % num_rows
            try:
                image = load_image(paths[used])
                break
            except BadImageError as error:
                if not skip_bad:
                    raise
                bad.append(error.path)
                attempt += 1
                if attempt == num_rows:
                    raise BadImageError(data_root, "no readable image in the table") from error
        rng = sample_rng(seed, epoch, row, attempt)
        sample = train_views(image, boxes[used], angles[used], rng, image_size=image_size, flip=flip, rot=rot)
        for name in views + labels:
            arrays[name][j] = sample[name]
        arrays["index"][j] = used
        return bad

    def batch_rows():
        for step in range(start_step, steps):
            first = step * bs + process_index * local
            yield order[first : first + local]

    stats = {"skipped": 0, "bad_paths": []}

    def generate():
        for arrays, bad_lists in _run_batches(batch_rows(), allocate, fill, workers, prefetch):
            bad = [path for paths_of_sample in bad_lists for path in paths_of_sample]
            if bad:
                stats["skipped"] += sum(1 for paths_of_sample in bad_lists if paths_of_sample)
                stats["bad_paths"] = sorted(set(stats["bad_paths"]) | set(bad))
            yield arrays

    return BatchIterator(generate(), stats)


def eval_batches(table, data_root, *, batch_size, image_size=224, flip=False, workers=2, boxes=None, prefetch=4):
    """Evaluation batches in table order (last one smaller) -> BatchIterator of dicts.

    "images": (b, S, S, 3) float32, crops of the ground-truth boxes (or of `boxes`, (N, 4) left, upper, right,
    lower, e.g. a detector's, clipped to the image: limits.clip_box) resized-and-padded and normalised
    (`augment.preprocess_crop`); with flip, "images_flipped": the horizontally flipped crops, flipped before
    resize-and-pad as the reference;
    "angles": (b, 3) float32 ground-truth degrees; "index": (b,) int64 table rows. Bad images raise BadImageError.
    """
    num_rows = tables.num_rows(table)
    paths = _image_paths(table, data_root)
    crop_boxes = tables.boxes_of(table) if boxes is None else np.asarray(boxes, dtype=np.float64)
    if crop_boxes.shape != (num_rows, 4):
        raise ValueError(f"boxes have shape {crop_boxes.shape}, expected ({num_rows}, 4)")
    angles = tables.angles_of(table)

    def allocate(n):
        arrays = {"images": np.empty((n, image_size, image_size, 3), np.float32)}
        if flip:
            arrays["images_flipped"] = np.empty((n, image_size, image_size, 3), np.float32)
        arrays["angles"] = np.empty((n, 3), np.float32)
        arrays["index"] = np.empty((n,), np.int64)
        return arrays

    def fill(arrays, j, row):
        image = load_image(paths[row])
        box = crop_boxes[row] if boxes is None else limits.clip_box(crop_boxes[row], image.shape)
        region = augment.crop(image, box)
        augment.normalize(augment.resize_pad(region, image_size), out=arrays["images"][j])
        if flip:
            augment.normalize(augment.resize_pad(cv2.flip(region, 1), image_size), out=arrays["images_flipped"][j])
        arrays["angles"][j] = angles[row]
        arrays["index"][j] = row

    batch_rows = (range(first, min(first + batch_size, num_rows)) for first in range(0, num_rows, batch_size))
    batches = (arrays for arrays, _ in _run_batches(batch_rows, allocate, fill, workers, prefetch))
    return BatchIterator(batches, {"skipped": 0, "bad_paths": []})
