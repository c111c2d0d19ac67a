"""evaluate.py end to end on a tiny synthetic set: reports, detections, --images, and every bad input.

Each bad input gives exit code 1 and one line on stderr that names the file and the entry, before any long work.
"""

import json
import runpy
import shutil
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from pcjax import evaluation, limits, model, protocols
from pcjax.data import preprocess_crop, synthetic
from pcjax.data import table as tables
from tests.support.jaxprs import PRODUCTS, all_eqns

REPO = Path(__file__).resolve().parents[1]
evaluate = runpy.run_path(str(REPO / "evaluate.py"), run_name="evaluate_cli")
SIZE = 32


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "data"
    synthetic.build_dataset(root, images=12, seed=1, size=48)
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """ResNet-18 weights with batch-norm statistics far from the identity and peaked bin scores (so that folding's
    rounding never changes an argmax)."""
    params, state = model.init(jax.random.key(2), "resnet18")
    rng = np.random.default_rng(0)
    state = jax.tree.map(lambda x: np.abs(rng.normal(1.0, 0.3, np.shape(x))).astype(np.asarray(x).dtype), state)
    for name in ("azi", "ele", "inp"):
        layer = params["head"][f"fc_cls_{name}"]
        layer["weight"] = layer["weight"] * 50.0
    path = tmp_path_factory.mktemp("weights") / "w.safetensors"
    model.save(path, params, state, metadata={"image_size": str(SIZE)})
    return path


def run(capsys, *args):
    code = evaluate["main"]([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def run_eval(capsys, weights, root, out, *extra, dataset="synthetic"):
    args = ["--weights", weights, "--dataset", dataset, "--data-root", root, "--out", out, "--workers", 1]
    return run(capsys, *args, "--bs", 8, "--split", "all", *extra)


def read_csv(path):
    table = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    return np.atleast_1d(table)


def crops_of(root, rows, boxes=None, size=SIZE):
    boxes = tables.boxes_of(rows) if boxes is None else boxes
    images = [cv2.cvtColor(cv2.imread(str(Path(root) / p)), cv2.COLOR_BGR2RGB) for p in rows["im_path"]]
    return np.stack([preprocess_crop(image, box, size=size) for image, box in zip(images, boxes, strict=True)])


def one_line_error(code, err, *fragments):
    assert code == 1
    lines = [line for line in err.strip().splitlines() if not line.startswith("evaluating: ")]  # progress lines
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


# ----------------------------------------------------------------------------------------------- the reports


def test_reports_and_predictions_agree_with_model_predict(capsys, dataset, weights, tmp_path):
    out = tmp_path / "out"
    code, printed, _ = run_eval(capsys, weights, dataset, out, "--thresholds", 10, 15)
    assert code == 0
    for name in ("report.md", "eval.json", "predictions.csv", "eval.png", "azimuth_errors.png", "error_vs_azimuth.png"):
        assert (out / name).stat().st_size > 0, name
    result = json.loads((out / "eval.json").read_text())
    rows = tables.select(tables.read_table(dataset / "annotations.csv"), split="all")
    assert result["summary"]["global"]["n"] == tables.num_rows(rows)
    assert {"acc10", "acc15", "acc30", "mederr"} <= set(result["summary"]["global"])
    assert result["images_per_s"] > 0 and result["image_size"] == SIZE
    assert set(result["class_groups"]) == {"seen", "unseen"}
    markdown = (out / "report.md").read_text()
    assert "## Acc30" in markdown and "## MedErr" in markdown and "## Acc10" in markdown
    assert "| **this run (GT boxes)** |" in markdown and "## Acc30" in printed  # the same tables on the terminal

    predicted = read_csv(out / "predictions.csv")
    want = np.asarray(model.predict(*model.load(weights), crops_of(dataset, rows)))  # unfolded, GT-box crops
    got = np.stack([predicted["pred_azimuth"], predicted["pred_elevation"], predicted["pred_inplane"]], 1)
    np.testing.assert_allclose(got, want, atol=1e-3)
    assert np.all((predicted["conf_azimuth"] > 0) & (predicted["conf_azimuth"] <= 1))
    np.testing.assert_allclose(predicted["error_deg"], evaluation_errors(want, rows), atol=1e-2)


def test_bf16_evaluation_runs_the_network_in_bf16_and_agrees_with_float32(capsys, dataset, weights, tmp_path):
    """--precision bf16: every convolution and linear layer of the (folded) network sees bfloat16 operands, the
    bins are decoded in float32, and the angles stay close to the float32 ones: bf16 moves the logits by about 1 %,
    so an angle moves by a fraction of a degree unless an argmax flips (measured: the 12 objects here moved by at most
    0.002°)."""
    out = tmp_path / "out"
    assert run_eval(capsys, weights, dataset, out, "--precision", "bf16")[0] == 0
    assert json.loads((out / "eval.json").read_text())["precision"] == "bf16"
    predicted = read_csv(out / "predictions.csv")
    got = np.stack([predicted["pred_azimuth"], predicted["pred_elevation"], predicted["pred_inplane"]], 1)
    rows = tables.select(tables.read_table(dataset / "annotations.csv"), split="all")
    crops = crops_of(dataset, rows)
    want = np.asarray(model.predict(*model.load(weights), crops))
    moved = np.abs((got - want + 180.0) % 360.0 - 180.0)
    assert np.mean(np.all(moved <= 2.0, axis=1)) >= 0.9, moved

    params, state = model.load(weights)
    params16 = model.cast_floats(params, jax.numpy.bfloat16)
    jaxpr = jax.make_jaxpr(lambda p, s, x: model.infer(p, s, x))(params16, state, crops)
    products = [e for e in all_eqns(jaxpr.jaxpr) if e.primitive.name in PRODUCTS]
    assert products and all(v.aval.dtype == jax.numpy.bfloat16 for e in products for v in e.invars)
    outputs, feats = model.infer(params16, state, crops)
    assert feats.dtype == np.float32 and all(v.dtype == np.float32 for v in outputs.values())


def evaluation_errors(pred, rows):
    from pcjax import metrics

    return metrics.rotation_errors(pred, tables.angles_of(rows))


def test_flip_aggregation_keeps_the_plain_prediction_where_the_original_wins(capsys, dataset, weights, tmp_path):
    assert run_eval(capsys, weights, dataset, tmp_path / "plain")[0] == 0
    assert run_eval(capsys, weights, dataset, tmp_path / "flip", "--flip-aggregation")[0] == 0
    plain, flip = read_csv(tmp_path / "plain" / "predictions.csv"), read_csv(tmp_path / "flip" / "predictions.csv")
    kept = ~flip["mirrored"].astype(bool)
    for name in ("pred_azimuth", "pred_elevation", "pred_inplane", "conf_azimuth"):
        np.testing.assert_allclose(flip[name][kept], plain[name][kept], atol=1e-3)
    assert np.all(flip["conf_azimuth"] >= plain["conf_azimuth"] - 1e-6)
    assert json.loads((tmp_path / "flip" / "eval.json").read_text())["flip_aggregation"] is True


def test_detections_crop_the_matched_box_and_an_unmatched_object_counts_180(capsys, dataset, weights, tmp_path):
    rows = tables.select(tables.read_table(dataset / "annotations.csv"), split="all")
    boxes = tables.boxes_of(rows)
    entries = [
        {"file_name": str(p), "bbox": [left + 1, upper, right - left - 1, lower - upper], "score": 0.9}
        for p, (left, upper, right, lower) in zip(
            rows["im_path"][1:], boxes[1:], strict=True
        )  # object 0 is not detected
    ]
    entries.append({"file_name": str(rows["im_path"][1]), "bbox": [0, 0, 2, 2], "score": 0.99})  # a worse box
    path = tmp_path / "detections.json"
    path.write_text(json.dumps(entries))
    out = tmp_path / "out"
    assert run_eval(capsys, weights, dataset, out, "--boxes", path)[0] == 0
    result = json.loads((out / "eval.json").read_text())
    count = tables.num_rows(rows)
    assert result["detection"]["unmatched"] == 1
    assert result["detection"]["acc_d50"] == pytest.approx((count - 1) / count)
    predicted = read_csv(out / "predictions.csv")
    assert predicted["error_deg"][0] == 180.0 and predicted["det_entry"][0] == -1
    assert predicted["det_entry"][1:].tolist() == list(range(count - 1))
    detected = boxes[1:] + np.array([1.0, 0.0, 0.0, 0.0])
    want = np.asarray(
        model.predict(
            *model.load(weights),
            crops_of(dataset, tables.rows_take(rows, np.arange(1, tables.num_rows(rows))), detected),
        )
    )
    got = np.stack([predicted["pred_azimuth"], predicted["pred_elevation"], predicted["pred_inplane"]], 1)[1:]
    np.testing.assert_allclose(got, want, atol=1e-3)
    assert "| Acc_D0.5 |" in (out / "report.md").read_text()
    assert out.name == "out" and protocols.default_out("runs/w.safetensors", "pix3d", "val", True, str(path)).endswith(
        "eval-pix3d-val-flip-detections"
    )


@pytest.mark.skipif(not __import__("importlib").util.find_spec("sklearn"), reason="scikit-learn not installed")
def test_tsne_plot(capsys, dataset, tmp_path):
    params, state = model.init(jax.random.key(4), "resnet18")  # reference init: features that differ
    model.save(tmp_path / "w.safetensors", params, state, metadata={"image_size": str(SIZE)})
    assert run_eval(capsys, tmp_path / "w.safetensors", dataset, tmp_path / "out", "--tsne")[0] == 0
    assert (tmp_path / "out" / "tsne.png").stat().st_size > 0


# --------------------------------------------------------------------------------------------------- --images


def test_images_give_the_angles_of_model_predict_on_the_same_crops(capsys, weights, tmp_path):
    rng = np.random.default_rng(5)
    paths = []
    for k, (height, width) in enumerate(((40, 64), (50, 50), (30, 70))):
        path = tmp_path / f"photo{k}.png"
        cv2.imwrite(str(path), rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        paths.append(path)
    out = tmp_path / "viewpoints"
    code, printed, _ = run(capsys, "--weights", weights, "--images", *paths, "--out", out)
    assert code == 0 and "photo1.png object 0: azimuth" in printed
    got = read_csv(out / "viewpoints.csv")
    images = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    crops = np.stack([preprocess_crop(image, (0, 0, image.shape[1], image.shape[0]), size=SIZE) for image in images])
    want = np.asarray(model.predict(*model.load(weights), crops))
    np.testing.assert_allclose(np.stack([got["azimuth"], got["elevation"], got["inplane"]], 1), want, atol=1e-3)
    for k in range(3):
        assert cv2.imread(str(out / f"photo{k}_viewpoint.png")).shape[:2] == images[k].shape[:2]
    assert len(json.loads((out / "viewpoints.json").read_text())["objects"]) == 3

    detections = [
        {"file_name": "photo0.png", "bbox": [2, 3, 30, 20], "score": 0.8},
        {"file_name": str(paths[0]), "bbox": [30, 10, 30, 25], "score": 0.7},
        {"file_name": "photo2", "bbox": [0, 0, 10, 10], "score": 0.1},  # below --min-score
    ]
    (tmp_path / "det.json").write_text(json.dumps(detections))
    args = ["--weights", weights, "--images", *paths, "--out", out, "--boxes", tmp_path / "det.json"]
    assert run(capsys, *args, "--min-score", 0.5)[0] == 0
    got = read_csv(out / "viewpoints.csv")
    assert got["image"].tolist() == [str(paths[0])] * 2  # photo1 has no detection, photo2's is below the score
    boxes = [(2, 3, 32, 23), (30, 10, 60, 35)]
    want = np.asarray(
        model.predict(*model.load(weights), np.stack([preprocess_crop(images[0], b, size=SIZE) for b in boxes]))
    )
    np.testing.assert_allclose(np.stack([got["azimuth"], got["elevation"], got["inplane"]], 1), want, atol=1e-3)


def test_bad_images_in_images_mode(capsys, weights, tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((20, 20, 3), np.uint8))
    missing = tmp_path / "missing.jpg"
    one_line_error(*run(capsys, "--weights", weights, "--images", good, missing)[::2], str(missing), "--skip-bad")
    code, printed, _ = run(
        capsys, "--weights", weights, "--images", good, missing, "--skip-bad", "--out", tmp_path / "o"
    )
    assert code == 0 and f"left out 1 bad images: {missing}" in printed
    assert json.loads((tmp_path / "o" / "viewpoints.json").read_text())["bad_images"] == [str(missing)]


# ------------------------------------------------------------------------------------------------ bad inputs


@pytest.fixture
def copy(dataset, tmp_path):
    """A private copy of the dataset, to break."""
    root = tmp_path / "data"
    shutil.copytree(dataset, root)
    return root


def first_rows(root):
    return tables.select(tables.read_table(root / "annotations.csv"), split="all")


def test_a_missing_image_is_named_and_skip_bad_leaves_it_out_and_says_so(capsys, copy, weights, tmp_path):
    rows = first_rows(copy)
    (copy / rows["im_path"][2]).unlink()
    code, _, err = run_eval(capsys, weights, copy, tmp_path / "out")
    one_line_error(
        code, err, str(rows["im_path"][2]), f"object {rows['object'][2]}", "missing or unreadable", "--skip-bad"
    )
    assert not (tmp_path / "out" / "eval.json").exists()
    assert run_eval(capsys, weights, copy, tmp_path / "out", "--skip-bad")[0] == 0
    result = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert result["left_out"]["bad_images"] == [str(copy / rows["im_path"][2])]
    assert result["summary"]["global"]["n"] == tables.num_rows(rows) - 1
    assert "1 objects in 1 bad images" in (tmp_path / "out" / "report.md").read_text()


def test_an_undecodable_image_is_named_and_skip_bad_leaves_it_out(capsys, copy, weights, tmp_path):
    rows = first_rows(copy)
    path = copy / rows["im_path"][3]
    header = path.read_bytes()[:600]  # the JPEG header (its size can be read), then garbage
    path.write_bytes(header[:2] + b"\xff\xc0\x00\x11\x08\x00\x30\x00\x30\x03" + bytes(64))
    code, _, err = run_eval(capsys, weights, copy, tmp_path / "out")
    one_line_error(code, err, str(path), "--skip-bad")
    assert run_eval(capsys, weights, copy, tmp_path / "out", "--skip-bad")[0] == 0
    result = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert result["left_out"]["bad_images"] == [str(path)] and result["left_out"]["bad_image_objects"] == 1
    assert result["summary"]["global"]["n"] == tables.num_rows(rows) - 1


def test_a_box_outside_its_image_is_named_and_can_be_dropped(capsys, copy, weights, tmp_path):
    table = tables.read_table(copy / "annotations.csv")
    table["right"][0] = 500.0
    tables.write_table(copy / "annotations.csv", table)
    code, _, err = run_eval(capsys, weights, copy, tmp_path / "out")
    one_line_error(
        code, err, "annotations.csv", str(table["im_path"][0]), "of width 48 and height 48", "--drop-outside-boxes"
    )
    assert run_eval(capsys, weights, copy, tmp_path / "out", "--drop-outside-boxes")[0] == 0
    result = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert result["left_out"]["outside_boxes"] == 1


def test_an_unknown_class_is_named(capsys, dataset, weights, tmp_path):
    code, _, err = run_eval(capsys, weights, dataset, tmp_path / "out", "--classes", "mug", "teapot")
    one_line_error(code, err, "annotations.csv", "unknown class 'teapot'")


@pytest.mark.parametrize(
    ("content", "fragments"),
    [
        ("[{", ["not valid JSON (line 1 column 3"]),
        ('[{"file_name": "images/000000.jpg", "score": 1}]', ["entry 0: missing key 'bbox'"]),
        ('[{"file_name": "images/000000.jpg", "bbox": [1, 1, -2, 4], "score": 1}]', ["entry 0", "zero width"]),
        ('[{"file_name": "images/000000.jpg", "bbox": [1, 1, 2, 4], "score": 1}, '
         '{"file_name": "elsewhere.jpg", "bbox": [1, 1, 2, 4], "score": 1}]', ["entry 1: image 'elsewhere.jpg'"]),
    ],
)  # fmt: skip
def test_malformed_detections_are_named_before_any_prediction(capsys, dataset, weights, tmp_path, content, fragments):
    path = tmp_path / "det.json"
    path.write_text(content)
    code, _, err = run_eval(capsys, weights, dataset, tmp_path / "out", "--boxes", path)
    one_line_error(code, err, str(path), *fragments)


def test_weights_of_another_architecture_are_named(capsys, dataset, weights, tmp_path):
    from safetensors.numpy import load_file, save_file

    flat = load_file(str(weights))
    save_file(flat, str(tmp_path / "claims50.safetensors"), metadata={"arch": "resnet50"})
    code, _, err = run_eval(capsys, tmp_path / "claims50.safetensors", dataset, tmp_path / "out")
    one_line_error(code, err, "claims50.safetensors", "resnet50", "resnet18")
    flat = {k: v for k, v in flat.items() if k != "params.encoder.layer1.0.conv1.weight"}
    save_file(flat, str(tmp_path / "partial.safetensors"))
    code, _, err = run_eval(capsys, tmp_path / "partial.safetensors", dataset, tmp_path / "out")
    one_line_error(code, err, "partial.safetensors")
    (tmp_path / "torch.pth").write_bytes(b"PK\x03\x04 not safetensors")
    one_line_error(*run_eval(capsys, tmp_path / "torch.pth", dataset, tmp_path / "out")[::2], "torch.pth")


@pytest.fixture
def never_predict(monkeypatch):
    """Fail the test if the long work starts."""

    def refuse(*args, **kwargs):
        raise AssertionError("the evaluation ran although an input or the output was bad")

    monkeypatch.setattr(evaluation, "evaluate_protocol", refuse)


def test_an_unwritable_out_fails_before_the_evaluation(capsys, dataset, weights, tmp_path, never_predict):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code, _, err = run_eval(capsys, weights, dataset, blocker / "out")
    one_line_error(code, err, str(blocker / "out"), "cannot write the outputs there")


@pytest.mark.parametrize(
    ("content", "fragment"),
    [("{", "unreadable paper figures"), ('{"pix3d": {"classes": "tool", "rows": {}}}', "pix3d.classes"),
     ('{"pix3d": {"classes": ["tool"], "rows": {"X": {"acc30": [0.1, 0.2]}}}}', "pix3d.rows.X.acc30: expected 1")],
)  # fmt: skip
def test_malformed_paper_tables_fail_before_the_evaluation(
    capsys, copy, weights, tmp_path, never_predict, content, fragment
):
    shutil.copy(copy / "annotations.csv", copy / "Pix3D.csv")  # the synthetic table under Pix3D's name
    path = tmp_path / "paper.json"
    path.write_text(content)
    code, _, err = run_eval(capsys, weights, copy, tmp_path / "out", "--paper-tables", path, dataset="pix3d")
    one_line_error(code, err, str(path), fragment)


@pytest.mark.parametrize("option", [["--bs", "0"], ["--bs", "-4"], ["--thresholds", "0"], ["--min-score", "nan"]])
def test_bad_numbers_are_refused_at_parse_time(option):
    with pytest.raises(SystemExit) as exit_info:
        evaluate["parse_args"](["--weights", "w", "--dataset", "synthetic", *option])
    assert exit_info.value.code == 2


def test_detections_that_miss_every_object_give_180_everywhere(capsys, dataset, weights, tmp_path):
    path = tmp_path / "far.json"
    path.write_text(json.dumps([{"file_name": "images/000000.jpg", "bbox": [46, 46, 1, 1], "score": 1.0}]))
    out = tmp_path / "out"
    assert run_eval(capsys, weights, dataset, out, "--boxes", path, "--classes", "mug")[0] == 0
    result = json.loads((out / "eval.json").read_text())
    assert result["summary"]["global"]["mederr"] == 180.0 and result["detection"]["acc_d50"] == 0.0


def test_mcap_option_runs_the_mcap_command(capsys, weights, tmp_path):
    not_mcap = tmp_path / "in.mcap"
    not_mcap.write_bytes(b"this is not a recording")
    args = ["--weights", str(weights), "--mcap", str(not_mcap), "--image-topic", "/cam", "--out", str(tmp_path / "o")]
    assert evaluate["main"](args) == 1
    assert "not an MCAP file" in capsys.readouterr().err and not (tmp_path / "o").exists()


# ------------------------------------------------------------------- loaded trees, numbers, boxes, output paths


def _checkpoint_folder(tmp_path, weights, change=None, config=None):
    """A training checkpoint folder (arrays.safetensors + meta.json) holding `weights`' tensors, change(flat)
    applied to the {dotted key: array} dict first."""
    from safetensors.numpy import save_file

    params, state = model.load(weights)
    flat = {k: np.asarray(v) for k, v in model.flatten({"params": params, "state": state}).items()}
    if change is not None:
        change(flat)
    folder = tmp_path / "run" / "checkpoints" / "step-000000005"
    folder.mkdir(parents=True, exist_ok=True)
    save_file(flat, str(folder / "arrays.safetensors"))
    meta = {"step": 5, "config": {"image_size": SIZE, **(config or {})}}
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


def _set(key, value):
    def change(flat):
        flat[key] = value

    return change


CHECKPOINT_FAULTS = [
    (_set("params.head.fc_cls_azi.weight", np.zeros((200, 24), np.int32)), "fc_cls_azi.weight is int32[200, 24]"),
    (lambda flat: flat.pop("params.head.fc_reg_ele.bias"), "missing ['params.head.fc_reg_ele.bias']"),
    (_set("params.head.fc_cls_ele.bias", np.zeros(5, np.float32)), "fc_cls_ele.bias is float32[5], expected"),
    (_set("state.head.compress.1.running_var", np.full(800, np.nan, np.float32)), "holds non-finite values"),
    (_set("params", np.zeros((), np.float32)), "'params' is a tensor, and also the group of the tensor"),
]


@pytest.mark.parametrize(("change", "fragment"), CHECKPOINT_FAULTS)
def test_a_checkpoint_folder_as_weights_gets_the_checks_of_a_weights_file(
    capsys, weights, dataset, tmp_path, change, fragment
):
    folder = _checkpoint_folder(tmp_path, weights, change)
    image = dataset / "images" / "000000.jpg"
    code, _, err = run(capsys, "--weights", folder, "--images", image, "--out", tmp_path / "out")
    one_line_error(code, err, f"{folder / 'arrays.safetensors'}: ", fragment)  # was silent, or a traceback
    assert not (tmp_path / "out" / "viewpoints.csv").exists()


def test_a_checkpoint_folder_that_is_sound_predicts_as_its_weights_file(capsys, weights, dataset, tmp_path):
    image = dataset / "images" / "000000.jpg"
    assert (
        run(capsys, "--weights", _checkpoint_folder(tmp_path, weights), "--images", image, "--out", tmp_path / "a")[0]
        == 0
    )
    assert run(capsys, "--weights", weights, "--images", image, "--out", tmp_path / "b")[0] == 0
    assert (tmp_path / "a" / "viewpoints.csv").read_text() == (tmp_path / "b" / "viewpoints.csv").read_text()


@pytest.mark.parametrize("size", ["-5", "8"])
def test_an_image_size_out_of_range_in_weights_metadata_is_refused(capsys, weights, dataset, tmp_path, size):
    path = tmp_path / "w.safetensors"
    model.save(path, *model.load(weights), metadata={"image_size": size})  # -5: a traceback; 8: used silently
    image = dataset / "images" / "000000.jpg"
    code, _, err = run(capsys, "--weights", path, "--images", image, "--out", tmp_path / "out")
    one_line_error(code, err, f"{path}: metadata 'image_size' must be >= 32, got {size}")
    folder = _checkpoint_folder(tmp_path, weights, config={"image_size": int(size)})
    code, _, err = run(capsys, "--weights", folder, "--images", image, "--out", tmp_path / "out")
    one_line_error(code, err, f"{folder / 'meta.json'}: config 'image_size' must be >= 32, got {size}")


def test_crafted_key_layouts_are_one_line_errors(capsys, dataset, tmp_path):
    from safetensors.numpy import save_file

    image = dataset / "images" / "000000.jpg"
    layouts = {
        "params": ({"params": np.zeros((), np.float32)}, "'params' is a tensor, expected a group of tensors"),
        "both": (
            {"params.encoder": np.zeros(3, np.float32), "params.encoder.conv1.weight": np.zeros(3, np.float32)},
            "'params.encoder' is a tensor, and also the group of the tensor 'params.encoder.conv1.weight'",
        ),
        "part": ({"params.head": np.zeros(3, np.float32)}, "params.head is a tensor, expected a group of tensors"),
    }
    for name, (tensors, fragment) in layouts.items():
        path = tmp_path / f"{name}.safetensors"
        save_file(tensors, str(path))
        code, _, err = run(capsys, "--weights", path, "--images", image, "--out", tmp_path / "out")
        one_line_error(code, err, f"{path}: {fragment}")


def test_a_huge_box_is_refused_and_a_box_over_the_edge_is_clipped(capsys, weights, dataset, tmp_path):
    image_path = dataset / "images" / "000000.jpg"  # 48 x 48
    detections = tmp_path / "dets.json"
    detections.write_text(json.dumps([{"file_name": "000000.jpg", "bbox": [0, 0, 1e9, 1e9], "score": 1.0}]))
    args = ["--weights", weights, "--images", image_path, "--boxes", detections, "--out", tmp_path / "out"]
    code, _, err = run(capsys, *args)  # was an attempt to allocate 2.6 EiB
    one_line_error(code, err, "is more than 4 times the area of the 48x48 image")

    detections.write_text(json.dumps([{"file_name": "000000.jpg", "bbox": [-20, 10, 80, 30], "score": 1.0}]))
    assert run(capsys, *args)[0] == 0
    got = read_csv(tmp_path / "out" / "viewpoints.csv")
    assert [float(got[k][0]) for k in ("left", "upper", "right", "lower")] == [0.0, 10.0, 48.0, 40.0]
    image = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2RGB)
    want = np.asarray(model.predict(*model.load(weights), preprocess_crop(image, (0, 10, 48, 40), size=SIZE)[None]))
    np.testing.assert_allclose([float(got["azimuth"][0]), float(got["elevation"][0])], want[0, :2], atol=1e-3)


def test_a_huge_detection_on_a_dataset_is_refused_before_predicting(capsys, weights, dataset, tmp_path):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([{"file_name": "images/000000.jpg", "bbox": [0, 0, 40000, 40000], "score": 1.0}]))
    code, _, err = run_eval(capsys, weights, dataset, tmp_path / "out", "--boxes", path)
    one_line_error(code, err, f"{path}: entry 0 (image 'images/000000.jpg'): box", "times the area of the 48x48")


def test_a_validation_label_finite_only_in_float64_names_the_row(capsys, weights, dataset, tmp_path):
    table = tables.read_table(dataset / "annotations.csv")
    table["azimuth"][3] = 1e39
    path = tmp_path / "huge.csv"
    tables.write_table(path, table)
    code, _, err = run(capsys, "--weights", weights, "--dataset", path, "--data-root", dataset, "--out", tmp_path / "o")
    one_line_error(code, err, f"{path}: row 4 (line 5): column 'azimuth' is out of range")  # was after predicting


def test_an_output_that_is_an_input_is_refused_before_any_work(capsys, weights, dataset, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    photo = out / "photo_viewpoint.png"  # the drawing of photo.png would replace it
    shutil.copy(dataset / "images" / "000000.jpg", photo)
    shutil.copy(dataset / "images" / "000001.jpg", tmp_path / "photo.png")
    before = photo.read_bytes()
    args = ["--weights", weights, "--images", tmp_path / "photo.png", photo, "--out", out]
    code, _, err = run(capsys, *args)
    one_line_error(code, err, f"{photo} is the input --images {photo}")
    assert photo.read_bytes() == before and not (out / "viewpoints.csv").exists()

    link = tmp_path / "dets.json"
    link.symlink_to(out / "eval.json")  # resolved: the report would overwrite the detections
    (out / "eval.json").write_text("[]")
    code, _, err = run_eval(capsys, weights, dataset, out, "--boxes", link)
    one_line_error(code, err, f"{out / 'eval.json'} is the input --boxes {link}")
    assert (out / "eval.json").read_text() == "[]"


def test_ctrl_c_during_evaluate_is_one_line_and_exit_130(capsys, weights, dataset, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(protocols, "predict_images", interrupted)
    try:
        code, _, err = run(capsys, "--weights", weights, "--images", dataset / "images" / "000000.jpg")
    except KeyboardInterrupt:
        pytest.fail("KeyboardInterrupt escaped evaluate.py's main (a traceback for the user)")
    assert code == 130 and err == "error: SIGINT (Ctrl-C): stopped\n"  # was a 19-line traceback


def test_duplicated_rows_are_warned_with_a_count(capsys, weights, dataset, tmp_path):
    table = tables.read_table(dataset / "annotations.csv")
    path = tmp_path / "twice.csv"
    tables.write_table(path, tables.concat([table, table]))
    code, printed, err = run_eval(capsys, weights, dataset, tmp_path / "out", "--classes", "nothing", dataset=path)
    assert f"warning: {path}: {tables.num_rows(table)} rows repeat an earlier row exactly" in printed
    one_line_error(code, err, "unknown class 'nothing'")


def test_the_crop_size_is_resolved_once_when_the_weights_load(tmp_path):
    params, state = model.init(jax.random.PRNGKey(1), "resnet18")
    plain, sized = tmp_path / "plain.safetensors", tmp_path / "sized.safetensors"
    model.save(plain, params, state)
    model.save(sized, params, state, metadata={"image_size": "48"})
    assert evaluation.load_weights(str(plain))[2]["image_size"] == limits.DEFAULT_IMAGE_SIZE == 224
    assert evaluation.load_weights(str(plain))[2]["image_size_stored"] is None
    assert evaluation.load_weights(str(sized))[2]["image_size"] == 48
    assert evaluation.load_weights(str(sized), 64)[2]["image_size"] == 64  # the option wins
