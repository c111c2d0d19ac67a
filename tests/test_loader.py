"""Loader: determinism across workers, resume, sharding, labels, bad images, evaluation batches."""

import os
import threading
import time

import cv2
import numpy as np
import pytest

from pcjax import limits, pose
from pcjax.data import augment, loader
from pcjax.data import table as tables

SIZE = 32
NUM_ROWS = 14


def make_dataset(root, num_rows=NUM_ROWS, seed=0):
    """Random JPEGs of random sizes under root/images and their table (written and read back)."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    columns = {name: [] for name in tables.COLUMNS}
    for row in range(num_rows):
        height, width = (int(v) for v in rng.integers(40, 90, size=2))
        image = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
        name = f"im{row:03d}"
        cv2.imwrite(os.path.join(root, "images", name + ".jpg"), image)
        left, upper = int(rng.integers(0, width // 3)), int(rng.integers(0, height // 3))
        right, lower = int(rng.integers(left + 10, width + 1)), int(rng.integers(upper + 10, height + 1))
        values = tables.table_row(
            source="test",
            set="train",
            cls_name=["car", "chair"][row % 2],
            im_name=name,
            object=1,
            cad_index=1,
            azimuth=float(rng.uniform(0, 360)),
            elevation=float(rng.uniform(-80, 80)),
            inplane_rotation=float(rng.uniform(-180, 180)),
            left=left,
            upper=upper,
            right=right,
            lower=lower,
            distance=5.0,
            im_path=f"images/{name}.jpg",
        )
        for key, value in values.items():
            columns[key].append(value)
    path = os.path.join(root, "annotations.csv")
    tables.write_table(path, {name: np.array(values) for name, values in columns.items()})
    return tables.read_table(path, root=root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("loader_data"))
    return make_dataset(root), root


def collect(batches):
    return [dict(batch) for batch in batches]


def assert_batches_equal(got, expected):
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def train(dataset, **kwargs):
    table, root = dataset
    options = {"bs": 4, "seed": 7, "epoch": 1, "image_size": SIZE, "workers": 2}
    options.update(kwargs)
    return loader.train_batches(table, root, **options)


def test_steps_per_epoch_drops_last_incomplete_batch():
    assert loader.steps_per_epoch(14, 4) == 3
    assert loader.steps_per_epoch(16, 4) == 4
    assert loader.steps_per_epoch(3, 4) == 0


def test_batch_layout(dataset):
    batches = collect(train(dataset))
    assert len(batches) == loader.steps_per_epoch(NUM_ROWS, 4)
    for batch in batches:
        for name in ("original", "flipped", "rotated", "positive"):
            assert batch[name].shape == (4, SIZE, SIZE, 3) and batch[name].dtype == np.float32
            assert np.isfinite(batch[name]).all()
        for name in ("angles_original", "angles_flipped", "angles_rotated"):
            assert batch[name].shape == (4, 3) and batch[name].dtype == np.float32
        assert batch["index"].dtype == np.int64
    rows = np.concatenate([batch["index"] for batch in batches])
    assert len(set(rows.tolist())) == len(rows)  # a permutation: no row twice in an epoch
    np.testing.assert_array_equal(rows, loader.epoch_permutation(NUM_ROWS, 7, 1)[: len(rows)])


def test_views_are_distinct_augmentations(dataset):
    batch = next(iter(train(dataset)))
    for a, b in [("original", "positive"), ("original", "flipped"), ("original", "rotated")]:
        assert not np.allclose(batch[a], batch[b])


def test_options_drop_views(dataset):
    batch = next(iter(train(dataset, flip=False, rot=0.0)))
    assert set(batch) == {"original", "positive", "angles_original", "index"}


def test_deterministic_whatever_the_number_of_workers(dataset):
    reference = collect(train(dataset, workers=0))
    for workers in (1, 3):
        assert_batches_equal(collect(train(dataset, workers=workers, prefetch=2)), reference)


def test_seed_and_epoch_change_the_batches(dataset):
    base = next(iter(train(dataset)))
    for other in (next(iter(train(dataset, seed=8))), next(iter(train(dataset, epoch=2)))):
        assert not np.array_equal(base["index"], other["index"]) or not np.allclose(base["original"], other["original"])


def test_resume_equals_tail_of_epoch_and_skips_decoding(dataset, monkeypatch):
    full = collect(train(dataset))
    calls = []
    original_load = loader.load_image
    monkeypatch.setattr(loader, "load_image", lambda path: calls.append(path) or original_load(path))
    tail = collect(train(dataset, start_step=2))
    assert_batches_equal(tail, full[2:])
    assert len(calls) == len(tail) * 4  # only the remaining steps' images were read


def test_two_process_shards_make_the_one_process_batch(dataset):
    whole = collect(train(dataset, bs=4))
    shards = [collect(train(dataset, bs=4, process_index=p, process_count=2)) for p in (0, 1)]
    for step, batch in enumerate(whole):
        parts = [shards[0][step], shards[1][step]]
        assert parts[0]["original"].shape[0] == 2
        for key in batch:
            np.testing.assert_array_equal(np.concatenate([part[key] for part in parts]), batch[key], err_msg=key)


def test_shard_arguments_are_checked(dataset):
    with pytest.raises(ValueError, match="--bs 3 must split evenly over 2 processes"):
        train(dataset, bs=3, process_count=2)
    with pytest.raises(ValueError, match="process_index"):
        train(dataset, process_index=2, process_count=2)
    with pytest.raises(ValueError, match="start_step"):
        train(dataset, start_step=4)
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(dataset, bs=16)


def test_labels_follow_the_pose_rules(dataset):
    table, _ = dataset
    angles = tables.angles_of(table)
    for batch in collect(train(dataset)):
        original = batch["angles_original"]
        np.testing.assert_allclose(original, angles[batch["index"]].astype(np.float32))
        np.testing.assert_allclose(batch["angles_flipped"], pose.flip_angles(original.astype(np.float64)), atol=1e-4)
        plus = pose.rotate_angles(original.astype(np.float64), 15.0)
        minus = pose.rotate_angles(original.astype(np.float64), -15.0)
        rotated = batch["angles_rotated"]
        is_plus = np.all(np.abs(rotated - plus) < 1e-4, axis=1)
        is_minus = np.all(np.abs(rotated - minus) < 1e-4, axis=1)
        assert np.all(is_plus | is_minus)


def test_rotation_sign_is_drawn_both_ways(dataset):
    rng_signs = set()
    for seed in range(8):
        batch = next(iter(train(dataset, seed=seed, workers=0)))
        delta = (batch["angles_rotated"][:, 2] - batch["angles_original"][:, 2] + 180.0) % 360.0 - 180.0
        rng_signs.update(np.round(delta).astype(int).tolist())
    assert rng_signs == {-15, 15}


def test_flipped_view_mirrors_the_original_crop(dataset, monkeypatch):
    """Without appearance jitter, the flipped view is the mirror of the original (up to one padding column)."""
    monkeypatch.setattr(augment, "appearance_jitter", lambda image, rng, out=None: augment.normalize(image, out=out))
    batch = next(iter(train(dataset)))
    for original, flipped in zip(batch["original"], batch["flipped"], strict=True):
        mirrored = flipped[:, ::-1]
        errors = [np.abs(np.roll(mirrored, shift, axis=1) - original)[:, 1:-1].max() for shift in (-1, 0, 1)]
        assert min(errors) < 1e-5


def test_blur_only_for_large_boxes_and_only_the_query(monkeypatch):
    calls = []
    monkeypatch.setattr(augment, "gaussian_blur", lambda image, rng: calls.append(image.shape) or image)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(300, 320, 3), dtype=np.uint8)
    angles = np.array([10.0, 5.0, 3.0])
    loader.train_views(image, (10, 10, 230, 290), angles, rng, image_size=SIZE)  # 220 wide: no blur
    assert calls == []
    loader.train_views(image, (10, 10, 240, 290), angles, rng, image_size=SIZE)  # 230 x 280: blur
    assert calls == [(300, 320, 3)]  # once, on the whole image before cropping


def test_bad_image_error_names_the_path(tmp_path):
    table = make_dataset(str(tmp_path), num_rows=8)
    missing = os.path.join(str(tmp_path), table["im_path"][3])
    os.remove(missing)
    with pytest.raises(loader.BadImageError, match="im003.jpg") as info:
        collect(loader.train_batches(table, str(tmp_path), bs=8, seed=0, epoch=0, image_size=SIZE))
    assert info.value.path == missing
    corrupt = os.path.join(str(tmp_path), table["im_path"][5])
    with open(corrupt, "wb") as handle:
        handle.write(b"not a jpeg at all")
    with pytest.raises(loader.BadImageError, match="cannot decode image: .*im005.jpg"):
        loader.load_image(corrupt)
    with pytest.raises(loader.BadImageError, match="im003.jpg"):  # evaluation never skips
        collect(loader.eval_batches(table, str(tmp_path), batch_size=4, image_size=SIZE, workers=1))


def test_skip_bad_replaces_deterministically_and_counts(tmp_path):
    table = make_dataset(str(tmp_path), num_rows=12)
    bad_rows = [2, 3, 9]
    for row in bad_rows[:2]:
        os.remove(os.path.join(str(tmp_path), table["im_path"][row]))
    with open(os.path.join(str(tmp_path), table["im_path"][9]), "wb") as handle:
        handle.write(b"\xff\xd8 truncated")

    def run(workers):
        batches = loader.train_batches(
            table, str(tmp_path), bs=4, seed=3, epoch=0, image_size=SIZE, workers=workers, skip_bad=True
        )
        return collect(batches), batches.stats

    got, stats = run(workers=2)
    used = loader.epoch_permutation(12, 3, 0)[:12]
    assert stats["skipped"] == sum(row in bad_rows for row in used)
    assert stats["bad_paths"] == sorted(os.path.join(str(tmp_path), table["im_path"][row]) for row in bad_rows)
    indices = np.concatenate([batch["index"] for batch in got])
    assert not set(indices.tolist()) & set(bad_rows)
    # rows 2 and 3 are both bad: 2 is replaced by 4, the next readable row
    position = int(np.flatnonzero(used == 2)[0])
    assert indices[position] == 4
    again, again_stats = run(workers=0)
    assert_batches_equal(again, got)
    assert again_stats == stats


def test_prefetch_is_bounded(dataset, monkeypatch):
    calls = []
    original_load = loader.load_image
    monkeypatch.setattr(loader, "load_image", lambda path: calls.append(path) or original_load(path))
    batches = train(dataset, bs=2, workers=2, prefetch=1)
    next(batches)
    time.sleep(0.3)
    assert len(calls) <= 2 * 2  # the batch in hand and one prefetched
    batches.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("pcjax-loader")]


def test_eval_batches_keep_order_and_match_preprocess_crop(dataset):
    table, root = dataset
    batches = collect(loader.eval_batches(table, root, batch_size=4, image_size=SIZE, flip=True, workers=2))
    assert [len(batch["index"]) for batch in batches] == [4, 4, 4, 2]
    np.testing.assert_array_equal(np.concatenate([batch["index"] for batch in batches]), np.arange(NUM_ROWS))
    images = np.concatenate([batch["images"] for batch in batches])
    flipped = np.concatenate([batch["images_flipped"] for batch in batches])
    angles = np.concatenate([batch["angles"] for batch in batches])
    boxes = tables.boxes_of(table)
    np.testing.assert_allclose(angles, tables.angles_of(table).astype(np.float32))
    for row in range(NUM_ROWS):
        image = cv2.cvtColor(cv2.imread(os.path.join(root, table["im_path"][row])), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(images[row], augment.preprocess_crop(image, boxes[row], SIZE))
        crop = augment.crop(image, boxes[row])[:, ::-1]
        np.testing.assert_array_equal(flipped[row], augment.normalize(augment.resize_pad(crop, SIZE)))


def test_eval_batches_with_given_boxes(dataset):
    table, root = dataset
    boxes = tables.boxes_of(table) + np.array([-5.0, -5.0, 5.0, 5.0])  # partly outside some images: clipped
    batch = next(iter(loader.eval_batches(table, root, batch_size=3, image_size=SIZE, boxes=boxes, workers=0)))
    assert set(batch) == {"images", "angles", "index"}
    image = cv2.cvtColor(cv2.imread(os.path.join(root, table["im_path"][1])), cv2.COLOR_BGR2RGB)
    clipped = limits.clip_box(boxes[1], image.shape)
    assert (clipped != boxes[1]).any()  # the case at hand: a box over the image's edge
    np.testing.assert_array_equal(batch["images"][1], augment.preprocess_crop(image, clipped, SIZE))
    with pytest.raises(ValueError, match="boxes have shape"):
        loader.eval_batches(table, root, batch_size=3, boxes=boxes[:3])
