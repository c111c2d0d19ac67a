"""python -m pcjax.pretrain: refusals, the MoCo v2 views, the image sources, exact resume, and the outputs (the
official-layout checkpoint loaded as main_lincls.py loads it, the weights file, train.py --init on both)."""

import dataclasses

import cv2
import jax
import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from pcjax import config as train_configs
from pcjax import model, training
from pcjax.pretrain import augment, sources
from pcjax.pretrain.__main__ import main
from pcjax.pretrain.config import PretrainConfig
from pcjax.pretrain.run import TORCH_CHECKPOINT, WEIGHTS, pretrain
from pcjax.runlog import RunLog
from reference.torch_moco import MoCo, moco_sgd
from reference.torch_models import ResNet

SMALL = dict(arch="resnet18", image_size=32, queue=16, bs=8, epochs=2, workers=0, dim=16)


def write_images(folder, count=20):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(count):
        image = rng.integers(0, 256, size=(36 + i, 48, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"{i:02d}.png"), image)
    return folder


# --------------------------------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    "argv, message",
    [
        ([], "give the images"),
        (["--images", "x", "--bs", "8", "--queue", "12"], "multiple of --bs"),
        (["--images", "x", "--mcap", "y.mcap", "--image-topic", "/t"], "exclusive"),
        (["--mcap", "y.mcap"], "--mcap and --image-topic go together"),
        (["--images", "x", "--tau", "0"], "--tau must be > 0"),
        (["--images", "x", "--arch", "vgg"], "invalid choice"),
        (["--images", "x", "--resume", "--overwrite"], "exclusive"),
    ],
)
def test_bad_options_are_one_line_errors_with_status_2(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_used_out_is_refused_unless_resumed_or_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    assert main(["--images", str(tmp_path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "is not empty" in err and "--resume" in err


def test_a_missing_folder_is_a_one_line_error(tmp_path, capsys):
    assert main(["--images", str(tmp_path / "none"), "--out", str(tmp_path / "run"), "--bs", "8", "--queue", "16"]) == 1
    assert "not a folder" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------------ views


def test_resized_crop_boxes_fit_and_follow_scale_and_ratio():
    rng = np.random.default_rng(1)
    for _ in range(300):
        height, width = (int(v) for v in rng.integers(8, 300, size=2))
        top, left, h, w = augment.resized_crop_box(height, width, rng)
        assert 0 <= top and top + h <= height and 0 <= left and left + w <= width and h > 0 and w > 0
    # a square image never needs the fallback: every crop is within the scale range, rounding aside
    for _ in range(200):
        _, _, h, w = augment.resized_crop_box(200, 200, rng)
        assert 0.2 * 200 * 200 * 0.97 <= h * w <= 200 * 200 and 3 / 4 * 0.95 <= w / h <= 4 / 3 * 1.05


def test_hue_shift_of_zero_keeps_the_image_and_a_full_turn_too():
    image = np.random.default_rng(2).integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
    for factor in (0.0, 256 / 255):
        back = augment.adjust_hue(image, factor).astype(int)
        assert np.abs(back - image).max() <= 8  # OpenCV's 8-bit HSV round trip


def test_views_are_a_function_of_the_generator_and_normalised():
    image = np.random.default_rng(3).integers(0, 256, size=(40, 60, 3), dtype=np.uint8)
    a = augment.moco_view(image, np.random.default_rng(7), 32)
    b = augment.moco_view(image, np.random.default_rng(7), 32)
    c = augment.moco_view(image, np.random.default_rng(8), 32)
    assert a.shape == (32, 32, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1
    assert -2.2 < a.min() and a.max() < 2.7  # ImageNet-normalised


# ---------------------------------------------------------------------------------------------------- sources


def test_folder_source_and_batches_do_not_depend_on_workers(tmp_path):
    source = sources.folder_source(str(write_images(tmp_path / "images", 10)))
    assert source.count == 10 and source.image(3).shape == (39, 48, 3)
    got = [list(sources.batches(source, batch_size=4, seed=1, epoch=0, image_size=32, workers=w)) for w in (0, 2)]
    assert len(got[0]) == 2
    for one, two in zip(*got, strict=True):
        for name in ("query", "key", "index"):
            np.testing.assert_array_equal(one[name], two[name])
    tail = list(sources.batches(source, batch_size=4, seed=1, epoch=0, image_size=32, start_step=1, workers=0))
    np.testing.assert_array_equal(tail[0]["query"], got[0][1]["query"])


def test_mcap_source_reads_the_frames_of_one_topic(tmp_path):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer
    from mcap_protobuf.schema import register_schema

    rng = np.random.default_rng(4)
    path = tmp_path / "robot.mcap"
    images = [rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8) for _ in range(3)]
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel("/camera", "protobuf", register_schema(writer, CompressedImage))
        other = writer.register_channel("/other", "protobuf", register_schema(writer, CompressedImage))
        for k, image in enumerate(images):
            data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()
            message = CompressedImage(frame_id="camera", data=data, format="png").SerializeToString()
            writer.add_message(channel, log_time=10 + k, publish_time=10 + k, data=message)
            writer.add_message(other, log_time=10 + k, publish_time=10 + k, data=message)
        writer.finish()
    source = sources.mcap_source(str(path), "/camera")
    assert source.count == 3
    np.testing.assert_array_equal(source.image(2), images[2])
    with pytest.raises(ValueError, match="no usable image"):
        sources.mcap_source(str(path), "/nothing")


# ------------------------------------------------------------------------------------------- runs and outputs


def _run(config, resume=False):
    log = RunLog(config.run_folder, True)
    try:
        return pretrain(config, log, resume=resume)
    finally:
        log.close()


def _arrays(folder):
    return load_file(str(folder / "checkpoints" / "step-000000003" / "arrays.safetensors"))


@pytest.mark.slow
def test_resume_is_bit_identical_and_the_outputs_load_in_torch_and_train(tmp_path):
    """Three steps straight against one step then --resume to three (across an epoch end: 2 steps per epoch),
    in-process so that both share one compiled step. Then: the official-layout checkpoint loads with
    weights_only=True into a torchvision ResNet strictly apart from fc (main_lincls.py's loading), whole into the
    torch MoCo module and its SGD; convert/ reads it back as the weights file; train.py --init takes both."""
    images = str(write_images(tmp_path / "images", 20))
    straight = PretrainConfig(images=images, out=str(tmp_path / "straight"), steps=3, **SMALL)
    assert _run(straight) == 0
    first = dataclasses.replace(straight, out=str(tmp_path / "resumed"), steps=1)
    assert _run(first) == 0
    assert _run(dataclasses.replace(first, steps=3), resume=True) == 0
    want, got = _arrays(tmp_path / "straight"), _arrays(tmp_path / "resumed")
    assert sorted(want) == sorted(got)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    want_weights, got_weights = (load_file(str(tmp_path / name / WEIGHTS)) for name in ("straight", "resumed"))
    assert sorted(want_weights) == sorted(got_weights)
    for key in want_weights:
        np.testing.assert_array_equal(got_weights[key], want_weights[key], err_msg=key)

    path = tmp_path / "straight" / TORCH_CHECKPOINT
    saved = torch.load(path, weights_only=True)
    assert saved["epoch"] == 1 and saved["arch"] == "resnet18"
    state_dict = saved["state_dict"]
    assert list(state_dict)[:2] == ["module.queue", "module.queue_ptr"]
    assert state_dict["module.queue"].shape == (16, 16) and int(state_dict["module.queue_ptr"]) == (3 * 8) % 16
    query = "module.encoder_q."
    backbone = {k[len(query) :]: v for k, v in state_dict.items() if k.startswith(query) and ".fc." not in k}
    result = ResNet("resnet18").load_state_dict(backbone, strict=False)
    assert set(result.missing_keys) == {"fc.weight", "fc.bias"} and not result.unexpected_keys
    moco = MoCo("resnet18", dim=16, K=16)
    moco.load_state_dict({k[len("module.") :]: v for k, v in state_dict.items()}, strict=True)
    optimizer = moco_sgd(moco, 0.1)
    optimizer.load_state_dict(saved["optimizer"])
    assert optimizer.param_groups[0]["momentum"] == 0.9 and optimizer.param_groups[0]["weight_decay"] == 1e-4
    buffers = [optimizer.state[p]["momentum_buffer"] for p in moco.encoder_q.parameters()]
    assert len(buffers) == len(list(moco.encoder_q.parameters())) and all(b.abs().sum() > 0 for b in buffers)
    assert not any(p in optimizer.state for p in moco.encoder_k.parameters())

    # the query encoder of the official file = the weights file = the pcjax checkpoint
    weights = load_file(str(tmp_path / "straight" / WEIGHTS))
    conv = weights["params.encoder.layer1.0.conv1.weight"]
    np.testing.assert_array_equal(conv, want["params.encoder_q.layer1.0.conv1.weight"])
    np.testing.assert_array_equal(state_dict[query + "layer1.0.conv1.weight"].numpy(), conv.transpose(3, 2, 0, 1))

    log = RunLog(str(tmp_path / "finetune"), False)
    train = dataclasses.replace(train_configs.PAPER, dataset="synthetic", arch="resnet18")
    for init in (path, tmp_path / "straight" / WEIGHTS):
        params, state = training.initial_model(dataclasses.replace(train, init=str(init)), jax.random.key(0), log)
        got_conv = np.asarray(model.flatten(params)["encoder.layer1.0.conv1.weight"])
        np.testing.assert_array_equal(got_conv, conv, err_msg=str(init))
        np.testing.assert_array_equal(
            np.asarray(state["encoder"]["bn1"]["running_mean"]), want["state.encoder_q.bn1.running_mean"]
        )
