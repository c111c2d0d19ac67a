"""Where pretraining images come from (a dataset table, a folder, an MCAP recording) and the batches of two views.

A source is a list of samples with a reader `image(i) -> (H, W, 3) uint8 RGB`. Batches follow pcjax.data.loader's
rules: the epoch's order from (seed, epoch), every sample's augmentations from its own generator seeded by
(seed, epoch, sample), so batches are identical whatever the number of workers and a resumed epoch equals the
tail of the whole one.
"""

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pcjax.data import loader

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


@dataclass(frozen=True)
class Source:
    """count samples; image(i) decodes sample i; description says what they are, for the log."""

    description: str
    count: int
    image: Callable


def table_source(dataset: str, data_root: str | None, *, split: str = "train", crop: str = "image", log=None):
    """The images of an annotation table (pcjax.datasets: a registered name or a CSV path). split "train": the
    dataset's training rows (datasets.training_rows), "all": every usable row. crop "image": each image once,
    whole; "box": one sample per row, its object box."""
    from pcjax import datasets
    from pcjax.data import augment
    from pcjax.data import table as tables

    entry, table_path, root = datasets.resolve(dataset, data_root)
    if entry.render is not None:  # a built-in rendered dataset: rendered as train.py would, when absent
        from pcjax import training
        from pcjax.config import PAPER

        training.ensure_rendered(entry, table_path, root, PAPER.synthetic_images, log)
    table = tables.read_table(table_path, root=root)
    rows = datasets.training_rows(entry, table) if split == "train" else tables.select(table, split="all")
    paths = [os.path.join(root, path) for path in rows["im_path"]]
    what = f"{entry.name} {table_path} ({split} rows"
    if crop == "box":
        boxes = tables.boxes_of(rows)

        def image(i):
            return np.ascontiguousarray(augment.crop(loader.load_image(paths[i]), boxes[i]))

        return Source(f"{what}: {len(paths)} object boxes)", len(paths), image)
    unique = list(dict.fromkeys(paths))
    return Source(f"{what}: {len(unique)} whole images)", len(unique), lambda i: loader.load_image(unique[i]))


def folder_source(folder: str):
    """Every image file (IMAGE_SUFFIXES, any case) under folder, recursively, in sorted path order."""
    if not os.path.isdir(folder):
        raise ValueError(f"--images {folder}: not a folder")
    found = []
    for parent, dirs, files in os.walk(folder):
        dirs.sort()
        found += [os.path.join(parent, f) for f in sorted(files) if f.lower().endswith(IMAGE_SUFFIXES)]
    if not found:
        raise ValueError(f"--images {folder}: no image files ({', '.join(IMAGE_SUFFIXES)}) in it")
    return Source(f"{folder}: {len(found)} images", len(found), lambda i: loader.load_image(found[i]))


def mcap_source(path: str, topic: str):
    """The frames of one image topic of an MCAP recording (pcjax's MCAP reader: foxglove.CompressedImage, ROS 2
    CompressedImage / Image), read once; their encoded payloads stay in memory, decoded per sample. Messages that
    cannot be parsed are skipped and counted; a recording with no usable frame is an error."""
    from pcjax import mcap

    frames, skipped = [], 0
    try:
        with open(path, "rb") as f:
            recording = mcap.Recording(f)
            parse = mcap.MessageParser([topic])
            try:
                for schema, channel, message in recording.messages([topic]):
                    try:
                        frames.append(parse(schema, channel, message))
                    except mcap.MessageError:
                        skipped += 1
            except mcap.RecordingCut:
                pass  # the frames before the cut are kept
    except OSError as error:
        raise ValueError(f"--mcap {path}: cannot read ({error.strerror or error})") from None
    except Exception as error:  # the mcap library raises its own types for a file that is no MCAP
        raise ValueError(f"--mcap {path}: not a readable MCAP recording ({error})") from None
    if not frames:
        raise ValueError(f"--mcap {path}: no usable image on topic {topic} ({skipped} messages skipped)")

    def image(i):
        try:
            return frames[i].pixels()
        except Exception as error:  # OpenCV and the raw decoder raise ValueError / cv2.error
            raise loader.BadImageError(f"{path} {frames[i].position}", f"cannot decode image ({error})") from None

    note = f", {skipped} unusable messages skipped" if skipped else ""
    return Source(f"{path} topic {topic}: {len(frames)} frames{note}", len(frames), image)


def open_source(config, log=None) -> Source:
    """The Source a PretrainConfig names. ValueError when it names none or a bad one."""
    if config.dataset is not None:
        return table_source(config.dataset, config.data_root, split=config.split, crop=config.crop, log=log)
    if config.images is not None:
        return folder_source(config.images)
    if config.mcap is not None:
        return mcap_source(config.mcap, config.image_topic)
    raise ValueError("give the images: --dataset (a table), --images (a folder) or --mcap with --image-topic")


def batches(
    source: Source, *, batch_size: int, seed: int, epoch: int, image_size: int, start_step=0, workers=2, prefetch=4
):
    """Batches of epoch `epoch` from step `start_step` -> iterator of {"query", "key"} (B, S, S, 3) float32 and
    "index" (B,) int64 samples. The last incomplete batch is dropped (as the official DataLoader's drop_last)."""
    from pcjax.pretrain.augment import moco_view

    steps = loader.steps_per_epoch(source.count, batch_size)
    if steps == 0:
        raise ValueError(f"{source.description}: fewer images than one batch of {batch_size}")
    if not 0 <= start_step <= steps:
        raise ValueError(f"start_step {start_step} not in [0, {steps}]")
    order = loader.epoch_permutation(source.count, seed, epoch)

    def allocate(n):
        arrays = {name: np.empty((n, image_size, image_size, 3), np.float32) for name in ("query", "key")}
        return {**arrays, "index": np.empty((n,), np.int64)}

    def fill(arrays, j, sample):
        sample = int(sample)
        image = source.image(sample)
        rng = loader.sample_rng(seed, epoch, sample)
        moco_view(image, rng, image_size, out=arrays["query"][j])
        moco_view(image, rng, image_size, out=arrays["key"][j])
        arrays["index"][j] = sample

    specs = (order[step * batch_size : (step + 1) * batch_size] for step in range(start_step, steps))
    generated = (arrays for arrays, _ in loader._run_batches(specs, allocate, fill, workers, prefetch))
    return loader.BatchIterator(generated, {"skipped": 0, "bad_paths": []})
