"""One door per backbone: a toy encoder family registered in pcjax.model.BACKBONES alone (no other file touched)
initialises, predicts, folds its batch norm and round-trips a weights file through the same code as the ResNets."""

import jax
import numpy as np
import pytest

from pcjax import fold, inference, model, nn
from pcjax.backbones import Backbone

WIDTH = 8  # the toy's feature width


def toy_init(key, arch: str):
    """One 3x3 conv (3 -> WIDTH) and its BatchNorm under "stem". Returns (params, state)."""
    conv, _ = nn.conv2d_init(key, 3, WIDTH, 3)
    bn_params, bn_state = nn.batch_norm_init(WIDTH)
    return {"stem": {"conv": conv, "bn": bn_params}}, {"stem": {"bn": bn_state}}


def toy_apply(params, state, x, *, train: bool = False, axis_name=None):
    """x (N, H, W, 3) -> (features (N, WIDTH), new_state): conv, BatchNorm (or the folded bias), ReLU, mean pool."""
    stem = params["stem"]
    y = nn.conv2d(x, stem["conv"]["weight"], padding=1)
    if "bn" not in stem:  # folded by pcjax.fold
        return nn.global_avg_pool(nn.relu(y + stem["conv"]["bias"])), {"stem": {}}
    y, bn_state = nn.batch_norm(stem["bn"], state["stem"]["bn"], y, train=train, axis_name=axis_name)
    return nn.global_avg_pool(nn.relu(y)), {"stem": {"bn": bn_state}}


def toy_arch_of(params) -> str:
    """ "toy" for a tree with a stem conv; KeyError (another family) otherwise."""
    params["stem"]["conv"]["weight"]
    return "toy"


TOY = Backbone(
    init=toy_init,
    apply=toy_apply,
    feature_dim=lambda arch: WIDTH,
    arch_of=toy_arch_of,
    bn_after={"conv": "bn"},
    torch_prefixes=(("stem.conv", "features.0"), ("stem.bn", "features.1")),
)


@pytest.fixture
def toy(monkeypatch):
    """The toy family registered as architecture "toy"; its random model with batch-norm statistics far from 1."""
    monkeypatch.setitem(model.BACKBONES, "toy", TOY)
    params, state = model.init(jax.random.key(0), "toy")
    rng = np.random.default_rng(1)
    statistics = {"running_mean": rng.normal(0, 0.5, WIDTH), "running_var": rng.uniform(0.25, 2.25, WIDTH)}
    bn = {**state["encoder"]["stem"]["bn"], **{name: value.astype(np.float32) for name, value in statistics.items()}}
    state = {**state, "encoder": {"stem": {"bn": bn}}}
    return params, state


def images(n: int = 3, size: int = 16):
    return np.random.default_rng(2).normal(size=(n, size, size, 3)).astype(np.float32)


def test_the_registry_builds_and_recognises_the_toy_beside_the_resnets(toy):
    params, _ = toy
    assert params["head"]["compress"]["0"]["weight"].shape[0] == WIDTH  # head sized by the record's feature_dim
    assert model.encoder_arch(params["encoder"]) == "toy"
    assert model.encoder_arch(model.init(jax.random.key(1), "resnet18")[0]["encoder"]) == "resnet18"
    with pytest.raises(ValueError, match="no known architecture"):
        model.encoder_arch({"other": {"weight": np.zeros(3)}})


def test_the_toy_predicts_through_the_model_and_inference(toy):
    params, state = toy
    angles = np.asarray(model.predict(params, state, images()))
    assert angles.shape == (3, 3) and np.isfinite(angles).all()
    image = np.random.default_rng(3).integers(0, 256, (20, 24, 3), dtype=np.uint8)
    got = inference.predict_objects(params, state, image, [[0, 0, 24, 20]], image_size=16)
    assert got["angles"].shape == (1, 3)


def test_folding_uses_the_toy_fold_map_and_keeps_its_predictions(toy):
    params, state = toy
    folded_params, folded_state = fold.fold_model(params, state)
    assert sorted(model.flatten(folded_params["encoder"])) == ["stem.conv.bias", "stem.conv.weight"]
    assert model.flatten(folded_state["encoder"]) == {}
    assert model.encoder_arch(folded_params["encoder"]) == "toy"
    want, _ = model.apply(params, state, images(), train=False)
    got, _ = model.apply(folded_params, folded_state, images(), train=False)
    for name, value in want.items():
        np.testing.assert_allclose(np.asarray(got[name]), np.asarray(value), rtol=1e-5, atol=1e-5)


def test_a_toy_weights_file_round_trips_and_is_checked_against_the_toy_template(toy, tmp_path):
    params, state = toy
    model.save(tmp_path / "toy.safetensors", params, state)
    assert model.read_metadata(tmp_path / "toy.safetensors")["arch"] == "toy"
    loaded_params, loaded_state = model.load(tmp_path / "toy.safetensors")
    np.testing.assert_array_equal(
        model.predict(loaded_params, loaded_state, images()), model.predict(params, state, images())
    )
    wide = {
        **params,
        "encoder": {"stem": {**params["encoder"]["stem"], "bn": {"weight": np.ones(4), "bias": np.zeros(4)}}},
    }
    with pytest.raises(ValueError, match="stem.bn"):
        model.check_parameters(wide, state, "wide")


def test_torch_names_follow_the_record_prefixes_both_ways():
    assert TOY.torch_name("stem.conv.weight") == "features.0.weight"
    assert TOY.pcjax_name("features.1.running_var") == "stem.bn.running_var"
    assert TOY.torch_name("stem.convex.weight") == "stem.convex.weight"  # whole dotted parts only


def test_the_toy_converts_to_a_torch_checkpoint_with_its_torch_names_and_back(toy, tmp_path, request):
    pytest.importorskip("torch")
    from pcjax import convert
    from pcjax.convert import layout, torch_files

    request.addfinalizer(layout.expected_layout.cache_clear)  # no "toy" layout outlives the registration
    params, state = toy
    path = tmp_path / "toy.pth"
    assert convert.save_torch_checkpoint(path, params, state) == "toy"
    saved = torch_files.read_torch_file(str(path))
    assert sorted(saved["net_feat"]) == [
        *("features.0.weight", "features.1.bias", "features.1.num_batches_tracked"),
        *("features.1.running_mean", "features.1.running_var", "features.1.weight"),
    ]
    conversion = convert.read_torch_checkpoint(path)  # arch inferred from the torch names
    assert (conversion.arch, conversion.arch_inferred) == ("toy", True)
    np.testing.assert_array_equal(
        model.predict(conversion.params, conversion.state, images()), model.predict(params, state, images())
    )
    with pytest.raises(convert.ArchitectureError, match="toy, not the requested resnet18"):
        convert.read_torch_checkpoint(path, arch="resnet18")
