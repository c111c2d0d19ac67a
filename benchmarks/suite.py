"""`python -m benchmarks`: pcjax against the paper's PyTorch recipe at the paper's size, side by side, one process.

    python -m benchmarks [--quick] [--json out.json] [--markdown table.md] [--reps N]
    python -m benchmarks --only train|inference [--batch 8]   # one paper-size figure, float32 rows only

For every figure both implementations are built on the same weights and inputs (benchmarks/workloads.py), warmed
up, then timed in alternating repetitions (pcjax, PyTorch, PyTorch variant, ..., rotating who goes first), so that
both see the same machine conditions. Reported per row: the median time, the spread (min-max over repetitions) and
the ratio pcjax/PyTorch in throughput (> 1: pcjax faster) as the median of the per-repetition ratios, with their
min-max. Compile time (cold: an empty persistent-cache folder; warm: the same folder again) and peak RSS run in
fresh interpreters (benchmarks/probe.py). --quick: the paper-size train step at B = 2, inference at B = 8, the MoCo
v2 pretraining step at B = 2 (ResNet-50, 224 px, K = 65536) and the warm compile (3 minutes on 2 cores of the AMX
Xeon once the cache is warm, 10 on the first-generation EPYC, about two cold compiles more the first time), with
bf16 rows only where the CPU has native bfloat16 instructions (`quick_bf16_rows`); the full run adds B = 8,
inference at B = 32, the small-size extras, bf16 rows, the MoCo v2 step at B = 8, cold compile, peak RSS and the
loader and convert benchmarks. --only: the train or the inference figure at one batch with its float32 variants
(torch eager, channels_last; inference also `jit.freeze`), for CPUs without a bf16 instruction set, where torch's
emulated bf16 steps take minutes each at B = 8 and are no one's fastest setting (benchmarks/README.md, "A third
CPU").

Timings are only worth reading on a quiet machine: the load average is printed with every figure.
"""

import datetime
import json
import os
import platform as stdlib_platform
import statistics
import subprocess
import sys
import tempfile

from reference.timing import Timer, median_seconds

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def machine() -> dict:
    import jax
    import jaxlib
    import torch

    import pcjax

    settings = pcjax.platform.settings()
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu": settings["cpu"],
        "python": stdlib_platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "jax_devices": [str(d) for d in jax.local_devices()],
        "pcjax_settings": {k: v for k, v in settings.items() if k != "cpu"},
        "onednn": pcjax.onednn.status(),
        "load_average_at_start": os.getloadavg(),
    }


def alternate(runs: dict, reps: int) -> dict:
    """{name: zero-argument callable} -> {name: [seconds per repetition]}, repetitions interleaved."""
    names = list(runs)
    times = {name: [] for name in names}
    for rep in range(reps):
        order = names[rep % len(names) :] + names[: rep % len(names)]
        for name in order:
            with Timer() as timer:
                runs[name]()
            times[name].append(timer.wall_s)
    return times


def steady_blocks(runs: dict, reps: int, steps: int = 3) -> dict:
    """{name: zero-argument callable} -> {name: [median seconds of each block]}: per repetition every run in turn
    (rotating who goes first) takes one untimed step after the switch of framework, then `steps` timed ones,
    so a row shows the steady cost of a step once the other framework's buffers and caches are gone."""
    names = list(runs)
    times = {name: [] for name in names}
    for rep in range(reps):
        for name in names[rep % len(names) :] + names[: rep % len(names)]:
            times[name].append(median_seconds(runs[name], steps, warmup=1))
    return times


def paired_ratio(own: list, other: list) -> tuple:
    """(median, min, max) over repetitions of other's time / own's time: own's throughput over other's, each
    repetition paired with the same repetition of the other row (the table's rule for every ratio)."""
    ratios = [o / t for t, o in zip(own, other, strict=True)]
    return statistics.median(ratios), min(ratios), max(ratios)


def best_against_best(rows: list) -> dict:
    """pcjax's fastest row against PyTorch's fastest row (by median throughput): {"pcjax", "torch": row names,
    "ratio", "ratio_min", "ratio_max": pcjax's throughput over torch's as the median (min, max) of the per-repetition
    ratios of the two rows' times, as every other ratio of the table}."""

    def fastest(of_pcjax: bool) -> dict:
        return max((r for r in rows if r["name"].startswith("pcjax") == of_pcjax), key=lambda r: r["throughput"])

    pcjax, torch = fastest(True), fastest(False)
    ratio, low, high = paired_ratio(pcjax["times_s"], torch["times_s"])
    return {"pcjax": pcjax["name"], "torch": torch["name"], "ratio": ratio, "ratio_min": low, "ratio_max": high}


def summarise(times: dict, items: int, reference: str, unit: str) -> list:
    """Rows {name, median_s, min_s, max_s, per_s, ratio vs reference (median, min, max of paired ratios)}."""
    rows = []
    for name, ts in times.items():
        row = {
            "name": name,
            "median_s": statistics.median(ts),
            "min_s": min(ts),
            "max_s": max(ts),
            "throughput": items / statistics.median(ts),
            "unit": unit,
            "times_s": ts,
        }
        if name != reference:
            row["ratio_vs"] = reference
            row["ratio"], row["ratio_min"], row["ratio_max"] = paired_ratio(ts, times[reference])
        rows.append(row)
    return rows


def pcjax_ratios(rows: list, times: dict) -> list:
    """Give every PyTorch row pcjax's throughput over its own: "pcjax_ratio" (median of the per-repetition ratios,
    its time / pcjax's time), "pcjax_ratio_min", "pcjax_ratio_max". Returns rows (changed in place)."""
    for row in rows:
        if not row["name"].startswith("pcjax"):
            row["pcjax_ratio"], row["pcjax_ratio_min"], row["pcjax_ratio_max"] = paired_ratio(
                times["pcjax"], times[row["name"]]
            )
    return rows


def _print_rows(title, rows, load_before):
    print(f"\n{title}  (load average before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f})")
    for r in rows:
        ratio = ""
        if "ratio" in r:
            ratio = f"   {r['ratio_vs']}/{r['name']} = {r['ratio']:.2f} ({r['ratio_min']:.2f}-{r['ratio_max']:.2f})"
        print(
            f"  {r['name']:<28} {r['throughput']:8.2f} {r['unit']:<12} median {r['median_s']:7.3f} s "
            f"({r['min_s']:.3f}-{r['max_s']:.3f}){ratio}",
            flush=True,
        )
    for r in rows:
        if "pcjax_ratio" in r:
            spread = f"{r['pcjax_ratio_min']:.2f}-{r['pcjax_ratio_max']:.2f}"
            print(f"    pcjax / {r['name']}: {r['pcjax_ratio']:.2f} ({spread})")


def train_figure(arch, size, b, reps, *, extras=False, bf16=True) -> dict:
    """pcjax's step against PyTorch eager NCHW (the reference), plus channels_last and (bf16) bf16 rows when
    extras."""
    from benchmarks import workloads as w

    models = w.torch_models(arch)
    trees = w.jax_trees(*models)
    runs, compile_s = {}, {}
    runs["pcjax"], compile_s["pcjax"] = w.jax_train_step(arch, size, b, trees=trees)
    if extras and bf16:
        runs["pcjax bf16"], compile_s["pcjax bf16"] = w.jax_train_step(arch, size, b, "bf16", trees=trees)
    runs["torch eager"] = w.torch_train_step(arch, size, b, models=w.torch_models(arch))
    if extras:
        runs["torch channels_last"] = w.torch_train_step(arch, size, b, channels_last=True, models=w.torch_models(arch))
    if extras and bf16:
        runs["torch bf16 autocast"] = w.torch_train_step(arch, size, b, bf16=True, models=w.torch_models(arch))
        runs["torch bf16 channels_last"] = w.torch_train_step(
            arch, size, b, bf16=True, channels_last=True, models=w.torch_models(arch)
        )
    for name, run in runs.items():  # warm-up (torch: allocator, oneDNN primitive caches)
        if not name.startswith("pcjax"):
            run()
    title = f"train step, {arch} {size}px, B = {b} originals ({4 * b} encoder images)"
    return {"figure": "train", "arch": arch, "size": size, "batch": b, "first_call_s": compile_s,
            **timed_rows(runs, reps, b, "originals/s", title)}  # fmt: skip


def timed_rows(runs: dict, reps: int, items: int, unit: str, title: str) -> dict:
    """Time `runs` both ways, print them and return {"rows" (alternating single steps), "steady_rows" (steady
    blocks), "best" and "best_steady" (best_against_best of each), "load_before", "load_after"}."""
    load_before = os.getloadavg()[0]
    times = alternate(runs, reps)
    rows = pcjax_ratios(summarise(times, items, "torch eager", unit), times)
    _print_rows(f"{title}, single steps alternating", rows, load_before)
    steady = steady_blocks(runs, reps)
    steady_rows = pcjax_ratios(summarise(steady, items, "torch eager", unit), steady)
    _print_rows(f"{title}, steady blocks (1 untimed + 3 timed steps per switch)", steady_rows, load_before)
    best, best_steady = best_against_best(rows), best_against_best(steady_rows)
    for label, b in (("alternating", best), ("steady", best_steady)):
        spread = f"{b['ratio_min']:.2f}-{b['ratio_max']:.2f}"
        print(f"  best against best ({label}): {b['pcjax']} / {b['torch']} = {b['ratio']:.2f} ({spread})")
    return {"rows": rows, "steady_rows": steady_rows, "best": best, "best_steady": best_steady,
            "load_before": load_before, "load_after": os.getloadavg()[0]}  # fmt: skip


def inference_figure(arch, size, b, reps, *, bf16=True) -> dict:
    """pcjax's inference against torch eager, channels_last and `jit.freeze`, and (bf16) the last two in bf16."""
    from benchmarks import workloads as w

    models = w.torch_models(arch)
    trees = w.jax_trees(*models)
    runs = {}
    runs["pcjax"], first = w.jax_inference(arch, size, b, trees=trees)
    modes = [("eager", False), ("channels_last", False), ("jit.freeze", False)]
    for mode, half in modes + ([("channels_last", True), ("jit.freeze", True)] if bf16 else []):
        name = f"torch {'bf16 ' if half else ''}{mode}"
        runs[name] = w.torch_inference(arch, size, b, mode=mode, bf16=half, models=w.torch_models(arch))
    title = f"inference (eval, batch norm folded on the pcjax side), {arch} {size}px, B = {b}"
    return {"figure": "inference", "arch": arch, "size": size, "batch": b, "first_call_s": first,
            **timed_rows(runs, reps, b, "images/s", title)}  # fmt: skip


def moco_figure(arch, size, b, queue, reps) -> dict:
    """pcjax's MoCo v2 step against the official step's semantics in PyTorch eager, same weights and views."""
    from benchmarks import workloads as w

    runs = {}
    runs["pcjax"], compile_s = w.jax_moco_step(arch, size, b, queue, module=w.moco_models(arch, queue))
    runs["torch eager"] = w.torch_moco_step(arch, size, b, queue, module=w.moco_models(arch, queue))
    runs["torch eager"]()  # warm-up
    title = f"MoCo v2 step, {arch} {size}px, B = {b} images (2 views), queue {queue}"
    return {"figure": "moco", "arch": arch, "size": size, "batch": b, "queue": queue,
            "first_call_s": {"pcjax": compile_s}, **timed_rows(runs, reps, b, "images/s", title)}  # fmt: skip


def probe(*args, env=None) -> dict:
    """The JSON line of `python -m benchmarks.probe ARGS` in a fresh interpreter; env: overrides of this process's
    environment."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-m", "benchmarks.probe", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env)  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"probe {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def compile_figure(arch, size, b, *, cold: bool) -> dict:
    """Cold (empty cache folder) and warm (same folder, second interpreter) compile of the pcjax train step; in
    --quick, only warm, against pcjax's default cache folder (which the in-process train figure filled)."""
    import pcjax

    result = {"figure": "compile", "arch": arch, "size": size, "batch": b}
    common = ["--arch", arch, "--size", str(size), "--batch", str(b)]
    if cold:
        with tempfile.TemporaryDirectory(prefix="pcjax_cache_") as folder:
            result["cold"] = probe("compile", "--cache", folder, *common)
            result["warm"] = probe("compile", "--cache", folder, *common)
    else:
        folder = pcjax.platform.settings()["compilation_cache"]
        if folder.startswith("user: "):
            folder = folder[len("user: ") :]
        elif folder == "off":
            folder = tempfile.mkdtemp(prefix="pcjax_")
        result["warm"] = probe("compile", "--cache", folder, *common)
    print(f"\ncompile of the train step, {arch} {size}px B = {b} (fresh interpreter each):")
    for kind in ("cold", "warm"):
        if kind in result:
            r = result[kind]
            print(f"  {kind:<5} trace+lower {r['trace_lower_s']:6.2f} s, compile {r['compile_s']:6.2f} s, "
                  f"first step {r['first_step_s']:6.2f} s, cache entries {r['cache_entries_before']} -> "
                  f"{r['cache_entries_after']}, peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)  # fmt: skip
    return result


def rss_figure(arch, size, b) -> dict:
    rows = {fw: probe("rss", "--framework", fw, "--arch", arch, "--size", str(size), "--batch", str(b))
            for fw in ("pcjax", "torch")}  # fmt: skip
    ratio = rows["pcjax"]["peak_rss_mb"] / rows["torch"]["peak_rss_mb"]
    print(f"\npeak RSS of the train step, {arch} {size}px B = {b}, 2 steps (fresh interpreter each; pcjax with its "
          "persistent cache as it stands):")  # fmt: skip
    for fw, r in rows.items():
        print(f"  {fw:<6} peak {r['peak_rss_mb']:7.0f} MB (before the first step {r['rss_before_mb']:.0f} MB)")
    print(f"  pcjax / torch peak: {ratio:.2f}")
    return {"figure": "rss", "arch": arch, "size": size, "batch": b, "rows": rows, "ratio": ratio}


def other_benchmarks(quick: bool) -> dict:
    """The loader and convert benchmarks that exist (their own output, kept as text)."""
    out = {}
    commands = {
        "loader": ["benchmarks.bench_loader", "--images", "48", "--repeats", "1"],
        "convert": ["benchmarks.bench_convert", "--repeats", "2"],
    }
    for name, command in commands.items():
        if quick:
            continue
        done = subprocess.run([sys.executable, "-m", *command], capture_output=True, text=True, cwd=ROOT)
        out[name] = {"command": "python -m " + " ".join(command), "returncode": done.returncode,
                     "output": done.stdout[-6000:] + done.stderr[-2000:]}  # fmt: skip
        print(f"\n=== {out[name]['command']}\n{done.stdout.strip()}", flush=True)
    return out


def quick_bf16_rows(status: dict) -> bool:
    """Whether the quick run times bf16 rows: only where the CPU has native bfloat16 instructions (status:
    pcjax.onednn.status(), its "bf16_isa"). Elsewhere both sides emulate bfloat16, torch's autocast step took 8x its
    float32 time (benchmarks/README.md, "A fourth CPU") and is no one's fastest setting, and its rows alone would
    take most of the quick run; it says so. The full run keeps them."""
    if status.get("bf16_isa"):
        return True
    print(
        "bf16 rows left out of the quick run: no native bfloat16 instructions on this CPU (AMX-BF16, AVX512-BF16), "
        "where torch's autocast step takes several times its float32 time; the full run keeps them",
        flush=True,
    )
    return False


def onednn_line(status: dict) -> str:
    """ "float32 convolutions through oneDNN 2.6.3, ..." (and where bfloat16 ones run) or why not
    (pcjax.onednn.status())."""
    if status["enabled"]:
        bf16 = (
            f"bfloat16 too ({status['bf16_isa']})" if status.get("bf16_isa") else "bfloat16 on XLA (no native bf16 ISA)"
        )
        xla_3x3 = "" if status.get("avx512", True) else " (3x3 ones on XLA: no AVX-512)"
        return f"float32 convolutions through oneDNN {status['version']}{xla_3x3}, {bf16}"
    return f"oneDNN not used ({status['reason']})"


def markdown(report: dict) -> str:
    m = report["machine"]
    cpu = m["cpu"]
    lines = [
        f"Measured {m['date']} on {cpu['model']}, {cpu['cores']} cores ({', '.join(cpu['flags'])}); "
        f"jax {m['jax']}, torch {m['torch']} ({m['torch_threads']} threads); XLA_FLAGS as pcjax left it: "
        f"`{m['pcjax_settings'].get('XLA_FLAGS')}`; {onednn_line(m['onednn'])}; load average at start "
        f"{m['load_average_at_start'][0]:.2f}.",
        "",
        "| figure | pcjax | PyTorch | pcjax / PyTorch (median, min-max) |",
        "| --- | --- | --- | --- |",
    ]
    for fig in report["figures"]:
        if fig["figure"] in ("train", "inference", "moco"):
            rows = {r["name"]: r for r in fig["rows"]}
            pc = rows["pcjax"]
            what = {"train": "train step", "inference": "inference", "moco": "MoCo v2 step"}[fig["figure"]]
            unit = "originals/s" if fig["figure"] == "train" else "img/s"
            for name, r in rows.items():
                if name.startswith("pcjax") and name != "pcjax":
                    ref = rows["torch eager"]
                    paired = [t / p for p, t in zip(r["times_s"], ref["times_s"], strict=True)]
                    lines.append(
                        f"| {what} {fig['arch']} {fig['size']} px B={fig['batch']}: {name} vs torch eager | "
                        f"{r['throughput']:.2f} {unit} | {ref['throughput']:.2f} | "
                        f"{statistics.median(paired):.2f} ({min(paired):.2f}-{max(paired):.2f}) |"
                    )
                elif not name.startswith("pcjax"):
                    lines.append(
                        f"| {what} {fig['arch']} {fig['size']} px B={fig['batch']}: {name} | "
                        f"{pc['throughput']:.2f} {unit} | {r['throughput']:.2f} | "
                        f"{r['pcjax_ratio']:.2f} ({r['pcjax_ratio_min']:.2f}-{r['pcjax_ratio_max']:.2f}) |"
                    )
            for key, label in (("best", "single steps alternating"), ("best_steady", "steady blocks")):
                if key in fig:
                    steady = {r["name"]: r for r in fig["rows" if key == "best" else "steady_rows"]}
                    best = fig[key]
                    lines.append(
                        f"| {what} {fig['arch']} {fig['size']} px B={fig['batch']}: best against best, {label}: "
                        f"{best['pcjax']} vs {best['torch']} | {steady[best['pcjax']]['throughput']:.2f} {unit} | "
                        f"{steady[best['torch']]['throughput']:.2f} | {best['ratio']:.2f} "
                        f"({best['ratio_min']:.2f}-{best['ratio_max']:.2f}) |"
                    )
        elif fig["figure"] == "compile":
            for kind in ("cold", "warm"):
                if kind in fig:
                    r = fig[kind]
                    total = r["trace_lower_s"] + r["compile_s"]
                    lines.append(
                        f"| compile train step {fig['arch']} {fig['size']} px B={fig['batch']}, {kind} cache | "
                        f"{total:.1f} s (trace+lower {r['trace_lower_s']:.1f}, compile {r['compile_s']:.1f}) | "
                        "- | - |"
                    )
        elif fig["figure"] == "rss":
            r = fig["rows"]
            lines.append(
                f"| peak RSS train step {fig['arch']} {fig['size']} px B={fig['batch']} | "
                f"{r['pcjax']['peak_rss_mb']:.0f} MB | {r['torch']['peak_rss_mb']:.0f} MB | {fig['ratio']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from pcjax.cli import OneLineParser, int_at_least

    parser = OneLineParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the headline figures only (3-10 minutes warm on 2 cores)")
    parser.add_argument("--json", help="write the full report (every repetition's time) to this file")
    parser.add_argument("--markdown", help="write the Markdown table to this file")
    parser.add_argument("--reps", type=int_at_least(1), help="timed repetitions per figure (default: 3 quick, 5 full)")
    parser.add_argument("--only", choices=("train", "inference"), help="one paper-size figure, float32 rows only")
    parser.add_argument("--batch", type=int_at_least(1), default=8, help="with --only: its batch (default 8)")
    args = parser.parse_args(argv)
    reps = args.reps or (3 if args.quick else 5)
    report = {"machine": machine(), "quick": args.quick, "reps": reps, "figures": []}
    m = report["machine"]
    print(f"{m['date']}  {m['cpu']['model']}, {m['cpu']['cores']} cores, flags {' '.join(m['cpu']['flags'])}")
    print(f"jax {m['jax']} ({', '.join(m['jax_devices'])}), torch {m['torch']} ({m['torch_threads']} threads); "
          f"pcjax settings {m['pcjax_settings']}; {onednn_line(m['onednn'])}")  # fmt: skip
    clock = Timer()
    figs = report["figures"]
    if args.only == "train":
        figs.append(train_figure("resnet50", 224, args.batch, reps, extras=True, bf16=False))
    elif args.only == "inference":
        figs.append(inference_figure("resnet50", 224, args.batch, reps, bf16=False))
    elif args.quick:
        bf16 = report["bf16_rows"] = quick_bf16_rows(m["onednn"])
        figs.append(train_figure("resnet50", 224, 2, reps, extras=True, bf16=bf16))
        figs.append(inference_figure("resnet50", 224, 8, reps, bf16=bf16))
        figs.append(moco_figure("resnet50", 224, 2, 65536, reps))
        figs.append(compile_figure("resnet50", 224, 2, cold=False))
    else:
        for b in (2, 8):
            figs.append(train_figure("resnet50", 224, b, reps, extras=b == 8))
        for b in (8, 32):
            figs.append(inference_figure("resnet50", 224, b, reps))
        for arch, size, b in (("resnet18", 32, 32), ("resnet18", 96, 16), ("resnet50", 96, 8)):
            figs.append(train_figure(arch, size, b, reps))
        figs.append(moco_figure("resnet50", 224, 8, 65536, reps))
        figs.append(compile_figure("resnet50", 224, 8, cold=True))
        figs.append(rss_figure("resnet50", 224, 8))
        report["other"] = other_benchmarks(args.quick)
    report["wall_s"] = clock.wall_s
    table = markdown(report)
    print(f"\n{table}\n(total {report['wall_s']:.0f} s)")
    from pcjax.files import atomic_write_bytes

    for path, text in ((args.json, json.dumps(report, indent=1)), (args.markdown, table)):
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            atomic_write_bytes(path, text.encode())
            print(f"wrote {path}")
    return 0
