"""pcjax.convert: torch checkpoints in every supported layout -> pcjax trees -> torch, checked against torch models.

Checkpoints are built here from reference/torch_models.py with random weights and random batch-norm statistics.
Most checks use resnet18 at 64x64 (cheap); one checks resnet50 in the MoCo v2 layout.
"""

import os
import re
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import torch

from pcjax import convert
from pcjax import model as pc_model
from pcjax import resnet as pc_resnet
from pcjax.convert.__main__ import main
from pcjax.convert.verify import compare
from reference import torch_functional
from reference.torch_models import decode_reference, random_head, random_resnet

RTOL = 1e-4  # max |jax - torch| / max |torch|
STATE_LEAVES = ("running_mean", "running_var", "num_batches_tracked")


def max_rel(actual, expected) -> float:
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    return float(np.max(np.abs(actual - expected)) / np.max(np.abs(expected)))


def expected_trees(parts: dict):
    """Independent torch -> JAX mapping: {part: torch state_dict} -> (params, state) nested dicts of numpy."""
    trees = {"params": {}, "state": {}}
    for part, sd in parts.items():
        for name, tensor in sd.items():
            array = tensor.numpy()
            array = array.transpose(2, 3, 1, 0) if array.ndim == 4 else array.T if array.ndim == 2 else array
            *path, leaf = [part, *name.split(".")]
            node = trees["state" if leaf in STATE_LEAVES else "params"]
            for key in path:
                node = node.setdefault(key, {})
            node[leaf] = array
    return trees["params"], trees["state"]


def assert_trees_equal(actual: dict, expected: dict, where: str = ""):
    assert sorted(actual) == sorted(expected), where
    for key, value in expected.items():
        if isinstance(value, dict):
            assert_trees_equal(actual[key], value, f"{where}.{key}")
        else:
            assert actual[key].shape == value.shape and actual[key].dtype == value.dtype, f"{where}.{key}"
            np.testing.assert_array_equal(actual[key], value, err_msg=f"{where}.{key}")


def without_fc(sd: dict) -> dict:
    return {k: v for k, v in sd.items() if not k.startswith("fc.")}


def moco_v2_state_dict(query: dict, key: dict | None, seed: int, queue_size: int = 256) -> dict:
    """MoCo v2 release layout: encoder_q/encoder_k with an MLP projection fc.0/fc.2, plus the queue buffers."""
    gen = torch.Generator().manual_seed(seed)
    sd = {}
    encoders = {"module.encoder_q.": query, **({} if key is None else {"module.encoder_k.": key})}
    for prefix, encoder in encoders.items():
        width = encoder["fc.weight"].shape[1]
        projection = {
            "fc.0.weight": torch.randn(width, width, generator=gen),
            "fc.0.bias": torch.randn(width, generator=gen),
            "fc.2.weight": torch.randn(128, width, generator=gen),
            "fc.2.bias": torch.randn(128, generator=gen),
        }
        sd.update({prefix + k: v for k, v in {**without_fc(encoder), **projection}.items()})
    sd["module.queue"] = torch.randn(128, queue_size, generator=gen)
    sd["module.queue_ptr"] = torch.zeros(1, dtype=torch.long)
    return sd


@pytest.fixture(scope="module")
def nets():
    """resnet18 (fc 128 as PoseContrast's net_feat) + head, random weights and BN statistics, eval mode."""
    encoder = random_resnet("resnet18", seed=11, num_classes=128)
    return encoder, random_head(encoder.feature_dim, seed=12)


@pytest.fixture(scope="module")
def files(nets, tmp_path_factory):
    """One checkpoint file per supported layout, all holding the same encoder (and the head for posecontrast)."""
    encoder, head = nets
    sd = encoder.state_dict()
    key_sd = random_resnet("resnet18", seed=13, num_classes=128).state_dict()
    moco_v2 = moco_v2_state_dict(sd, key_sd, seed=14)
    objects = {
        "moco-v2": {"epoch": 800, "arch": "resnet18", "state_dict": moco_v2, "optimizer": {"state": {}}},
        "moco-v1": {"epoch": 200, "state_dict": {f"module.encoder_q.{k}": v for k, v in sd.items()}},
        "posecontrast-moco": {
            "model": {k.removeprefix("module.encoder_q."): v for k, v in moco_v2.items() if "encoder_q" in k},
            "__author__": "MOCO",
        },
        "torchvision": sd,
        "torchvision-module": {  # DataParallel / SwAV style, with SwAV's projection head and prototypes
            **{f"module.{k}": v for k, v in sd.items()},
            "module.projection_head.0.weight": torch.randn(64, 512),
            "module.prototypes.weight": torch.randn(30, 64),
        },
        "posecontrast": {"epoch": 14, "net_feat": sd, "net_vp": head.state_dict()},
    }
    folder = tmp_path_factory.mktemp("checkpoints")
    paths = {}
    for name, obj in objects.items():
        paths[name] = folder / f"{name}.pth"
        torch.save(obj, paths[name])
    return paths


FORMATS = {  # file -> format reported
    "moco-v2": "moco-v2",
    "moco-v1": "moco-v1",
    "posecontrast-moco": "posecontrast-moco",
    "torchvision": "torchvision",
    "torchvision-module": "torchvision",
    "posecontrast": "posecontrast",
}


def tensor_names(obj, prefix: str = "") -> set:
    """Dotted names of every tensor in a checkpoint object (nested dicts)."""
    if isinstance(obj, torch.Tensor):
        return {prefix}
    if isinstance(obj, dict):
        return set().union(*(tensor_names(v, f"{prefix}{k}.") for k, v in obj.items()))
    return set()


@pytest.mark.parametrize("name", list(FORMATS))
def test_every_format_gives_the_encoder_transposed_exactly(name, files, nets):
    encoder, head = nets
    conversion = convert.read_torch_checkpoint(files[name])
    assert conversion.format == FORMATS[name] and conversion.arch == "resnet18" and conversion.arch_inferred
    # Every tensor of the file is either converted or deliberately dropped, and only classifiers / projections,
    # the MoCo key encoder and the queue are dropped.
    kept = {conversion.prefix[part] + k for part, sd in conversion.torch.items() for k in sd}
    in_file = {n[:-1] for n in tensor_names(torch.load(files[name], weights_only=True))}
    assert kept | set(conversion.dropped) == in_file and not kept & set(conversion.dropped)
    assert all(
        re.search(r"(^|\.)(fc\.|encoder_k\.|queue|projection_head\.|prototypes\.)", n) for n in conversion.dropped
    )
    assert any(".fc." in f".{n}" for n in conversion.dropped)
    parts = {"encoder": without_fc(encoder.state_dict())}
    if name == "posecontrast":
        parts["head"] = head.state_dict()
    params, state = expected_trees(parts)
    assert_trees_equal(conversion.params, params)
    assert_trees_equal(conversion.state, state)
    # ... and the trees have exactly pcjax's own structure and shapes.
    init = (lambda k: pc_model.init(k, "resnet18")) if "head" in parts else (lambda k: pc_resnet.init(k, "resnet18"))
    template = jax.eval_shape(init, jax.random.key(0))
    if "head" not in parts:
        template = ({"encoder": template[0]}, {"encoder": template[1]})
    shapes = lambda tree: jax.tree.map(lambda x: np.shape(x), tree)
    assert jax.tree.structure(shapes(conversion.params)) == jax.tree.structure(shapes(template[0]))
    assert shapes(conversion.params) == shapes(template[0]) and shapes(conversion.state) == shapes(template[1])


def test_features_and_head_outputs_match_torch(files, nets):
    encoder, head = nets
    params, state = convert.load_torch_checkpoint(files["posecontrast"])
    images = np.random.default_rng(0).standard_normal((3, 64, 64, 3), dtype=np.float32)
    with torch.no_grad():
        torch_feats = encoder.features(torch.from_numpy(images).permute(0, 3, 1, 2))
        torch_out = head(torch_feats)
    feats, _ = pc_model.features(params, state, images, train=False)
    assert max_rel(feats, torch_feats) < RTOL
    outputs, _ = pc_model.head_apply(params, state, feats, train=False)
    for name, expected in torch_out.items():
        assert max_rel(outputs[name], expected) < RTOL, name


def test_predict_matches_the_reference_decoding(files, nets):
    """pcjax.model.predict == (argmax bin + offset) · 15° of the torch outputs, mapped to dataset convention."""
    encoder, head = nets
    params, state = convert.load_torch_checkpoint(files["posecontrast"])
    images = np.random.default_rng(1).standard_normal((16, 64, 64, 3), dtype=np.float32) * 3.0
    with torch.no_grad():
        torch_out = head(encoder.features(torch.from_numpy(images).permute(0, 3, 1, 2)))
    binned = decode_reference(torch_out).numpy().astype(np.float64)
    expected = np.stack(
        [(360.0 - binned[:, 0]) % 360.0, np.clip(binned[:, 1] - 90.0, -90.0, 90.0), binned[:, 2] % 360.0 - 180.0], 1
    )
    predicted = np.asarray(pc_model.predict(params, state, images), np.float64)
    # Skip samples whose best two bin scores nearly tie: float noise may legitimately pick either bin there.
    margins = np.stack(
        [np.diff(np.sort(torch_out[f"cls_{a}"].numpy(), 1)[:, -2:], axis=1)[:, 0] for a in "azi ele inp".split()], 1
    )
    clear = (margins > 1e-3).all(axis=1)
    assert clear.sum() >= 8
    diff = predicted - expected
    diff[:, [0, 2]] = (diff[:, [0, 2]] + 180.0) % 360.0 - 180.0  # azimuth and in-plane compare on the circle
    np.testing.assert_allclose(diff[clear], 0.0, atol=1e-3)


def test_resnet50_moco_v2_matches_torch(tmp_path):
    query = random_resnet("resnet50", seed=21, num_classes=2048)
    sd = query.state_dict()
    path = tmp_path / "moco_v2_800ep_pretrain.pth.tar"
    # The key encoder is left out here to keep the file small; dropping it is checked on resnet18 above.
    torch.save({"epoch": 800, "arch": "resnet50", "state_dict": moco_v2_state_dict(sd, None, seed=22)}, path)
    params, state = convert.load_torch_checkpoint(path, arch="resnet50")
    assert sorted(params) == ["encoder"]
    images = np.random.default_rng(2).standard_normal((2, 64, 64, 3), dtype=np.float32)
    with torch.no_grad():
        expected = query.features(torch.from_numpy(images).permute(0, 3, 1, 2))
    feats, _ = pc_model.features(params, state, images, train=False)
    assert feats.shape == (2, 2048)
    assert max_rel(feats, expected) < RTOL


# ---------------------------------------------------------------- errors


def test_truncated_empty_and_foreign_files_give_one_line_errors(files, tmp_path, capsys):
    data = files["torchvision"].read_bytes()
    cases = {
        "truncated.pth": data[: len(data) // 2],
        "empty.pth": b"",
        "notes.pth": b"azimuth,elevation\n1,2\n",
        "noise.pth": np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
    }
    for name, content in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(convert.NotACheckpointError, match=name):
            convert.load_torch_checkpoint(path)
        assert main([str(path), str(tmp_path / "out.safetensors")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and name in err and err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(convert.NotACheckpointError, match="no such file"):
        convert.load_torch_checkpoint(tmp_path / "absent.pth")
    assert not (tmp_path / "out.safetensors").exists()


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickled_code_is_refused_and_never_run(tmp_path, nets):
    marker = tmp_path / "was-run"
    path = tmp_path / "evil.pth"
    torch.save({"state_dict": nets[0].state_dict(), "hook": _RunsCode(str(marker))}, path)
    with pytest.raises(convert.UnsafeCheckpointError, match=r"(io|builtins)\.open"):
        convert.load_torch_checkpoint(path)
    assert not marker.exists()
    import argparse

    torch.save({"state_dict": nets[0].state_dict(), "args": argparse.Namespace(lr=0.1)}, path)
    with pytest.raises(convert.UnsafeCheckpointError, match=r"argparse\.Namespace"):
        convert.load_torch_checkpoint(path)


def test_not_a_resnet_is_an_unknown_format(tmp_path):
    for obj in ({"weight": torch.randn(3, 3), "epoch": 3}, [torch.randn(2)], torch.randn(4)):
        path = tmp_path / "other.pth"
        torch.save(obj, path)
        with pytest.raises(convert.UnknownFormatError, match="other.pth"):
            convert.load_torch_checkpoint(path)


def test_wrong_architecture(files, tmp_path, nets):
    with pytest.raises(convert.ArchitectureError, match="resnet18.*not the requested resnet50"):
        convert.load_torch_checkpoint(files["torchvision"], arch="resnet50")
    sd = dict(nets[0].state_dict())
    sd.update({k.replace("layer1.1.", "layer1.2."): v for k, v in sd.items() if k.startswith("layer1.1.")})
    path = tmp_path / "three_blocks.pth"
    torch.save(sd, path)
    with pytest.raises(convert.ArchitectureError, match=r"basic blocks \(3, 2, 2, 2\)"):
        convert.load_torch_checkpoint(path)
    with pytest.raises(convert.KeyMismatchError) as info:  # given an arch, the same file is checked key by key
        convert.load_torch_checkpoint(path, arch="resnet18")
    assert (
        sorted(info.value.unexpected) == sorted(k for k in sd if k.startswith("layer1.2.")) and not info.value.missing
    )


def _edited_posecontrast(nets, tmp_path, edit):
    encoder, head = nets
    obj = {"epoch": 1, "net_feat": dict(encoder.state_dict()), "net_vp": dict(head.state_dict())}
    edit(obj)
    path = tmp_path / "edited.pth"
    torch.save(obj, path)
    with pytest.raises(convert.KeyMismatchError) as info:
        convert.load_torch_checkpoint(path)
    assert "edited.pth" in str(info.value)
    return info.value


def test_missing_keys_are_named(nets, tmp_path):
    def edit(obj):
        del obj["net_feat"]["layer2.0.bn1.running_var"], obj["net_vp"]["fc_cls_ele.bias"]

    err = _edited_posecontrast(nets, tmp_path, edit)
    assert err.missing == ["net_feat.layer2.0.bn1.running_var", "net_vp.fc_cls_ele.bias"]
    assert not err.unexpected and not err.mismatched


def test_unexpected_keys_are_named(nets, tmp_path):
    def edit(obj):
        obj["net_feat"]["layer4.1.bn3.weight"] = torch.ones(512)
        obj["net_vp"]["fc_cls_obj.weight"] = torch.ones(3, 200)

    err = _edited_posecontrast(nets, tmp_path, edit)
    assert err.unexpected == ["net_feat.layer4.1.bn3.weight", "net_vp.fc_cls_obj.weight"]
    assert not err.missing and not err.mismatched


def test_wrong_shapes_are_named(nets, tmp_path):
    def edit(obj):
        obj["net_feat"]["layer3.1.conv2.weight"] = torch.ones(256, 256, 1, 1)
        obj["net_vp"]["compress.0.weight"] = torch.ones(800, 2048)  # a resnet50-sized head on resnet18 features

    err = _edited_posecontrast(nets, tmp_path, edit)
    assert [m.split(" ")[0] for m in err.mismatched] == ["net_feat.layer3.1.conv2.weight", "net_vp.compress.0.weight"]
    assert "(256, 256, 1, 1), expected (256, 256, 3, 3)" in err.mismatched[0]


def test_all_problems_are_reported_at_once(nets, tmp_path):
    def edit(obj):
        del obj["net_feat"]["bn1.bias"]
        obj["net_feat"]["extra.weight"] = torch.ones(1)
        obj["net_vp"]["fc_reg_inp.bias"] = torch.ones(25)

    err = _edited_posecontrast(nets, tmp_path, edit)
    assert err.missing == ["net_feat.bn1.bias"] and err.unexpected == ["net_feat.extra.weight"]
    assert err.mismatched == ["net_vp.fc_reg_inp.bias (shape (25,), expected (24,))"]
    assert all(name in str(err) for name in ("net_feat.bn1.bias", "net_feat.extra.weight", "net_vp.fc_reg_inp.bias"))


def test_moco_keys_outside_the_encoders_are_unexpected(tmp_path, nets):
    sd = {f"module.encoder_q.{k}": v for k, v in nets[0].state_dict().items()}
    sd["module.predictor.0.weight"] = torch.ones(4, 4)
    path = tmp_path / "moco_plus.pth"
    torch.save({"state_dict": sd}, path)
    with pytest.raises(convert.KeyMismatchError) as info:
        convert.load_torch_checkpoint(path)
    assert info.value.unexpected == ["state_dict.module.predictor.0.weight"]


def test_old_torchvision_files_without_num_batches_tracked(tmp_path, nets):
    sd = {k: v for k, v in nets[0].state_dict().items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "resnet18-5c106cde.pth"
    torch.save(sd, path)
    conversion = convert.read_torch_checkpoint(path)
    assert conversion.notes and "num_batches_tracked" in conversion.notes[0]
    assert conversion.state["encoder"]["layer1"]["0"]["bn1"]["num_batches_tracked"] == 0


# ---------------------------------------------------------------- back to torch


def _assert_bit_identical(actual: dict, expected: dict):
    assert list(actual) == list(expected)  # same keys, in torch's order
    for name, tensor in expected.items():
        assert actual[name].dtype == tensor.dtype and actual[name].shape == tensor.shape, name
        as_bits = lambda t: t.contiguous().view(torch.int32) if t.dtype == torch.float32 else t
        assert torch.equal(as_bits(actual[name]), as_bits(tensor)), name


def test_round_trip_through_a_weights_file_is_bit_identical(files, nets, tmp_path):
    encoder, head = nets
    weights, back = tmp_path / "model.safetensors", tmp_path / "back.pth"
    conversion = convert.convert_to_safetensors(files["posecontrast"], weights)
    assert pc_model.read_metadata(weights)["source_format"] == "posecontrast"
    assert main([str(weights), str(back)]) == 0
    loaded = torch.load(back, weights_only=True)
    assert sorted(loaded) == ["net_feat", "net_vp"]
    _assert_bit_identical(loaded["net_feat"], without_fc(encoder.state_dict()))
    _assert_bit_identical(loaded["net_vp"], head.state_dict())
    assert loaded["net_feat"]["bn1.num_batches_tracked"].dtype == torch.int64
    # The paper's code and a torchvision-layout model load it: strictly, apart from fc.
    fresh = random_resnet("resnet18", seed=99, num_classes=128)
    result = fresh.load_state_dict(loaded["net_feat"], strict=False)
    assert sorted(result.missing_keys) == ["fc.bias", "fc.weight"] and not result.unexpected_keys
    random_head(512, seed=98).load_state_dict(loaded["net_vp"], strict=True)
    # In memory, without a file in between, the trees go back bit-identical as well.
    out = tmp_path / "direct.pth"
    assert convert.save_torch_checkpoint(out, conversion.params, conversion.state) == "resnet18"
    _assert_bit_identical(torch.load(out, weights_only=True)["net_vp"], head.state_dict())


def test_encoder_only_weights_become_a_plain_torchvision_state_dict(files, nets, tmp_path):
    params, state = convert.load_torch_checkpoint(files["moco-v2"])
    out = tmp_path / "encoder.pth"
    convert.save_torch_checkpoint(out, params, state)
    loaded = torch.load(out, weights_only=True)
    _assert_bit_identical(loaded, without_fc(nets[0].state_dict()))
    result = random_resnet("resnet18", seed=97).load_state_dict(loaded, strict=False)
    assert sorted(result.missing_keys) == ["fc.bias", "fc.weight"] and not result.unexpected_keys


def test_saving_a_broken_tree_names_the_problem(files, tmp_path):
    params, state = convert.load_torch_checkpoint(files["posecontrast"])
    del state["head"]["compress"]["4"]["running_mean"]
    with pytest.raises(convert.KeyMismatchError, match=r"head\.compress\.4\.running_mean"):
        convert.save_torch_checkpoint(tmp_path / "broken.pth", params, state)
    assert not (tmp_path / "broken.pth").exists()


# ---------------------------------------------------------------- verification and the command line


def test_verify_is_small_for_a_good_conversion_and_catches_a_bad_one(files, nets):
    conversion = convert.read_torch_checkpoint(files["posecontrast"])
    images = torch.randn(2, 3, 32, 32)
    with torch.no_grad():  # the verifier's functional torch model is itself checked against reference/torch_models.py
        assert (
            max_rel(torch_functional.resnet_features(conversion.torch["encoder"], images), nets[0].features(images))
            < 1e-6
        )
    good = compare(conversion.params, conversion.state, conversion.torch, batch=3, size=64)
    assert sorted(good) == ["features", "head"] and max(good.values()) < RTOL
    conversion.state["encoder"]["layer3"]["0"]["bn2"]["running_var"] *= 1.5
    conversion.params["head"]["fc_reg_azi"]["weight"] = conversion.params["head"]["fc_reg_azi"]["weight"] * 1.01
    bad = compare(conversion.params, conversion.state, conversion.torch, batch=3, size=64)
    assert bad["features"] > 1e-3 and bad["head"] > 1e-3


def test_command_line_converts_and_reports(files, tmp_path):
    out = tmp_path / "cli.safetensors"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    command = [sys.executable, "-m", "convert", str(files["moco-v2"]), str(out)]
    run = subprocess.run(command, cwd=root, capture_output=True, text=True, timeout=300)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log
    for expected in ("format: moco-v2", "architecture: resnet18", "tensors: 120", "parameters: 11,176,512", "in "):
        assert expected in log, log
    assert "encoder_k.* (124)" in log and "queue_ptr (1)" in log
    params, _ = pc_model.load(out)
    assert pc_model.read_metadata(out)["arch"] == "resnet18" and sorted(params) == ["encoder"]


def test_command_line_verify(files, tmp_path, capsys):
    weights, verify = tmp_path / "v.safetensors", ["--verify", "--verify-batch", "3", "--verify-size", "64"]
    assert main([str(files["posecontrast"]), str(weights), *verify]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("verify") and "features" in line and "head" in line
    assert line.endswith("-> ok (tolerance 0.0001)")
    assert main([str(weights), str(tmp_path / "v.pth"), *verify]) == 0  # the reverse direction verifies too
    assert "-> ok" in capsys.readouterr().out


def test_command_line_refuses_a_mismatched_destination(files, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main([str(files["torchvision"]), str(tmp_path / "out.pth")])
    assert info.value.code == 2 and ".safetensors" in capsys.readouterr().err


def test_a_broken_or_foreign_safetensors_file_is_never_called_a_torch_file(tmp_path, capsys):
    from safetensors.numpy import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"a": np.zeros(3, np.float32)}, str(foreign))
    (tmp_path / "truncated.safetensors").write_bytes(foreign.read_bytes()[:20])
    (tmp_path / "garbage.safetensors").write_bytes(b"hello, this is not a weights file")
    for name in ("truncated", "garbage"):
        for dst in ("out.pth", "out.safetensors"):
            with pytest.raises(SystemExit) as info:
                main([str(tmp_path / f"{name}.safetensors"), str(tmp_path / dst)])
            err = capsys.readouterr().err
            assert info.value.code == 2 and f"{name}.safetensors: not a readable safetensors file" in err
            assert "torch" not in err and err.count("\n") == 1, err
    with pytest.raises(SystemExit):
        main([str(foreign), str(tmp_path / "out.safetensors")])
    err = capsys.readouterr().err
    assert "foreign.safetensors is a safetensors file, so DST must be a torch file name (.pth)" in err
    assert "pcjax weights" not in err
    assert main([str(foreign), str(tmp_path / "out.pth")]) == 2
    assert "foreign.safetensors: expected top-level keys 'params' and 'state'" in capsys.readouterr().err
    assert not list(tmp_path.glob("out.*"))


# ------------------------------------------------------------------------------------------ what goes wrong


def _one_line(err):
    return err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err


@pytest.mark.parametrize(
    ("tensors", "fragment"),
    [
        ({"params": np.zeros((), np.float32)}, "'params' is a tensor, expected a group of tensors"),  # TypeError
        (  # an AttributeError traceback
            {"params.encoder": np.zeros(3, np.float32), "params.encoder.conv1.weight": np.zeros(3, np.float32)},
            "'params.encoder' is a tensor, and also the group of the tensor 'params.encoder.conv1.weight'",
        ),
        ({"params..conv1.weight": np.zeros(3, np.float32)}, "tensor name 'params..conv1.weight' has an empty part"),
    ],
)
def test_crafted_safetensors_key_layouts_are_one_line(tmp_path, capsys, tensors, fragment):
    from safetensors.numpy import save_file

    path = tmp_path / "crafted.safetensors"
    save_file(tensors, str(path))
    assert main([str(path), str(tmp_path / "out.pth")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and f"{path}: {fragment}" in err, err


def test_a_torch_checkpoint_with_nan_weights_is_refused_by_the_same_check_as_weights_files(nets, tmp_path, capsys):
    sd = {k: v.clone() for k, v in nets[0].state_dict().items()}
    sd["layer2.0.conv1.weight"][0, 0, 0, 0] = float("nan")
    torch.save(sd, tmp_path / "nan.pth")
    assert main([str(tmp_path / "nan.pth"), str(tmp_path / "out.safetensors")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "params.encoder.layer2.0.conv1.weight holds non-finite values" in err, err
    assert not (tmp_path / "out.safetensors").exists()


def test_a_destination_that_is_the_source_is_refused(files, tmp_path, capsys):
    link = tmp_path / "same.safetensors"
    link.symlink_to(files["torchvision"])
    before = files["torchvision"].read_bytes()
    with pytest.raises(SystemExit) as info:
        main([str(files["torchvision"]), str(link)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and _one_line(err) and f"DST {link} is the input SRC {files['torchvision']}" in err
    assert files["torchvision"].read_bytes() == before and link.is_symlink()


def test_verify_where_onednn_is_required_but_cannot_be_built_is_one_line(files, tmp_path):
    env = {**os.environ, "PCJAX_ONEDNN": "1", "CXX": str(tmp_path / "no-compiler"), "XDG_CACHE_HOME": str(tmp_path)}
    out = tmp_path / "v.safetensors"
    command = [sys.executable, "-m", "convert", str(files["posecontrast"]), str(out), "--verify", "--verify-size", "32"]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and _one_line(run.stderr), run.stderr  # was a 70-line traceback
    assert "--verify: cannot run the compiler" in run.stderr and "PCJAX_ONEDNN=auto" in run.stderr
    assert out.exists()  # the conversion itself is done


def test_a_temporary_file_left_by_a_killed_convert_is_removed_by_the_next(files, tmp_path, capsys):
    dead = subprocess.Popen(["true"])
    dead.wait()
    out = tmp_path / "out.safetensors"
    stale = tmp_path / f".tmp-{dead.pid}-k1ll3d00out.safetensors"  # kill -9 mid-write (19-38 MB each)
    fresh = tmp_path / f".tmp-{dead.pid}-j4stn0w0out.safetensors"  # touched a moment ago: maybe another host's
    alive = tmp_path / ".tmp-1-w0rk1ng0out.safetensors"  # its writer (pid 1) still runs
    other = tmp_path / f".tmp-{dead.pid}-k1ll3d00other.safetensors"  # another target's
    for path in (stale, fresh, alive, other):
        path.write_bytes(b"half a file")
    for path in (stale, alive, other):
        os.utime(path, (time.time() - 3600, time.time() - 3600))
    assert main([str(files["torchvision"]), str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, fresh.name, alive.name, other.name])
