"""Memory of pcjax.mcap against recording length: resident memory (RSS, MiB) of a process annotating recordings
of N frames, sampled as the frames go by, and its peak, for several N. Flat figures mean constant memory: the
reader streams chunk by chunk and the predictor holds one batch of frames, whatever the length of the recording.

Each recording: foxglove.CompressedImage JPEG frames (protobuf) at 30 frames/s and a JSON detections topic with two
boxes per frame, logged 20 ms after its frame; a random ResNet-18 at 32 px. Each N runs in a fresh process.

    python -m benchmarks.bench_mcap [--frames 500 2000 8000] [--size 320x240]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np

from reference.memory import rss_mib
from reference.timing import Timer

FRAME_NS = 33_333_333
T0 = 1_700_000_000 * 10**9
SAMPLES = 8  # RSS samples per run


def synthetic_frame(rng, height: int, width: int) -> np.ndarray:
    """Photo-like RGB frame: smooth colours, a few rectangles, sensor noise (realistic JPEG sizes)."""
    image = cv2.resize(rng.uniform(0, 255, (4, 6, 3)).astype(np.float32), (width, height))
    for _ in range(4):
        x, y = int(rng.integers(0, width - 20)), int(rng.integers(0, height - 20))
        cv2.rectangle(image, (x, y), (x + 40, y + 30), tuple(float(c) for c in rng.uniform(0, 255, 3)), -1)
    image += rng.normal(0, 6, image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_recording(path, frames: int, width: int, height: int, seed: int = 0) -> None:
    """A recording of `frames` JPEG frames on /camera/image and JSON detections on /detections."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    from pcjax import mcap as pcjax_mcap

    rng = np.random.default_rng(seed)
    pool = [cv2.imencode(".jpg", synthetic_frame(rng, height, width))[1].tobytes() for _ in range(16)]
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        images = writer.register_channel("/camera/image", "protobuf", register_schema(writer, CompressedImage))
        schema = writer.register_schema(
            "pcjax.Detections", "jsonschema", json.dumps(pcjax_mcap.DETECTIONS_SCHEMA).encode()
        )
        boxes = writer.register_channel("/detections", "json", schema)
        for k in range(frames):
            t = T0 + k * FRAME_NS
            image = CompressedImage(frame_id="camera", data=pool[k % len(pool)], format="jpeg")
            image.timestamp.FromNanoseconds(t)
            writer.add_message(images, log_time=t, publish_time=t, data=image.SerializeToString())
            found = [
                {"bbox": [10 + k % 50, 20, width // 3, height // 2], "score": 0.9},
                {"bbox": [width // 2, height // 3, width // 4, height // 3], "score": 0.6, "label": "box"},
            ]
            message = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "detections": found}
            writer.add_message(boxes, log_time=t + 20_000_000, publish_time=t, data=json.dumps(message).encode())
        writer.finish()


def write_weights(path) -> None:
    """A random ResNet-18 weights file for 32 px crops."""
    import jax

    from pcjax import model

    params, state = model.init(jax.random.key(0), "resnet18")
    model.save(path, params, state, metadata={"image_size": "32", "source": "random (benchmark)"})


def child(weights: str, recording: str, out: str, frames: int) -> dict:
    """Annotate `recording` in this process -> {"samples": [[frames done, RSS MiB], ...], "peak_mib", "frames"}."""
    from pcjax import evaluation
    from pcjax import mcap as pcjax_mcap

    params, state, _ = evaluation.load_weights(weights)
    samples, every = [], max(frames // SAMPLES, 1)

    def progress(done, total):
        if done % every == 0 or done == frames:
            samples.append([done, round(rss_mib(), 1)])

    with Timer() as timer:
        report = pcjax_mcap.annotate_recording(
            params,
            state,
            recording,
            out,
            image_topics=["/camera/image"],
            boxes_topic="/detections",
            image_size=32,
            batch_size=32,
            progress=progress,
        )
    return {
        "samples": samples,
        "peak_mib": round(rss_mib(peak=True), 1),
        "frames": report.frames,
        "frames_per_s": round(report.frames / timer.wall_s, 1),
    }


def measure(frames: int, folder, width: int = 320, height: int = 240) -> dict:
    """Write a recording of `frames` frames (and weights, once) under `folder`, annotate it in a fresh process and
    return child()'s figures plus the recording's size in MiB."""
    weights = os.path.join(folder, "weights.safetensors")
    if not os.path.exists(weights):
        write_weights(weights)
    recording, out = os.path.join(folder, f"in-{frames}.mcap"), os.path.join(folder, f"out-{frames}.mcap")
    write_recording(recording, frames, width, height)
    command = [sys.executable, "-m", "benchmarks.bench_mcap", "--child", weights, recording, out, str(frames)]
    env = {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark child failed ({done.returncode}):\n{done.stderr[-3000:]}")
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    figures["recording_mib"] = round(os.path.getsize(recording) / 2**20, 1)
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[500, 2000, 8000])
    parser.add_argument("--size", default="320x240", help="frame width x height, pixels")
    parser.add_argument("--child", nargs=4, metavar=("WEIGHTS", "IN", "OUT", "FRAMES"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        weights, recording, out, frames = args.child
        print(json.dumps(child(weights, recording, out, int(frames))))
        return 0
    width, height = (int(v) for v in args.size.split("x"))
    print(f"RSS (MiB) of one process annotating N frames of {width}x{height} JPEG + 2 boxes each (ResNet-18, 32 px)")
    print(f"{'frames':>7} {'input MiB':>9} {'RSS @1/8':>9} {'RSS @end':>9} {'peak':>7} {'frames/s':>9}")
    with tempfile.TemporaryDirectory() as folder:
        for frames in args.frames:
            figures = measure(frames, folder, width, height)
            samples = figures["samples"]
            print(
                f"{frames:7d} {figures['recording_mib']:9.1f} {samples[0][1]:9.1f} {samples[-1][1]:9.1f} "
                f"{figures['peak_mib']:7.1f} {figures['frames_per_s']:9.1f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
