"""Training-loader throughput on Pascal3D-sized JPEGs (about 500x375) at 224: samples/s for threads and processes
with 1 and 2 workers, where the time of one sample goes (decode, blur, crop, resize-and-pad, colour jitter, ...),
and the same sample built with plain PIL + numpy the way the reference's dataset does it.

A "sample" is one object: its original, flipped, rotated and positive views (4 normalised 224x224 crops).

    python -m benchmarks.bench_loader [--images 96] [--batch 16] [--size 224] [--workers 1 2]
"""

import argparse
import math
import multiprocessing
import os
import sys
import tempfile

import cv2
import numpy as np
from PIL import Image, ImageEnhance, ImageFilter

from pcjax.data import augment, loader
from pcjax.data import table as tables
from reference.timing import Timer

SEED = 0
EPOCH = 0
VIEWS = ("original", "flipped", "rotated", "positive")


def synthetic_photo(rng, height=375, width=500):
    """Photo-like image: smooth colour field, a few shapes, sensor noise (JPEG sizes close to real photos)."""
    coarse = rng.uniform(0, 255, size=(6, 8, 3)).astype(np.float32)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(12):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        axes = (int(rng.integers(10, 120)), int(rng.integers(10, 120)))
        colour = tuple(float(c) for c in rng.uniform(0, 255, size=3))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
    image += rng.normal(0, 8, size=image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def make_dataset(root, count, rng):
    """count JPEGs (quality 90) of 500x375 or 375x500, boxes covering 25 %-95 % of each side -> table."""
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    columns = {name: [] for name in tables.COLUMNS}
    for k in range(count):
        height, width = (375, 500) if k % 4 else (500, 375)
        path = f"images/{k:05d}.jpg"
        cv2.imwrite(os.path.join(root, path), synthetic_photo(rng, height, width), [cv2.IMWRITE_JPEG_QUALITY, 90])
        box_w, box_h = int(width * rng.uniform(0.25, 0.95)), int(height * rng.uniform(0.25, 0.95))
        left, upper = int(rng.integers(0, width - box_w + 1)), int(rng.integers(0, height - box_h + 1))
        row = {
            "source": "bench",
            "set": "train",
            "cls_name": "car",
            "im_name": f"{k:05d}",
            "object": 1,
            "cad_index": "1",
            "truncated": 0,
            "occluded": 0,
            "difficult": 0,
            "azimuth": rng.uniform(0, 360),
            "elevation": rng.uniform(-30, 60),
            "inplane_rotation": rng.uniform(-20, 20),
            "left": left,
            "upper": upper,
            "right": left + box_w,
            "lower": upper + box_h,
            "has_keypoints": 1,
            "distance": 5.0,
            "im_path": path,
        }
        for name, value in row.items():
            columns[name].append(value)
    table_path = os.path.join(root, "annotations.csv")
    tables.write_table(table_path, {name: np.array(values) for name, values in columns.items()})
    return tables.read_table(table_path, root=root)


# ------------------------------------------------------------------ threads (the loader) and processes


def run_threads(table, root, args, workers):
    """(wall seconds, CPU seconds of all threads) to produce the epoch's batches with the loader's thread pool."""
    with Timer() as timer:
        for _ in loader.train_batches(
            table, root, bs=args.batch, seed=SEED, epoch=EPOCH, image_size=args.size, workers=workers
        ):
            pass
    return timer.wall_s, timer.cpu_s


_WORKER = {}


def _process_init(table, root, size, cv2_threads):
    cv2.setNumThreads(cv2_threads)
    _WORKER.update(
        paths=[os.path.join(root, p) for p in table["im_path"]],
        boxes=tables.boxes_of(table),
        angles=tables.angles_of(table),
        size=size,
    )


def _process_sample(row):
    """One sample's views in a worker process, and the worker's CPU seconds for it."""
    with Timer() as timer:
        image = loader.load_image(_WORKER["paths"][row])
        rng = loader.sample_rng(SEED, EPOCH, int(row))
        views = loader.train_views(
            image, _WORKER["boxes"][row], _WORKER["angles"][row], rng, image_size=_WORKER["size"]
        )
    return views, timer.cpu_s


def run_processes(table, root, args, workers, pool):
    """(wall seconds, CPU seconds of the parent and the workers) for the same batches built by a process pool, the
    samples pickled back to the parent and stacked there (what a DataLoader without shared memory does)."""
    order = loader.epoch_permutation(tables.num_rows(table), SEED, EPOCH)
    steps = loader.steps_per_epoch(len(order), args.batch)
    worker_cpu = 0.0
    with Timer() as timer:
        results = pool.imap(_process_sample, order[: steps * args.batch], chunksize=2)
        for _ in range(steps):
            samples = []
            for _ in range(args.batch):
                views, seconds = next(results)
                samples.append(views)
                worker_cpu += seconds
            batch = {name: np.stack([sample[name] for sample in samples]) for name in VIEWS}
            assert batch["original"].shape[0] == args.batch
    return timer.wall_s, timer.cpu_s + worker_cpu


def best_of(repeats, run):
    """(wall, cpu) of the fastest of `repeats` runs (the machine may be shared)."""
    return min((run() for _ in range(repeats)), key=lambda times: times[0])


# ------------------------------------------------------------------ per-stage breakdown


STAGES = (
    ("decode", loader, "load_image"),
    ("blur (large boxes)", augment, "gaussian_blur"),
    ("box jitter", augment, "jitter_box"),
    ("crop", augment, "crop"),
    ("rotate", augment, "rotate"),
    ("flip", augment, "hflip"),
    ("resize+pad", augment, "resize_pad"),
    ("colour jitter", augment, "color_jitter"),
    ("grayscale", augment, "random_grayscale"),
    ("normalise+lighting", augment, "_normalize_into"),
)


def breakdown(table, root, args):
    """Single-thread CPU seconds per sample (OpenCV on 1 thread): total and per stage, timers wrapped around the
    loader's functions; the fastest of args.repeats passes for each stage."""
    originals = {name: getattr(module, attr) for name, module, attr in STAGES}
    paths = [os.path.join(root, p) for p in table["im_path"]]
    boxes, angles = tables.boxes_of(table), tables.angles_of(table)
    n = tables.num_rows(table)
    batch = {name: np.empty((args.size, args.size, 3), np.float32) for name in VIEWS}
    best = None
    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for _ in range(args.repeats):
            totals = {name: 0.0 for name, _, _ in STAGES}

            def timed(name, fn, totals=totals):
                def wrapper(*a, **k):
                    with Timer() as timer:
                        out = fn(*a, **k)
                    totals[name] += timer.thread_s
                    return out

                return wrapper

            for name, module, attr in STAGES:
                setattr(module, attr, timed(name, originals[name]))
            with Timer() as timer:
                for row in range(n):
                    rng = loader.sample_rng(SEED, EPOCH, row)
                    image = loader.load_image(paths[row])
                    loader.train_views(image, boxes[row], angles[row], rng, image_size=args.size, out=batch)
            totals["other (rng, python)"] = timer.thread_s - sum(totals.values())
            best = totals if best is None else {name: min(best[name], totals[name]) for name in totals}
    finally:
        for name, module, attr in STAGES:
            setattr(module, attr, originals[name])
        cv2.setNumThreads(cv2_threads)
    blurred = int(np.sum(np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) > augment.BLUR_MIN_BOX_SIDE))
    return {name: seconds / n for name, seconds in best.items()}, blurred / n


# ------------------------------------------------------------------ plain PIL reference


def _pil_resize_pad(image, size):
    new_h, new_w = augment.resized_shape(image.height, image.width, size)
    resized = image.resize((new_w, new_h), Image.BILINEAR)
    top, _, left, _ = augment.pad_amounts(new_h, new_w, size)
    canvas = Image.new("RGB", (size, size))
    canvas.paste(resized, (left, top))
    return canvas


def _pil_view(image, rng, size):
    image = _pil_resize_pad(image, size)
    if rng.random() < 0.8:
        enhancers = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)
        factors = rng.uniform(0.5, 1.5, size=3)
        for k in rng.permutation(3):
            image = enhancers[k](image).enhance(factors[k])
    if rng.random() < 0.2:
        image = image.convert("L").convert("RGB")
    pixels = (np.asarray(image, dtype=np.float32) / 255.0 - augment.IMAGENET_MEAN) / augment.IMAGENET_STD
    return pixels + (augment.IMAGENET_EIGVEC @ (rng.normal(0, 0.1, 3) * augment.IMAGENET_EIGVAL)).astype(np.float32)


def pil_reference_sample(path, box, rng, size):
    """One sample the reference's way: PIL decode, blur, crops, rotate, flip, torchvision-style resize-and-pad,
    ImageEnhance jitter, grayscale, numpy normalisation and lighting."""
    image = Image.open(path).convert("RGB")
    query = image
    if min(box[2] - box[0], box[3] - box[1]) > augment.BLUR_MIN_BOX_SIDE and rng.random() < 0.5:
        query = image.filter(ImageFilter.GaussianBlur(int(rng.integers(1, 5))))
    hw = (image.height, image.width)
    query = query.crop(tuple(augment.jitter_box(box, hw, rng)))
    positive = image.crop(tuple(augment.jitter_box(box, hw, rng)))
    views = [positive, query.rotate(15 if rng.random() < 0.5 else -15), query.transpose(Image.FLIP_LEFT_RIGHT), query]
    return [_pil_view(view, rng, size) for view in views]


def time_pil_reference(table, root, args):
    """Single-thread CPU seconds per sample of `pil_reference_sample` (fastest of args.repeats passes)."""
    paths = [os.path.join(root, p) for p in table["im_path"]]
    boxes = tables.boxes_of(table)
    n = tables.num_rows(table)
    best = math.inf
    for _ in range(args.repeats):
        with Timer() as timer:
            for row in range(n):
                pil_reference_sample(paths[row], boxes[row], loader.sample_rng(SEED, EPOCH, row), args.size)
        best = min(best, timer.thread_s / n)
    return best


# ------------------------------------------------------------------ report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement, the fastest is reported")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_loader_") as root:
        table = make_dataset(root, args.images, np.random.default_rng(SEED))
        jpeg_kb = np.mean([os.path.getsize(os.path.join(root, p)) for p in table["im_path"]]) / 1024
        default_cv2_threads = cv2.getNumThreads()
        print(
            f"{args.images} JPEGs 500x375 (mean {jpeg_kb:.0f} kB), batch {args.batch}, {args.size}x{args.size}, "
            f"4 views per sample; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} before start; "
            f"OpenCV {cv2.__version__}; best of {args.repeats} runs"
        )
        stages, blurred_fraction = breakdown(table, root, args)
        per_sample = sum(stages.values())
        pil_per_sample = time_pil_reference(table, root, args)

        print("\nwhere the CPU time of one sample goes (1 thread, OpenCV on 1 thread):")
        print(f"  {'stage':<22}{'ms/sample':>10}{'share':>8}")
        for name, seconds in stages.items():
            print(f"  {name:<22}{seconds * 1e3:>10.2f}{seconds / per_sample:>8.1%}")
        print(f"  {'total':<22}{per_sample * 1e3:>10.2f}   = {1 / per_sample:.0f} samples/s per core")
        print(f"  ({blurred_fraction:.0%} of the boxes are large enough for the blur, applied to half of them)")
        print(
            f"  plain PIL + numpy, the reference's operations: {pil_per_sample * 1e3:.2f} ms/sample "
            f"= {1 / pil_per_sample:.0f} samples/s per core; the OpenCV pipeline is {pil_per_sample / per_sample:.2f}x "
            "faster"
        )

        print("\nthroughput over an epoch (wall clock; per CPU-second = samples / CPU time of every thread/process):")
        print(f"  {'pool':<11}{'workers':>8}{'cv2 thr':>8}{'samples/s':>11}{'per CPU-s':>11}")
        samples = loader.steps_per_epoch(args.images, args.batch) * args.batch
        for cv2_threads in (default_cv2_threads, 1):
            cv2.setNumThreads(cv2_threads)
            for workers in args.workers:
                wall, cpu = best_of(args.repeats, lambda w=workers: run_threads(table, root, args, w))
                print(f"  {'threads':<11}{workers:>8}{cv2_threads:>8}{samples / wall:>11.1f}{samples / cpu:>11.1f}")
        cv2.setNumThreads(default_cv2_threads)
        context = multiprocessing.get_context("spawn")
        for workers in args.workers:
            with context.Pool(workers, initializer=_process_init, initargs=(table, root, args.size, 1)) as pool:
                pool.map(_process_sample, range(2 * workers), chunksize=1)  # start-up and imports, not timed
                wall, cpu = best_of(args.repeats, lambda w=workers, p=pool: run_processes(table, root, args, w, p))
            print(f"  {'processes':<11}{workers:>8}{1:>8}{samples / wall:>11.1f}{samples / cpu:>11.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
