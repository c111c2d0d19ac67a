"""The benchmark suite's bookkeeping (no timings are asserted): interleaved repetitions, paired ratios and the
Markdown table, on fake timings; and that its workloads build and run one step at a tiny size."""

import pytest

from benchmarks import suite


def test_alternate_interleaves_and_rotates_who_goes_first():
    calls = []
    runs = {name: (lambda name=name: calls.append(name)) for name in ("a", "b", "c")}
    times = suite.alternate(runs, reps=3)
    assert calls == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]
    assert {name: len(ts) for name, ts in times.items()} == {"a": 3, "b": 3, "c": 3}


def test_steady_blocks_take_an_untimed_step_after_each_switch_then_timed_ones():
    calls = []
    runs = {name: (lambda name=name: calls.append(name)) for name in ("a", "b")}
    times = suite.steady_blocks(runs, reps=2, steps=3)
    assert calls == ["a"] * 4 + ["b"] * 4 + ["b"] * 4 + ["a"] * 4  # 1 untimed + 3 timed; who goes first rotates
    assert {name: len(ts) for name, ts in times.items()} == {"a": 2, "b": 2}


def test_best_against_best_pairs_the_repetitions_of_each_sides_fastest_row():
    """The fastest row of each side by median throughput; their ratio the median of the per-repetition ratios
    (here 1.0, 1.75 and 0.8: 1.0), not the ratio of the medians (6 / 5 = 1.2), as every other ratio."""
    times = {"pcjax": [8.0, 8.0, 8.0], "pcjax bf16": [6.0, 4.0, 5.0], "torch eager": [9.0, 9.0, 9.0],
             "torch bf16 channels_last": [6.0, 7.0, 4.0]}  # fmt: skip
    rows = suite.summarise(times, items=4, reference="torch eager", unit="img/s")
    assert suite.best_against_best(rows) == {
        "pcjax": "pcjax bf16", "torch": "torch bf16 channels_last", "ratio": 1.0, "ratio_min": 0.8, "ratio_max": 1.75
    }  # fmt: skip


def test_summarise_pairs_each_repetition_with_the_reference():
    times = {"torch eager": [2.0, 4.0, 3.0], "pcjax": [1.0, 4.0, 1.0]}
    rows = {r["name"]: r for r in suite.summarise(times, items=8, reference="torch eager", unit="img/s")}
    assert rows["pcjax"]["ratio"] == 2.0  # median of the per-repetition ratios 2, 1, 3 (not 3 / 1)
    assert (rows["pcjax"]["ratio_min"], rows["pcjax"]["ratio_max"]) == (1.0, 3.0)
    assert rows["torch eager"]["throughput"] == 8 / 3.0 and "ratio" not in rows["torch eager"]


def _fake_report():
    times = {"pcjax": [1.0, 1.2, 1.1], "torch eager": [1.5, 1.5, 1.6], "torch channels_last": [1.0, 1.1, 0.9]}
    rows = suite.pcjax_ratios(suite.summarise(times, 8, "torch eager", "originals/s"), times)
    machine = {"date": "2026-12-13", "cpu": {"model": "Test CPU", "cores": 2, "flags": ["avx2"]}, "jax": "0",
               "torch": "0", "torch_threads": 2, "pcjax_settings": {"XLA_FLAGS": None},
               "onednn": {"enabled": True, "version": "2.6.3", "reason": None, "bf16_isa": None},
               "load_average_at_start": (0.1, 0.1, 0.1)}  # fmt: skip
    compile_fig = {"figure": "compile", "arch": "resnet50", "size": 224, "batch": 8,
                   "warm": {"trace_lower_s": 1.0, "compile_s": 0.5}}  # fmt: skip
    train_fig = {"figure": "train", "arch": "resnet50", "size": 224, "batch": 8, "rows": rows, "steady_rows": rows,
                 "best": suite.best_against_best(rows), "best_steady": suite.best_against_best(rows)}  # fmt: skip
    return {"machine": machine, "figures": [train_fig, compile_fig]}


def test_markdown_table_has_a_row_per_torch_variant_with_pcjax_over_torch():
    table = suite.markdown(_fake_report())
    lines = [line for line in table.splitlines() if line.startswith("| train step")]
    assert len(lines) == 4
    eager, channels_last, best, best_steady = lines
    # pcjax 8 / 1.1 s = 7.27 against torch channels_last 8 / 1.0 s = 8.00; the ratio paired as channels_last's row
    assert best.endswith("best against best, single steps alternating: pcjax vs torch channels_last | "
                         "7.27 originals/s | 8.00 | 0.92 (0.82-1.00) |")  # fmt: skip
    assert "best against best, steady blocks" in best_steady
    # paired per repetition: eager 1.5/1.0, 1.5/1.2, 1.6/1.1; channels_last 1.0/1.0, 1.1/1.2, 0.9/1.1
    assert eager.endswith(": torch eager | 7.27 originals/s | 5.33 | 1.45 (1.25-1.50) |")
    assert channels_last.endswith("| 0.92 (0.82-1.00) |") and "torch channels_last" in channels_last
    assert "| compile train step resnet50 224 px B=8, warm cache | 1.5 s" in table
    assert "Test CPU, 2 cores (avx2)" in table
    assert "float32 convolutions through oneDNN 2.6.3, bfloat16 on XLA (no native bf16 ISA)" in table
    report = _fake_report()
    report["machine"]["onednn"]["bf16_isa"] = "amx_bf16"
    assert "float32 convolutions through oneDNN 2.6.3, bfloat16 too (amx_bf16)" in suite.markdown(report)
    report = _fake_report()
    report["machine"]["onednn"] = {"enabled": False, "version": None, "reason": "PCJAX_ONEDNN=off"}
    assert "oneDNN not used (PCJAX_ONEDNN=off)" in suite.markdown(report)


def test_machine_report_has_what_the_table_reads():
    m = suite.machine()
    assert {"date", "cpu", "jax", "torch", "pcjax_settings", "onednn", "load_average_at_start"} <= set(m)
    assert suite.onednn_line(m["onednn"]).startswith(("float32 convolutions through oneDNN", "oneDNN not used"))


@pytest.mark.slow
def test_workloads_time_each_framework_on_the_same_weights_at_a_tiny_size():
    """The torch models' weights become a pcjax tree of model.init's layout; the train and inference workloads of
    both frameworks run under suite.alternate and give rows of finite, positive timings and pcjax / torch ratios."""
    import jax
    import numpy as np

    from benchmarks import workloads
    from pcjax import model

    models = workloads.torch_models("resnet18")
    trees = workloads.jax_trees(*models)
    layout = jax.eval_shape(lambda key: model.init(key, "resnet18"), jax.random.key(0))
    shapes = lambda tree: jax.tree.map(lambda x: (np.shape(x), np.dtype(x.dtype)), tree)
    assert shapes(trees) == shapes(layout)

    figures = {"train": {}, "inference": {}}
    figures["train"]["pcjax"], train_first_s = workloads.jax_train_step("resnet18", 32, 2, trees=trees)
    figures["train"]["torch eager"] = workloads.torch_train_step("resnet18", 32, 2, models=models)
    figures["inference"]["pcjax"], inference_first_s = workloads.jax_inference("resnet18", 32, 2, trees=trees)
    frozen = workloads.torch_inference("resnet18", 32, 2, mode="jit.freeze", models=models)
    figures["inference"]["torch jit.freeze"] = frozen
    bf16 = workloads.torch_inference("resnet18", 32, 2, mode="jit.freeze", bf16=True, models=models)
    figures["inference"]["torch bf16 jit.freeze"] = bf16
    assert all(np.isfinite(s) and s > 0 for s in (train_first_s, inference_first_s))
    for runs in figures.values():
        times = suite.alternate(runs, reps=2)
        reference = next(name for name in runs if name.startswith("torch"))
        rows = {r["name"]: r for r in suite.pcjax_ratios(suite.summarise(times, 2, reference, "img/s"), times)}
        assert set(rows) == set(runs)
        for name, row in rows.items():
            assert len(row["times_s"]) == 2 and all(np.isfinite(t) and t > 0 for t in row["times_s"])
            assert row["min_s"] <= row["median_s"] <= row["max_s"] and row["throughput"] == 2 / row["median_s"]
            ratios = ("ratio", "ratio_min", "ratio_max") if name == "pcjax" else ("pcjax_ratio", "pcjax_ratio_min")
            assert all(np.isfinite(row[k]) and row[k] > 0 for k in ratios)
        assert rows["pcjax"]["ratio"] == pytest.approx(rows[reference]["pcjax_ratio"])  # one pairing, two views


def fake_workloads(monkeypatch, built):
    """Replace the workloads that build steps (the paper's size takes minutes) by ones that record (arch, size,
    batch, bf16) in `built` and return runs that do nothing."""
    from benchmarks import workloads

    def step(label):
        def build(arch, size, b, *args, **kwargs):
            built.append((arch, size, b, "bf16" in args or kwargs.get("bf16", False)))
            run = lambda: None  # noqa: E731
            return (run, 0.5) if label.startswith("jax") else run

        return build

    names = (
        "jax_train_step",
        "jax_inference",
        "torch_train_step",
        "torch_inference",
        "jax_moco_step",
        "torch_moco_step",
    )
    for name in names:
        monkeypatch.setattr(workloads, name, step(name))
    monkeypatch.setattr(workloads, "torch_models", lambda arch: ("encoder", "head"))
    monkeypatch.setattr(workloads, "moco_models", lambda arch, queue: "module")
    monkeypatch.setattr(workloads, "jax_trees", lambda *models: ("params", "state"))


@pytest.mark.parametrize("isa, bf16", [(None, False), ("amx_bf16", True)])
def test_quick_run_times_bf16_rows_only_on_cpus_with_native_bf16(isa, bf16, monkeypatch, tmp_path, capsys):
    """--quick: the train (B = 2) and inference (B = 8) figures keep their bf16 variants where onednn.status()
    reports a bf16 ISA, and leave them out, saying so, where it reports none."""
    import json

    built = []
    fake_workloads(monkeypatch, built)
    real = suite.machine()
    monkeypatch.setattr(suite, "machine", lambda: {**real, "onednn": {**real["onednn"], "bf16_isa": isa}})
    monkeypatch.setattr(suite, "compile_figure", lambda *a, **k: {"figure": "compile"})
    out = tmp_path / "report.json"
    assert suite.main(["--quick", "--reps", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    train, inference = (f for f in report["figures"] if f["figure"] in ("train", "inference"))
    names = {f["figure"]: {r["name"] for r in f["rows"]} for f in (train, inference)}
    train_bf16 = {"pcjax bf16", "torch bf16 autocast", "torch bf16 channels_last"}
    inference_bf16 = {"torch bf16 channels_last", "torch bf16 jit.freeze"}
    assert (train_bf16 <= names["train"], inference_bf16 <= names["inference"]) == (bf16, bf16)
    assert {"pcjax", "torch eager", "torch channels_last"} <= names["train"]
    assert any(flag for *_, flag in built) == bf16 and report["bf16_rows"] == bf16
    assert ("bf16 rows left out of the quick run" in capsys.readouterr().out) == (not bf16)


@pytest.mark.parametrize("only, rows", [
    ("train", {"pcjax", "torch eager", "torch channels_last"}),
    ("inference", {"pcjax", "torch eager", "torch channels_last", "torch jit.freeze"}),
])  # fmt: skip
def test_only_runs_one_figure_at_the_given_batch_with_its_float32_rows(only, rows, monkeypatch, tmp_path):
    """--only builds one figure at --batch from the workloads (faked here: the paper's size takes minutes), no
    bf16 variant, and times and reports exactly those rows."""
    import json

    built = []
    fake_workloads(monkeypatch, built)
    out = tmp_path / "report.json"
    assert suite.main(["--only", only, "--batch", "3", "--reps", "1", "--json", str(out)]) == 0
    assert set(built) == {("resnet50", 224, 3, False)} and len(built) == len(rows)
    (figure,) = json.loads(out.read_text())["figures"]
    assert (figure["figure"], figure["batch"]) == (only, 3)
    assert {row["name"] for row in figure["rows"]} == {row["name"] for row in figure["steady_rows"]} == rows


def test_allocator_table_has_a_row_per_allocator_and_setting():
    from benchmarks import allocators

    found, missing = allocators.allocator_environments()
    assert found["system"]["PCJAX_ALLOCATOR"] == "system" and set(found) | set(missing) == {
        "system",
        "tcmalloc",
        "jemalloc",
    }
    assert all(
        env["LD_PRELOAD"].endswith(".so.4") or env["LD_PRELOAD"].endswith(".so.2")
        for name, env in found.items()
        if name != "system"
    )
    result = {"arch": "resnet50", "size": 224, "batch": 8, "steps": [[1.0]] * 3, "wall_s": 4.5, "user_s": 7.0,
              "kernel_s": 1.25, "minor_faults": 686000.0, "peak_rss_mb": 4209.0}  # fmt: skip
    results = [
        {"allocator": "system", **result, "after_torch": 0},
        {"allocator": "tcmalloc", **result, "after_torch": 1},
    ]
    table = allocators.markdown(results, ["jemalloc"], (2.5, 2.0, 1.0))
    assert "medians of 3 steps after an untimed one; load average at start 2.50; not installed: jemalloc" in table
    assert "| system | pcjax steps only | 4.50 | 7.00 | 1.25 | 686,000 | 4209 |" in table
    assert "| tcmalloc | 1 torch step(s) |" in table
