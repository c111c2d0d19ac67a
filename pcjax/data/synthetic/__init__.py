"""Synthetic viewpoint dataset: rendered shapes on cluttered backgrounds, in the annotation-table format.

    python -m pcjax.data.synthetic OUT --images N --seed S [--size 128] [--val-fraction 0.2] [--overwrite]
    python -m pcjax.data.synthetic OUT --images N --seed S --procedural CLASSES [--size 64]   # pcjax.data.procedural

writes OUT/images/NNNNNN.jpg and OUT/annotations.csv (pcjax.data.table format, im_path relative to OUT).
Every image shows one object of SHAPES (see pcjax.data.render for the shapes and the camera model) at a random
pose, scale and position, fully inside the image. Rows of UNSEEN_CLASSES are all in the val split (kept out of
training, for class-agnostic evaluation); the other classes are split train/val at random. Image k depends only
on (seed, k), so a dataset is reproducible byte for byte from its seed.
"""

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from pcjax.data import table as tables
from pcjax.data.render import FILL_FRACTION, MIRROR_SYMMETRIC, NUM_VARIANTS, SHAPES, mask_box, mesh, render, render_mesh
from pcjax.files import atomic_folder

__all__ = [
    "SHAPES",
    "UNSEEN_CLASSES",
    "MIRROR_SYMMETRIC",
    "render",
    "random_background",
    "sample_scene",
    "build_dataset",
]

UNSEEN_CLASSES = ("sofa", "stairs")  # one mirror-symmetric and one asymmetric class, each with a seen relative
SOURCE = "synthetic"
MIN_SIZE = 32  # image side in pixels: room for the largest object plus a one-pixel margin
ELEVATION_RANGE_DEG = (-30.0, 65.0)
DISTANCE_RANGE = (2.5, 8.0)  # camera distance in bounding radii
SCALE_RANGE = (0.45, 1.0)  # see render(): bounding-sphere radius scale·FILL_FRACTION·size pixels
SMALL_INPLANE_STD_DEG = 8.0  # most in-plane rotations are small ...
LARGE_INPLANE_FRACTION = 0.2  # ... the rest uniform in [-180, 180)
JPEG_QUALITY = 90  # with full-resolution chroma (4:4:4): about 31 dB PSNR, 12 kB per 128x128 image
_BACKGROUND_GRID = 4  # the gradient and blotches are drawn on a 4x4 grid and upsampled (bicubic)
_NOISE_LEVELS = 12
_DECIMALS = 4  # labels are rounded before rendering, so the CSV holds exactly the rendered pose


def random_background(rng, size: int):
    """(size, size, 3) uint8 RGB clutter: a colour gradient with blotches, random shapes and lines, pixel noise."""
    low, high = rng.uniform(0, 255, size=(2, 3))
    theta = rng.uniform(0.0, 2.0 * math.pi)
    grid = np.linspace(-0.5, 0.5, _BACKGROUND_GRID)
    ramp = np.clip(0.5 + grid[None, :] * math.cos(theta) + grid[:, None] * math.sin(theta), 0.0, 1.0)
    coarse = low + ramp[..., None] * (high - low) + rng.uniform(-60, 60, size=(_BACKGROUND_GRID, _BACKGROUND_GRID, 3))
    image = cv2.resize(np.clip(coarse, 0, 255).astype(np.uint8), (size, size), interpolation=cv2.INTER_CUBIC)
    for _ in range(int(rng.integers(6, 18))):
        colour = rng.integers(0, 256, size=3).tolist()
        kind = int(rng.integers(4))
        x, y = rng.integers(-size // 4, size + size // 4, size=2).tolist()
        extent = int(rng.integers(size // 16, size // 3))
        if kind == 0:
            cv2.circle(image, (x, y), extent, colour, -1 if rng.random() < 0.7 else 2)
        elif kind == 1:
            cv2.rectangle(image, (x, y), (x + extent, y + int(rng.integers(2, size // 3))), colour, -1)
        elif kind == 2:
            end = rng.integers(-size // 4, size + size // 4, size=2).tolist()
            cv2.line(image, (x, y), tuple(end), colour, int(rng.integers(1, 5)))
        else:
            points = rng.integers(-size // 4, size + size // 4, size=(3, 2)).astype(np.int32)
            cv2.fillConvexPoly(image, points, colour)
    noise = rng.integers(0, 2 * _NOISE_LEVELS + 1, size=(size, size, 3), dtype=np.uint8)
    return cv2.subtract(cv2.add(image, noise), (_NOISE_LEVELS,) * 3 + (0,))  # ±_NOISE_LEVELS, saturating


def sample_inplane(rng) -> float:
    """In-plane rotation in degrees, [-180, 180): mostly small (normal, clipped to ±45°), sometimes any."""
    if rng.random() < LARGE_INPLANE_FRACTION:
        return float(rng.uniform(-180.0, 180.0))
    return float(np.clip(rng.normal(0.0, SMALL_INPLANE_STD_DEG), -45.0, 45.0))


def sample_pose(rng, size: int = 128) -> dict:
    """Random pose and framing -> dict angles (3,) degrees, distance, scale, center (x, y) pixels.

    The object's bounding sphere lies at least one pixel inside the (size, size) image: never truncated.
    """
    azimuth = float(rng.uniform(0.0, 360.0)) % 360.0
    elevation = float(rng.uniform(*ELEVATION_RANGE_DEG))
    angles = np.round(np.array([azimuth, elevation, sample_inplane(rng)]), _DECIMALS)
    angles[0] %= 360.0  # rounding may reach 360 (or 180 for the in-plane angle): wrap back into the ranges
    angles[2] = (angles[2] + 180.0) % 360.0 - 180.0
    distance = round(float(rng.uniform(*DISTANCE_RANGE)), _DECIMALS)
    scale = float(rng.uniform(*SCALE_RANGE))
    radius = scale * FILL_FRACTION * size
    center = tuple(rng.uniform(radius + 1.0, size - 2.0 - radius, size=2).tolist())
    return {"angles": angles, "distance": distance, "scale": scale, "center": center}


def draw_handmade(rng):
    """(shape, CAD variant) of a hand-made scene, uniformly."""
    return SHAPES[int(rng.integers(len(SHAPES)))], int(rng.integers(NUM_VARIANTS))


@dataclass(frozen=True)
class SceneSource:
    """What a rendered dataset shows. draw: callable(rng) -> (class name, instance); mesh: callable(class name,
    instance) -> pcjax.data.render.Mesh. Both picklable (module-level functions, or functools.partial of them), so
    that worker processes can render with them."""

    name: str
    draw: Callable
    mesh: Callable


HANDMADE = SceneSource(SOURCE, draw_handmade, mesh)


def sample_scene(rng, size: int = 128, source: SceneSource = HANDMADE):
    """Random scene -> dict shape (class name), variant (instance) and `sample_pose`'s keys."""
    shape, variant = source.draw(rng)
    return {"shape": shape, "variant": variant, **sample_pose(rng, size)}


def render_sample(seed: int, index: int, size: int = 128, source: SceneSource = HANDMADE):
    """Image `index` of the dataset of `seed` -> (image uint8 RGB (size, size, 3), box (4,) ints, scene dict)."""
    rng = np.random.default_rng([seed, index])
    scene = sample_scene(rng, size, source)
    image, mask = render_scene(scene, random_background(rng, size), source)
    return image, mask_box(mask), scene


def render_scene(scene: dict, background, source: SceneSource = HANDMADE):
    """A scene of `sample_scene` on a (S, S, 3) uint8 background -> (image uint8 RGB, mask bool)."""
    return render_mesh(
        source.mesh(scene["shape"], scene["variant"]),
        scene["angles"],
        size=background.shape[0],
        scale=scene["scale"],
        center=scene["center"],
        background=background,
        distance=scene["distance"],
    )


def _is_val(seed: int, index: int, shape: str, val_fraction: float) -> bool:
    if shape in UNSEEN_CLASSES:
        return True
    return bool(np.random.default_rng([seed, index, 1]).random() < val_fraction)


def _encode_jpeg(image_rgb):
    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        JPEG_QUALITY,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    ]
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode a JPEG")
    return data.tobytes()


def _prepare_target(out_dir: str, overwrite: bool) -> None:
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise FileExistsError(f"{out_dir}: exists and is not a folder")
    if os.path.isdir(out_dir) and os.listdir(out_dir) and not overwrite:
        raise FileExistsError(f"{out_dir}: folder exists and is not empty (pass overwrite=True / --overwrite)")


def check_build_arguments(images: int, size: int, val_fraction: float = 0.0) -> None:
    """ValueError naming the argument when a rendered dataset cannot be built with these."""
    if images < 1:
        raise ValueError(f"images must be >= 1, got {images}")
    if size < MIN_SIZE:
        raise ValueError(f"size must be >= {MIN_SIZE} pixels, got {size}")
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")


def _render_into(folder: str, seed: int, indices, size: int, source: SceneSource, report=None):
    """Render images `indices` as JPEGs into folder/images -> [(index, box, scene)]. report: callable(count) after
    every image, or None."""
    done = []
    for index in indices:
        image, box, scene = render_sample(seed, index, size, source)
        with open(os.path.join(folder, _image_path(index)), "wb") as handle:
            handle.write(_encode_jpeg(image))
        done.append((index, box, scene))
        if report is not None:
            report(1)
    return done


def _image_path(index: int) -> str:
    return f"images/{index:06d}.jpg"


def _worker(queue, folder, seed, indices, size, source):
    """Worker process: render `indices`, putting ("done", n) after each image, then ("rows", rows) or ("error",
    message)."""
    try:
        rows = _render_into(folder, seed, indices, size, source, report=lambda n: queue.put(("done", n)))
        queue.put(("rows", rows))
    except BaseException as error:  # noqa: BLE001 - reported to the parent, which raises it
        queue.put(("error", f"{type(error).__name__}: {error}"))


def _by_class(seed: int, images: int, source: SceneSource, workers: int):
    """Image indices split into `workers` lists, each holding whole classes (so that each process builds the
    meshes of its own classes only), balanced by image count."""
    classes = [source.draw(np.random.default_rng([seed, index]))[0] for index in range(images)]
    counts = {}
    for name in classes:
        counts[name] = counts.get(name, 0) + 1
    loads, owner = [0] * workers, {}
    for name in sorted(counts, key=lambda n: (-counts[n], n)):
        w = loads.index(min(loads))
        owner[name], loads[w] = w, loads[w] + counts[name]
    return [[k for k, name in enumerate(classes) if owner[name] == w] for w in range(workers)]


def _render_parallel(folder, seed, images, size, source, workers, progress):
    """Render all images with `workers` spawned processes -> [(index, box, scene)] in index order."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    processes = [
        context.Process(target=_worker, args=(queue, folder, seed, part, size, source), daemon=True)
        for part in _by_class(seed, images, source, workers)
    ]
    for process in processes:
        process.start()
    rows, finished, done = [], 0, 0
    try:
        while finished < len(processes):
            kind, value = queue.get()
            if kind == "done":
                done += value
                if progress is not None:
                    progress(done, images)
            elif kind == "rows":
                rows += value
                finished += 1
            else:
                raise RuntimeError(f"rendering worker failed: {value}")
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
            process.join()
    return sorted(rows, key=lambda row: row[0])


def write_dataset(
    out_dir, *, images: int, seed: int, size: int, source: SceneSource, split, overwrite, progress, workers: int = 1
):
    """Render `images` images into out_dir -> path of out_dir/annotations.csv.

    source: the classes and how a scene picks one; split: callable(index, scene) -> "train" | "val". workers > 1
    renders in that many processes (the same bytes as one). Written into a temp folder beside out_dir (images first,
    the CSV last) and renamed into place, so out_dir is either absent/unchanged or complete. An existing non-empty
    out_dir raises FileExistsError unless `overwrite`. progress: optional callable(done, total) after every image.
    """
    out_dir = os.path.abspath(os.fspath(out_dir))
    _prepare_target(out_dir, overwrite)
    with atomic_folder(out_dir) as temp_dir:
        os.mkdir(os.path.join(temp_dir, "images"))
        if workers > 1 and images > 1:
            rendered = _render_parallel(temp_dir, seed, images, size, source, min(workers, images), progress)
        else:
            count = iter(range(1, images + 1))
            report = None if progress is None else (lambda n: progress(next(count), images))
            rendered = _render_into(temp_dir, seed, range(images), size, source, report)
        columns = {column: [] for column in tables.COLUMNS}
        for index, box, scene in rendered:
            row = tables.table_row(
                source=source.name,
                set=split(index, scene),
                cls_name=scene["shape"],
                im_name=f"{index:06d}",
                object=1,
                cad_index=str(scene["variant"] + 1),
                azimuth=scene["angles"][0],
                elevation=scene["angles"][1],
                inplane_rotation=scene["angles"][2],
                left=box[0],
                upper=box[1],
                right=box[2],
                lower=box[3],
                distance=scene["distance"],
                im_path=_image_path(index),
            )
            for column, value in row.items():
                columns[column].append(value)
        tables.write_table(os.path.join(temp_dir, "annotations.csv"), tables.from_columns(columns))
    return os.path.join(out_dir, "annotations.csv")


def build_dataset(
    out_dir, *, images: int, seed: int, size: int = 128, val_fraction: float = 0.2, overwrite=False, progress=None
):
    """Render `images` images of the hand-made shapes into out_dir -> path of out_dir/annotations.csv.

    Rows of UNSEEN_CLASSES are all val; the others are val with probability `val_fraction`. See `write_dataset`.
    """
    check_build_arguments(images, size, val_fraction)

    def split(index, scene):
        return "val" if _is_val(seed, index, scene["shape"], val_fraction) else "train"

    return write_dataset(
        out_dir,
        images=images,
        seed=seed,
        size=size,
        source=HANDMADE,
        split=split,
        overwrite=overwrite,
        progress=progress,
    )


DEFAULT_SEED = 0
DEFAULT_SIZE = 128


def build_default(out_dir, *, images: int, progress=None):
    """The built-in hand-made set as train.py renders it (seed DEFAULT_SEED, DEFAULT_SIZE px) -> table path."""
    return build_dataset(out_dir, images=images, seed=DEFAULT_SEED, size=DEFAULT_SIZE, progress=progress)
