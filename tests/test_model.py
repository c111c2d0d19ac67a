"""ResNet encoders, the head and the full model against torch references with torchvision key names."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from pcjax import head, model, resnet
from reference.torch_models import BaselineEstimator, ResNet, random_head, random_resnet

REL = 1e-4  # eval-mode float32 outputs, relative to the largest output magnitude


def torch_to_tree(state_dict, skip=("fc.",)):
    """torch state_dict -> (params, state) nested dicts in JAX layout (independent of convert/)."""
    params, state = {}, {}
    for key, tensor in state_dict.items():
        if key.startswith(skip):
            continue
        value = tensor.detach().numpy()
        if value.ndim == 4:
            value = value.transpose(2, 3, 1, 0)
        elif value.ndim == 2:
            value = value.T
        leaf = key.rsplit(".", 1)[1]
        target = state if leaf in ("running_mean", "running_var", "num_batches_tracked") else params
        if leaf == "num_batches_tracked":
            value = value.astype(np.int32)
        *parents, leaf = key.split(".")
        node = target
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = jnp.asarray(value)
    return params, state


def _images(rng, n, size):
    return rng.normal(size=(n, size, size, 3)).astype(np.float32)


def _assert_close_rel(got, want, rel=REL):
    got, want = np.asarray(got), np.asarray(want)
    scale = np.max(np.abs(want))
    assert scale > 0
    err = np.max(np.abs(got - want)) / scale
    assert err < rel, f"max relative difference {err:.2e} >= {rel:.0e}"


def _shapes(tree):
    return {k: tuple(v.shape) for k, v in model.flatten(tree).items()}


@pytest.mark.parametrize("arch", ["resnet18", "resnet34", "resnet50", "resnet101"])
def test_init_layout_matches_torchvision_keys_and_shapes(arch):
    torch_params, torch_state = torch_to_tree(ResNet(arch).state_dict())
    params, state = jax.eval_shape(lambda k: resnet.init(k, arch), jax.random.PRNGKey(0))
    assert _shapes(params) == _shapes(torch_params)
    assert _shapes(state) == _shapes(torch_state)
    assert resnet.arch_of(params) == arch


def test_head_layout_matches_baseline_estimator():
    torch_params, torch_state = torch_to_tree(BaselineEstimator(2048).state_dict(), skip=())
    params, state = head.init(jax.random.PRNGKey(0), 2048)
    assert _shapes(params) == _shapes(torch_params)
    assert _shapes(state) == _shapes(torch_state)


@pytest.mark.parametrize("arch,size", [("resnet50", 64), ("resnet18", 48)])
def test_resnet_eval_matches_torch(arch, size):
    net = random_resnet(arch, seed=5)
    params, state = torch_to_tree(net.state_dict())
    x = _images(np.random.default_rng(0), 2, size)
    with torch.no_grad():
        want = net.features(torch.from_numpy(x.transpose(0, 3, 1, 2))).numpy()
    got, new_state = jax.jit(lambda p, s, x: resnet.apply(p, s, x, train=False))(params, state, x)
    _assert_close_rel(got, want)
    assert got.shape == (2, resnet.feature_dim(arch))
    assert model.flatten(new_state).keys() == model.flatten(state).keys()


def test_resnet_train_mode_matches_torch_including_running_stats():
    net = random_resnet("resnet18", seed=6).train()
    params, state = torch_to_tree(net.state_dict())
    x = _images(np.random.default_rng(1), 4, 40)
    want = net.features(torch.from_numpy(x.transpose(0, 3, 1, 2))).detach().numpy()
    got, new_state = resnet.apply(params, state, jnp.asarray(x), train=True)
    _assert_close_rel(got, want, rel=1e-3)  # batch statistics of 4 images amplify float32 rounding
    _, torch_state = torch_to_tree(net.state_dict())
    flat_got, flat_want = model.flatten(new_state), model.flatten(torch_state)
    for key, value in flat_want.items():
        if key.endswith("num_batches_tracked"):
            assert int(flat_got[key]) == int(value)
        else:
            _assert_close_rel(flat_got[key], value, rel=1e-3)


@pytest.mark.parametrize("train", [False, True])
def test_head_matches_torch(train):
    torch_head = random_head(512, seed=3).train(train)
    params, state = torch_to_tree(torch_head.state_dict(), skip=())
    feats = np.random.default_rng(2).normal(size=(6, 512)).astype(np.float32)
    want = torch_head(torch.from_numpy(feats))
    got, _ = head.apply(params, state, jnp.asarray(feats), train=train)
    assert set(got) == set(want)
    for name in want:
        _assert_close_rel(got[name], want[name].detach().numpy(), rel=1e-4 if not train else 1e-3)


def test_model_apply_and_predict():
    params, state = model.init(jax.random.PRNGKey(3), "resnet18")
    x = jnp.asarray(_images(np.random.default_rng(4), 3, 32))
    outputs, new_state = model.apply(params, state, x, train=True)
    assert {k: v.shape for k, v in outputs.items()} == {
        "cls_azi": (3, 24),
        "cls_ele": (3, 12),
        "cls_inp": (3, 24),
        "reg_azi": (3, 24),
        "reg_ele": (3, 12),
        "reg_inp": (3, 24),
    }
    assert not np.allclose(np.asarray(new_state["head"]["compress"]["1"]["running_mean"]), 0.0)
    angles = np.asarray(model.predict(params, state, x))
    assert angles.shape == (3, 3)
    assert np.all((angles[:, 0] >= 0) & (angles[:, 0] < 360))
    assert np.all(np.abs(angles[:, 1]) <= 90) and np.all(np.abs(angles[:, 2]) <= 180)


def test_save_load_round_trip_is_exact(tmp_path):
    params, state = model.init(jax.random.PRNGKey(7), "resnet18")
    state = jax.tree.map(lambda v: v + 1 if v.dtype == jnp.int32 else v + 0.25, state)
    path = tmp_path / "w.safetensors"
    model.save(path, params, state, metadata={"source": "unit test"})
    loaded_params, loaded_state = model.load(path)
    for a, b in [(params, loaded_params), (state, loaded_state)]:
        fa, fb = model.flatten(a), model.flatten(b)
        assert fa.keys() == fb.keys()
        for k in fa:
            assert fa[k].dtype == fb[k].dtype
            np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]))
    meta = model.read_metadata(path)
    assert meta["arch"] == "resnet18" and meta["source"] == "unit test" and meta["format"] == model.FORMAT
    assert [p.name for p in tmp_path.iterdir()] == ["w.safetensors"]  # no temp file left behind


def test_load_rejects_a_non_weights_file(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json")
    with pytest.raises(ValueError, match="bad.safetensors"):
        model.load(bad)


def _weights_file(path, flat, metadata=None):
    from safetensors.numpy import save_file

    save_file({k: np.asarray(v) for k, v in flat.items()}, str(path), metadata=metadata)
    return path


@pytest.fixture(scope="module")
def resnet18_flat():
    params, state = model.init(jax.random.key(0), "resnet18")
    return {k: np.asarray(v) for k, v in model.flatten({"params": params, "state": state}).items()}


def _changed(flat, key, value=None, *, drop=False, head_only=False):
    out = {k: v for k, v in flat.items() if not head_only or ".head." in k}
    if drop:
        del out[key]
    elif value is not None:
        out[key] = value
    return out


BAD_WEIGHTS = [
    # (name, change(flat) -> flat, message)
    ("missing", lambda f: _changed(f, "params.encoder.layer1.0.conv1.weight", drop=True),
     r"missing \['params.encoder.layer1.0.conv1.weight'\]$"),
    ("shape", lambda f: _changed(f, "params.head.fc_cls_azi.weight", np.zeros((3, 3), np.float32)),
     r"params.head.fc_cls_azi.weight is float32\[3, 3\], expected float32\[200, 24\]"),
    ("int32", lambda f: _changed(f, "params.encoder.conv1.weight", f["params.encoder.conv1.weight"].astype(np.int32)),
     r"params.encoder.conv1.weight is int32\[7, 7, 3, 64\], expected float32"),
    ("nan", lambda f: _changed(f, "state.head.compress.1.running_var", np.full(800, np.nan, np.float32)),
     r"state.head.compress.1.running_var holds non-finite values"),
    ("head-only shape", lambda f: _changed(f, "params.head.fc_reg_ele.bias", np.zeros(3, np.float32), head_only=True),
     r"params.head.fc_reg_ele.bias is float32\[3\], expected float32\[12\]"),
    ("head-only int", lambda f: _changed(f, "params.head.compress.3.bias", np.zeros(400, np.int64), head_only=True),
     r"params.head.compress.3.bias is int64\[400\], expected float32\[400\]"),
    ("stray state part", lambda f: _changed(f, "state.extra.x", np.zeros(3, np.float32)),
     r"unexpected part state.extra"),
    ("state of a part without params", lambda f: _changed(f, "state.encoder.bn1.running_mean", head_only=True)
     | {"state.encoder.bn1.running_mean": np.zeros(64, np.float32)}, r"unexpected part state.encoder"),
]  # fmt: skip


@pytest.mark.parametrize(("name", "change", "message"), BAD_WEIGHTS, ids=[b[0] for b in BAD_WEIGHTS])
def test_load_checks_keys_shapes_dtypes_and_finiteness_naming_the_first_bad_key(
    tmp_path, resnet18_flat, name, change, message
):
    path = _weights_file(tmp_path / "w.safetensors", change(resnet18_flat))
    with pytest.raises(ValueError, match=message) as info:
        model.load(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_load_casts_other_float_widths_to_float32(tmp_path, resnet18_flat):
    half = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in resnet18_flat.items()}
    params, state = model.load(_weights_file(tmp_path / "half.safetensors", half))
    dtypes = {v.dtype for v in model.flatten({"p": params, "s": state}).values()}
    assert dtypes == {np.dtype("float32"), np.dtype("int32")}


def test_template_is_init_traced_once_and_hands_out_fresh_trees():
    """model.template: init's shapes and dtypes; a caller editing its tree leaves the next call's untouched."""
    want = jax.eval_shape(lambda: model.init(jax.random.key(5), "resnet18"))
    first = model.template("resnet18")
    assert jax.tree.structure(first) == jax.tree.structure(want)
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(first)] == [(x.shape, x.dtype) for x in jax.tree.leaves(want)]
    del first[0]["encoder"]["conv1"]
    assert "conv1" in model.template("resnet18")[0]["encoder"]
