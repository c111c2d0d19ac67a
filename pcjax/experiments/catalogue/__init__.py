"""The procedural benchmark's catalogue: every kept class with its part structure and symmetry scores, a picture of
instances at azimuth 0, and the generator's and renderer's speed.

    python -m pcjax.experiments.catalogue --out docs/procedural            # the default benchmark (seed 0, 100)
    python -m pcjax.experiments.catalogue --out runs/cat --classes 20 --seed 3

Writes OUT/catalogue.md (one row per class: group, structure, symmetry score per rotation and its minimum),
OUT/azimuth0.png (a few instances of several classes at azimuth 0, elevation 15°, in-plane 0: every front plate
faces the camera) and OUT/timing.json (seconds to generate the classes; images/s to build a set of --images
images, meshes included, in --workers processes).
"""

import os
import tempfile
import time

import numpy as np

from pcjax.data import procedural
from pcjax.data.render import render_mesh

SHEET_CLASSES = 12  # classes in the picture: the first 8 base and the first 4 novel ones
SHEET_INSTANCES = 3
SHEET_POSE = (0.0, 15.0, 0.0)  # azimuth, elevation, in-plane (degrees)


def catalogue_markdown(kept, rejected: int) -> str:
    """One table row per kept class: name, group, structure, symmetry scores (0-255 mean absolute difference)."""
    rotations = [name for name, _ in kept[0].symmetry]
    lines = [
        f"{len(kept)} classes kept, {rejected} candidate templates rejected (repeated structure or a symmetry score "
        f"below {procedural.MIN_SYMMETRY_SCORE}).",
        "",
        "| class | group | structure | " + " | ".join(rotations) + " | min |",
        "| --- | --- | --- | " + " --- |" * len(rotations) + " --- |",
    ]
    for cls in kept:
        scores = " | ".join(f"{score:.1f}" for _, score in cls.symmetry)
        group = "novel" if procedural.is_novel(cls.name) else "base"
        lines.append(f"| {cls.name} | {group} | {cls.template.structure} | {scores} | {cls.min_symmetry:.1f} |")
    return "\n".join(lines) + "\n"


def azimuth0_sheet(kept, size: int = 96):
    """(rows·size, cols·size, 3) uint8: SHEET_INSTANCES instances of SHEET_CLASSES classes at SHEET_POSE, one class
    per column block, labelled."""
    import cv2

    base = [c for c in kept if not procedural.is_novel(c.name)][:8]
    novel = [c for c in kept if procedural.is_novel(c.name)][:4]
    tiles = []
    for cls in base + novel:
        column = []
        for instance in range(SHEET_INSTANCES):
            mesh = procedural.instance_mesh(cls.template, instance * 4)
            image, _ = render_mesh(
                mesh, SHEET_POSE, size=size, scale=0.95, background=np.full((size, size, 3), 40, np.uint8)
            )
            column.append(image)
        block = np.concatenate(column, axis=0).copy()
        cv2.putText(block, cls.name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(block)
    return np.concatenate(tiles, axis=1)


def render_speed(seed: int, classes: int, images: int, size: int, workers: int) -> float:
    """Images/s of procedural.build_dataset in `workers` processes (building every instance's mesh, rendering, JPEG
    encoding and the table; the classes already generated) into a temporary folder."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        procedural.build_dataset(
            os.path.join(folder, "set"), images=images, seed=seed, classes=classes, size=size, workers=workers
        )
        return images / (time.perf_counter() - start)


def write_catalogue(out: str, *, seed: int, classes: int, images: int, size: int, workers: int = 1) -> dict:
    """Write catalogue.md, azimuth0.png and timing.json into `out` -> the timing dict."""
    import cv2

    from pcjax.files import atomic_write_bytes, atomic_write_json

    os.makedirs(out, exist_ok=True)
    start = time.perf_counter()
    kept, rejected = procedural.generate(seed, classes, workers)
    generate_s = time.perf_counter() - start
    atomic_write_bytes(os.path.join(out, "catalogue.md"), catalogue_markdown(kept, rejected).encode())
    ok, png = cv2.imencode(".png", cv2.cvtColor(azimuth0_sheet(kept), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode the picture")
    atomic_write_bytes(os.path.join(out, "azimuth0.png"), png.tobytes())
    timing = {
        "generate_s": generate_s,
        "classes": classes,
        "rejected": rejected,
        "render_images_per_s": render_speed(seed, classes, images, size, workers),
        "render_images": images,
        "render_size": size,
        "workers": workers,
        "load_average": os.getloadavg(),
    }
    atomic_write_json(os.path.join(out, "timing.json"), timing)
    return timing
