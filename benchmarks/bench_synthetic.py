"""Synthetic dataset throughput on one core (target: at least 200 images/s at 128x128).

Reports the whole build (render + JPEG + files + table, as the command line runs it) in images/s of wall and of
CPU time, with OpenCV limited to one thread; where a sample's time goes (scene sampling, cluttered background,
rendering, JPEG encoding); and, as the plain floor that any dataset writer pays, the ratio of the build to JPEG
encoding and writing the same images alone.

    python -m benchmarks.bench_synthetic [--images 2000] [--size 128]
"""

import argparse
import os
import shutil
import sys
import tempfile

import cv2
import numpy as np

from pcjax.data import render as rendering
from pcjax.data import synthetic
from reference.timing import Timer

TARGET_IMAGES_PER_S = 200.0


def stage_times(images: int, size: int, seed: int = 0) -> dict:
    """Mean milliseconds per sample of each stage of render_sample + JPEG encoding."""
    totals = dict.fromkeys(("scene", "background", "render", "box", "jpeg"), 0.0)
    for index in range(images):
        clock = Timer()
        rng = np.random.default_rng([seed, index])
        scene = synthetic.sample_scene(rng, size)
        laps = [clock.lap()]
        background = synthetic.random_background(rng, size)
        laps.append(clock.lap())
        image, mask = synthetic.render_scene(scene, background)
        laps.append(clock.lap())
        rendering.mask_box(mask)
        laps.append(clock.lap())
        synthetic._encode_jpeg(image)
        laps.append(clock.lap())
        for name, seconds in zip(totals, laps, strict=True):
            totals[name] += seconds
    return {name: 1e3 * seconds / images for name, seconds in totals.items()}


def write_only(folder: str, images, size: int) -> None:
    """The floor: JPEG-encode and write already rendered images."""
    os.makedirs(os.path.join(folder, "images"))
    for index, image in enumerate(images):
        with open(os.path.join(folder, "images", f"{index:06d}.jpg"), "wb") as handle:
            handle.write(synthetic._encode_jpeg(image))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--size", type=int, default=128)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    for shape in synthetic.SHAPES:  # build the mesh cache once (the first build of a process pays ~0.1 s for it)
        for variant in range(rendering.NUM_VARIANTS):
            rendering.mesh(shape, variant)

    work = tempfile.mkdtemp(prefix="bench_synthetic-")
    try:
        with Timer() as build:
            synthetic.build_dataset(os.path.join(work, "set"), images=args.images, seed=0, size=args.size)
        rendered = [synthetic.render_sample(0, k, args.size)[0] for k in range(args.images)]
        with Timer() as floor:
            write_only(os.path.join(work, "floor"), rendered, args.size)
        wall, cpu, floor_wall, floor_cpu = build.wall_s, build.cpu_s, floor.wall_s, floor.cpu_s
    finally:
        shutil.rmtree(work)
    stages = stage_times(min(args.images, 1000), args.size)

    rate, cpu_rate = args.images / wall, args.images / cpu
    print(f"synthetic build, {args.images} images of {args.size}x{args.size}, one OpenCV thread")
    print(f"  build_dataset:      {rate:8.1f} images/s wall   {cpu_rate:8.1f} images/s of CPU time")
    print(
        f"  target:             {TARGET_IMAGES_PER_S:8.1f} images/s   -> {rate / TARGET_IMAGES_PER_S:.2f}x the target"
    )
    print(f"  JPEG + write only:  {args.images / floor_wall:8.1f} images/s wall   {args.images / floor_cpu:8.1f} CPU")
    print(f"  build / floor time: {wall / floor_wall:8.2f}x")
    print("  per sample (ms):    " + "  ".join(f"{name} {ms:.3f}" for name, ms in stages.items()))
    return 0 if rate >= TARGET_IMAGES_PER_S else 1


if __name__ == "__main__":
    sys.exit(main())
