"""Training checkpoints: exact round trip of params, state and optax state; atomic writes; pruning; clear errors."""

import os

import jax
import numpy as np
import pytest

from pcjax import checkpoint
from pcjax import train_step as ts


def random_trees(rng):
    params = {
        "encoder": {"conv1": {"weight": rng.normal(size=(3, 3, 3, 4)).astype(np.float32)}},
        "head": {"fc_cls_azi": {"weight": rng.normal(size=(4, 24)).astype(np.float32), "bias": rng.normal(size=24)}},
    }
    params["head"]["fc_cls_azi"]["bias"] = params["head"]["fc_cls_azi"]["bias"].astype(np.float32)
    state = {
        "encoder": {
            "bn1": {
                "running_mean": rng.normal(size=4).astype(np.float32),
                "num_batches_tracked": np.int32(rng.integers(1, 1000)),
            }
        },
        "head": {},
    }
    return params, state


def trained_opt_state(optimizer, params, rng, steps=3):
    """An optax state after a few updates with random gradients (non-trivial moments and counts)."""
    opt_state = optimizer.init(params)
    for _ in range(steps):
        grads = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32), params)
        _, opt_state = optimizer.update(grads, opt_state, params)
    return opt_state


def assert_trees_equal(a, b):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("lr_feat", [1e-4, 0.0])
def test_round_trip_is_bitwise(tmp_path, lr_feat):
    rng = np.random.default_rng(0)
    params, state = random_trees(rng)
    optimizer = ts.make_optimizer(lr=1e-3, lr_feat=lr_feat, decay_step=2)
    opt_state = trained_opt_state(optimizer, params, rng)
    meta = {"step": 17, "epoch": 1, "step_in_epoch": 5, "rng": [1, 2], "config": {"arch": "resnet18"}}
    path = checkpoint.save(tmp_path, params=params, state=state, opt_state=opt_state, meta=meta)
    assert os.path.basename(path) == "step-000000017"
    got_params, got_state, got_opt, got_meta = checkpoint.load(path, optimizer.init(params), like=(params, state))
    assert_trees_equal(got_params, params)
    assert_trees_equal(got_state, state)
    assert_trees_equal(got_opt, jax.tree.map(np.asarray, opt_state))
    assert got_meta == meta
    # the restored state continues exactly like the original
    grads = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32), params)
    want, _ = optimizer.update(grads, opt_state, params)
    got, _ = optimizer.update(grads, got_opt, got_params)
    assert_trees_equal(got, want)


def test_keeps_latest_two_and_ignores_incomplete(tmp_path):
    rng = np.random.default_rng(1)
    params, state = random_trees(rng)
    optimizer = ts.make_optimizer(lr=1e-3, lr_feat=1e-3, decay_step=2)
    opt_state = optimizer.init(params)
    for step in (3, 6, 9):
        checkpoint.save(tmp_path, params=params, state=state, opt_state=opt_state, meta={"step": step})
    names = sorted(os.listdir(checkpoint.checkpoint_dir(tmp_path)))
    assert names == ["step-000000006", "step-000000009"]
    # a run killed mid-write leaves a temporary folder, or a folder without meta.json: neither counts
    root = checkpoint.checkpoint_dir(tmp_path)
    os.makedirs(os.path.join(root, ".tmp-step-000000012-abc"))
    os.makedirs(os.path.join(root, "step-000000015"))
    assert checkpoint.latest(tmp_path).endswith("step-000000009")
    checkpoint.save(tmp_path, params=params, state=state, opt_state=opt_state, meta={"step": 10})
    assert not any(n.startswith(".tmp") for n in os.listdir(root))
    assert checkpoint.latest(tmp_path).endswith("step-000000010")
    assert checkpoint.latest(tmp_path / "nothing") is None


def test_resaving_a_step_replaces_it(tmp_path):
    rng = np.random.default_rng(2)
    params, state = random_trees(rng)
    optimizer = ts.make_optimizer(lr=1e-3, lr_feat=1e-3, decay_step=2)
    opt_state = optimizer.init(params)
    checkpoint.save(tmp_path, params=params, state=state, opt_state=opt_state, meta={"step": 4, "tag": "a"})
    checkpoint.save(tmp_path, params=params, state=state, opt_state=opt_state, meta={"step": 4, "tag": "b"})
    assert checkpoint.read_meta(checkpoint.latest(tmp_path))["tag"] == "b"


def test_mismatched_optimiser_and_corrupt_files_raise_clear_errors(tmp_path):
    rng = np.random.default_rng(3)
    params, state = random_trees(rng)
    trained = ts.make_optimizer(lr=1e-3, lr_feat=1e-3, decay_step=2)
    path = checkpoint.save(
        tmp_path, params=params, state=state, opt_state=trained_opt_state(trained, params, rng), meta={"step": 1}
    )
    frozen = ts.make_optimizer(lr=1e-3, lr_feat=0.0, decay_step=2)
    with pytest.raises(ValueError, match="unexpected optimiser state entries"):
        checkpoint.load(path, frozen.init(params))
    params_only, _, none, _ = checkpoint.load(path)
    assert none is None and params_only.keys() == params.keys()
    other = {**params, "head": {"fc_cls_azi": {**params["head"]["fc_cls_azi"], "bias": np.zeros(12, np.float32)}}}
    with pytest.raises(ValueError, match=r"params.head.fc_cls_azi.bias is float32\[24\], expected float32\[12\]"):
        checkpoint.load(path, like=(other, state))
    with pytest.raises(ValueError, match=r"missing \['params.encoder.conv2.weight'\]"):
        checkpoint.load(path, like=({**params, "encoder": {**params["encoder"], "conv2": {"weight": 0}}}, state))

    with open(os.path.join(path, checkpoint.ARRAYS), "wb") as f:
        f.write(b"not safetensors")
    with pytest.raises(ValueError, match="arrays.safetensors: not a readable checkpoint"):
        checkpoint.load(path, trained.init(params))
    with open(os.path.join(path, checkpoint.META), "w") as f:
        f.write("{broken")
    with pytest.raises(ValueError, match="meta.json: unreadable checkpoint metadata"):
        checkpoint.read_meta(path)


def _saved(tmp_path, step=1):
    params, state = random_trees(np.random.default_rng(4))
    optimizer = ts.make_optimizer(lr=1e-3, lr_feat=1e-3, decay_step=2)
    return checkpoint.save(tmp_path, params=params, state=state, opt_state=optimizer.init(params), meta={"step": step})


def test_a_folder_without_arrays_is_not_a_checkpoint(tmp_path):
    _saved(tmp_path, step=3)
    half_deleted = _saved(tmp_path, step=6)
    os.unlink(os.path.join(half_deleted, checkpoint.ARRAYS))  # meta.json left, arrays gone
    assert checkpoint.latest(tmp_path).endswith("step-000000003")


@pytest.mark.parametrize("text", ["[1, 2]", '{"epoch": 1}', '{"step": "7"}', '{"step": -1}', '{"step": true}'])
def test_malformed_metadata_is_a_one_line_error_naming_the_file(tmp_path, text):
    path = _saved(tmp_path)
    with open(os.path.join(path, checkpoint.META), "w") as f:
        f.write(text)
    with pytest.raises(ValueError, match=r"meta.json: not checkpoint metadata \(expected a JSON object with a non-"):
        checkpoint.read_meta(path)


def test_the_checkpoint_just_written_is_kept_even_beside_newer_ones(tmp_path):
    for step in (6, 9):
        _saved(tmp_path, step)
    assert os.path.isdir(_saved(tmp_path, step=3))


def test_checkpoint_folders_and_files_get_the_usual_modes(tmp_path):
    umask = os.umask(0o022)
    try:
        path = _saved(tmp_path)
    finally:
        os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o755
    assert {os.stat(os.path.join(path, name)).st_mode & 0o777 for name in os.listdir(path)} == {0o644}


def test_a_full_disk_names_the_checkpoint_and_the_space_it_needs(tmp_path, monkeypatch):
    import errno

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    kept = _saved(tmp_path, step=3)
    monkeypatch.setattr(os, "write", full)
    with pytest.raises(
        OSError, match=r"step-000000004: no space left on device \(writing [\d.]+ kB, [\d.]+ [kMGT]?B free\)"
    ):
        _saved(tmp_path, step=4)
    monkeypatch.undo()
    assert checkpoint.latest(tmp_path) == kept and os.listdir(checkpoint.checkpoint_dir(tmp_path)) == ["step-000000003"]
