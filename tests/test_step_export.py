"""pcjax.step_export: the exported one-device train step takes the pmapped step's steps, is read back from its
cache folder by a later start (bit-identical to the exporting one), and is exported again whenever anything
that shapes it changes or its file is damaged."""

import os

import jax
import numpy as np
import pytest

from pcjax import model, step_export
from pcjax import train_step as ts

# The pmapped and the exported step are two programs on the same inputs; XLA fuses them differently (the exported
# one is vmapped over a device axis of 1), so float32 sums round differently: gradients differ by about 1e-4 of
# their rms (tests/test_train_step.py). Adam is scale-free, so on components whose gradient is near 0 that noise
# becomes a sizeable part of an update (lr), and later steps compound it (after two steps: 13 of conv1's 9,408
# weights off by 10-27 % of an update, batch-norm statistics by 2e-4); near-zero gradients (the head's biases
# before batch norm) differ by whole percents. Held after one Adam step: the batch-norm statistics within 1e-4 of
# each tensor's largest magnitude, the metrics (loss, Acc30, gradient norm) within 1e-5 relative, and fewer than
# 1 % of the parameters more than 10 % of an update apart; a wrong program (a loss term missing, another learning
# rate) moves most parameters by whole updates. The Adam moments are the gradients, which the gradient norm and
# the parameters check.
# At 64 px, not 32: at 32 px ResNet-18's last stage has 1x1 maps, and batch norm over a handful of them (B=2: 4 pose
# views, 2 positives; B=4 alike) is ill-conditioned in float32: the float32 gradient itself is 2-3 % off the float64
# one (every parameter alike, on every convolution path), so two programs agree only where they run the very same
# kernels. At 64 px (2x2 maps) it is 6e-5 off.
MOMENT_ATOL_SCALE, METRIC_RTOL, LR = 1e-4, 1e-5, 1e-3
SIZE, B = 64, 2
ONE = jax.local_devices()[:1]  # the tests' process has two host devices; the exported step is for one


def inputs(seed=0, arch="resnet18"):
    params, state = jax.jit(model.init, static_argnums=1)(jax.random.key(seed), arch)
    optimizer, _ = ts.recipe_step(lr=LR, lr_feat=LR, decay_step=100, config=ts.StepConfig())
    rng = np.random.default_rng(seed)
    batch = {n: rng.normal(size=(B, SIZE, SIZE, 3)).astype(np.float32) for n in ("original", "flipped", "positive")}
    low, high = np.array([0.0, -85.0, -175.0]), np.array([360.0, 85.0, 175.0])
    batch.update(
        {f"angles_{n}": rng.uniform(low, high, size=(B, 3)).astype(np.float32) for n in ("original", "flipped")}
    )
    return (params, state, optimizer.init(params)), ts.shard(ts.device_batch(batch, 1), ONE)


def steps(step, carry, batch, n=2):
    carry = ts.replicate(carry, ONE)
    for _ in range(n):
        *carry, metrics = step(*carry, batch)
    return ts.unreplicate((*carry, metrics))


def assert_steps_close(got, want):
    """(params, state, opt_state, metrics) after one step within the tolerances above (opt_state not compared)."""
    loose = total = 0
    for part, g_tree, w_tree in zip(
        ("params", "state", "metrics"), (*got[:2], got[3]), (*want[:2], want[3]), strict=True
    ):
        flat_got, flat_want = model.flatten(g_tree), model.flatten(w_tree)
        assert flat_got.keys() == flat_want.keys(), part
        for key, w in flat_want.items():
            g, w = np.asarray(flat_got[key], np.float64), np.asarray(w, np.float64)
            if part == "params":
                off = np.abs(g - w)
                loose += int(np.sum(off > 0.1 * LR))
                total += off.size
                continue
            atol = 0.0 if part == "metrics" else MOMENT_ATOL_SCALE * max(np.abs(w).max(), 1e-12)
            rtol = METRIC_RTOL if part == "metrics" else 0.0
            np.testing.assert_allclose(g, w, rtol=rtol, atol=atol, err_msg=f"{part} {key}")
    assert loose < 0.01 * total, f"{loose} of {total} parameters more than 10 % of an update apart"


def shapes_of(tree):
    """Each leaf's jax.ShapeDtypeStruct, its sharding kept."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def exported(folder, config=ts.StepConfig()):
    return ts.exported_recipe_step(lr_feat=LR, config=config, folder=None if folder is None else str(folder))


@pytest.mark.slow
def test_the_exported_step_takes_the_pmapped_steps_and_a_later_start_reads_it_back(tmp_path):
    carry, batch = inputs()
    _, pmapped = ts.recipe_step(lr=LR, lr_feat=LR, decay_step=100, config=ts.StepConfig())
    want = steps(pmapped, carry, batch, n=1)
    first = exported(tmp_path)
    got = steps(first, carry, batch, n=1)
    assert first.source == "exported" and set(got[3]) == set(want[3])
    assert_steps_close(got, want)
    files = sorted(os.listdir(tmp_path))
    assert len(files) == 2 and files[0].endswith(".bin") and files[1].endswith(".json")

    again = exported(tmp_path)  # a later start: same folder, same inputs
    repeat = steps(again, carry, batch, n=1)
    assert again.source == "cache"
    for g, w in zip(jax.tree.leaves(repeat), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))

    # a later start that loads the program while it reads its data (training.setup): from shapes alone
    background, prepared = exported(tmp_path), []
    shapes = (ts.recipe_carry_shapes(*carry[:2], lr_feat=LR, devices=ONE), shapes_of(batch))
    assert background.load_in_background(*shapes)
    with pytest.MonkeyPatch.context() as patch:  # the first call takes the program loaded in the background
        patch.setattr(background, "_prepare", lambda *a: prepared.append(a))
        loaded = steps(background, carry, batch, n=1)
    assert background.source == "cache" and prepared == []
    for g, w in zip(jax.tree.leaves(loaded), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


@pytest.mark.slow
def test_what_shapes_the_step_names_its_file_and_a_damaged_file_is_exported_again(tmp_path):
    carry, batch = inputs()
    leaves, treedef = jax.tree.flatten((*ts.replicate(carry, ONE), batch))
    static = ("recipe", False, 5e-4, ts.StepConfig())
    key = step_export.step_key(static, leaves, treedef)
    assert step_export.step_key(("recipe", True, 5e-4, ts.StepConfig()), leaves, treedef) != key
    assert step_export.step_key(("recipe", False, 5e-4, ts.StepConfig(tau=0.1)), leaves, treedef) != key
    bigger = [np.zeros((*x.shape[:-1], x.shape[-1] + 1), x.dtype) if x.ndim == 6 else x for x in leaves]
    assert step_export.step_key(static, bigger, treedef) != key
    other_tree = jax.tree.structure((*ts.replicate(inputs(arch="resnet34")[0], ONE), batch))
    assert step_export.step_key(static, leaves, other_tree) != key
    with pytest.MonkeyPatch.context() as patch:  # another CPU: other convolution paths (nn.conv_impl)
        other_cpu = not step_export.onednn.avx512()
        patch.setattr(step_export.onednn, "avx512", lambda: other_cpu)
        assert step_export.step_key(static, leaves, treedef) != key

    first = exported(tmp_path)
    steps(first, carry, batch)
    (binary,) = [name for name in os.listdir(tmp_path) if name.endswith(".bin")]
    with open(tmp_path / binary, "r+b") as f:  # one byte changed: the digest in the .json no longer matches
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    again = exported(tmp_path)
    steps(again, carry, batch)
    assert again.source == "exported"
    assert step_export.ExportedStep._read(str(tmp_path / binary[:-4]))[0] is not None  # rewritten whole


def test_loading_in_the_background_starts_only_for_a_cached_program(tmp_path):
    carry, batch = inputs()
    shapes = (ts.recipe_carry_shapes(*carry[:2], lr_feat=LR, devices=ONE), shapes_of(batch))
    assert not exported(None).load_in_background(*shapes)  # no cache folder: nothing kept to load
    assert not exported(tmp_path).load_in_background(*shapes)  # nothing cached yet: the first call exports
    assert os.listdir(tmp_path) == []


def test_a_failed_background_compile_is_raised_by_the_first_call(tmp_path, monkeypatch):
    carry, batch = inputs()
    shapes = (ts.recipe_carry_shapes(*carry[:2], lr_feat=LR, devices=ONE), shapes_of(batch))
    step = exported(tmp_path)
    leaves, treedef = jax.tree.flatten((*shapes[0], shapes[1]))
    open(step._path(leaves, treedef) + ".bin", "wb").close()  # as if cached: the thread is started

    class Lowered:
        def compile(self):
            raise RuntimeError("out of memory while loading")

    monkeypatch.setattr(step, "_prepare", lambda *a: Lowered())
    assert step.load_in_background(*shapes)
    with pytest.raises(RuntimeError, match="out of memory while loading"):
        step(*ts.replicate(carry, ONE), batch)
    assert step._loading is None


def test_the_cache_folder_follows_the_compilation_cache_setting(tmp_path):
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    assert step_export.cache_folder(env) == os.path.join(str(tmp_path), "pcjax", "steps")
    assert step_export.cache_folder({**env, "PCJAX_COMPILATION_CACHE": "0"}) is None
    assert len(step_export.source_digest()) == 64


def test_the_start_is_announced_once_after_the_first_call_returns():
    from pcjax.training import announcing_first_call

    events = []
    step = announcing_first_call(lambda x: events.append(("step", x)) or x + 1, lambda: events.append("announced"))
    assert [step(1), step(2), step(3)] == [2, 3, 4]
    assert events == [("step", 1), "announced", ("step", 2), ("step", 3)]
