"""The pcjax train step's per-step cost under each allocator: the system's (glibc), tcmalloc and jemalloc, each
alone and right after PyTorch steps, in fresh interpreters (benchmarks/probe.py steps).

    python -m benchmarks.allocators [--arch resnet50 --size 224 --batch 8 --steps 3 --after-torch 1] [--markdown F]

XLA's CPU runtime frees a step's buffers when the step ends; glibc returns large blocks to the system, so the next
step faults them in again, and those faults cost more right after another framework's steps. tcmalloc and jemalloc
(decay off) keep them mapped. pcjax's command lines preload one where installed (pcjax.platform.preload_allocator);
this table is what that choice rests on. Allocators that are not installed are left out and named.
"""

import argparse
import os
import sys

from benchmarks.suite import probe
from pcjax import platform
from pcjax.files import atomic_write_bytes


def allocator_environments() -> tuple[dict, list]:
    """({name: environment overrides} for the system's allocator and each installed one, [names not installed])."""
    found, missing = {"system": {"PCJAX_ALLOCATOR": "system", "LD_PRELOAD": ""}}, []
    for name in platform.ALLOCATORS:
        env = platform.allocator_environment(name, {})
        if env is None:
            missing.append(name)
        else:
            found[name] = env
    return found, missing


def rows(args) -> list[dict]:
    common = ["--arch", args.arch, "--size", str(args.size), "--batch", str(args.batch), "--steps", str(args.steps)]
    environments, _ = allocator_environments()
    out = []
    for after in (0, args.after_torch) if args.after_torch else (0,):
        for name, env in environments.items():
            result = probe("steps", *common, "--after-torch", str(after), env=env)
            cost = (
                f"{result['wall_s']:.2f} s/step, kernel {result['kernel_s']:.2f} s, {result['minor_faults']:.0f} faults"
            )
            print(f"{name}, after {after} torch step(s): {cost}", flush=True)
            out.append({"allocator": name, **result})
    return out


def markdown(results: list[dict], missing: list, load: tuple) -> str:
    first = results[0]
    lines = [
        f"pcjax train step {first['arch']} {first['size']} px B={first['batch']}, medians of "
        f"{len(first['steps'])} steps after an untimed one; load average at start {load[0]:.2f}"
        + (f"; not installed: {', '.join(missing)}" if missing else ""),
        "",
        "| allocator | before each step | wall s | user s | kernel s | minor faults | peak RSS MB |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        before = f"{r['after_torch']} torch step(s)" if r["after_torch"] else "pcjax steps only"
        lines.append(f"| {r['allocator']} | {before} | {r['wall_s']:.2f} | {r['user_s']:.2f} | {r['kernel_s']:.2f} | "
                     f"{r['minor_faults']:,.0f} | {r['peak_rss_mb']:.0f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", default="resnet50")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--after-torch", type=int, default=1, help="also time each step after K torch steps (0: not)")
    parser.add_argument("--markdown", help="write the table here too")
    args = parser.parse_args(argv)
    load = os.getloadavg()
    results = rows(args)
    table = markdown(results, allocator_environments()[1], load)
    print(table)
    if args.markdown:
        atomic_write_bytes(args.markdown, table.encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
