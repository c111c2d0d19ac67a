"""pcjax.training.random_model: the random initial model is kept between starts, read back as the same bits, named by
everything that decides its values, and computed again when its file is damaged or the cache is off."""

import os

import jax
import numpy as np
import pytest

from pcjax import model, step_export, training

ARCH = "resnet18"


def assert_same_bits(got, want):
    """got, want: (params, state); the same entries, dtypes and bits."""
    flat_got, flat_want = (model.flatten(dict(zip(("params", "state"), tree, strict=True))) for tree in (got, want))
    assert flat_got.keys() == flat_want.keys()
    for name, value in flat_want.items():
        assert np.asarray(flat_got[name]).dtype == np.asarray(value).dtype, name
        np.testing.assert_array_equal(np.asarray(flat_got[name]), np.asarray(value), err_msg=name)


def test_a_later_start_reads_the_kept_model_bit_for_bit(tmp_path):
    key = jax.random.key(3)
    want = jax.jit(model.init, static_argnums=1)(key, ARCH)
    assert_same_bits(training.random_model(ARCH, key, str(tmp_path)), want)
    (name,) = os.listdir(tmp_path)
    assert name.startswith(f"init-{ARCH}-") and name.endswith(".safetensors")
    assert_same_bits(model.load(tmp_path / name), want)
    assert_same_bits(training.random_model(ARCH, key, str(tmp_path)), want)

    planted = jax.jit(model.init, static_argnums=1)(jax.random.key(4), ARCH)
    model.save(tmp_path / name, *planted)  # what a later start returns is what the file holds
    assert_same_bits(training.random_model(ARCH, key, str(tmp_path)), planted)


def test_another_key_or_arch_is_another_file(tmp_path):
    for key, arch in ((jax.random.key(3), ARCH), (jax.random.key(4), ARCH), (jax.random.key(3), "resnet34")):
        params, _ = training.random_model(arch, key, str(tmp_path))
        assert model.encoder_arch(params["encoder"]) == arch
    assert len(os.listdir(tmp_path)) == 3
    other = training.random_model(ARCH, jax.random.key(4), str(tmp_path))
    same = training.random_model(ARCH, jax.random.key(3), str(tmp_path))
    weights = [np.asarray(params["head"]["fc_cls_azi"]["weight"]) for params, _ in (other, same)]
    assert not np.array_equal(*weights)


def test_the_folder_keeps_the_most_recently_used_files(tmp_path, monkeypatch):
    monkeypatch.setattr(training, "INIT_FILES_KEPT", 2)
    folder = str(tmp_path)

    def files():
        return set(os.listdir(folder))

    training.random_model(ARCH, jax.random.key(7), folder)
    (seven,) = files()
    os.utime(tmp_path / seven, (1e9, 1e9))  # long unused
    training.random_model(ARCH, jax.random.key(8), folder)
    (eight,) = files() - {seven}
    os.utime(tmp_path / eight, (1e9 - 1, 1e9 - 1))  # unused for longer still ...
    training.random_model(ARCH, jax.random.key(8), folder)  # ... but read now
    training.random_model(ARCH, jax.random.key(9), folder)
    assert len(files()) == 2 and seven not in files() and eight in files()


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_damaged_file_is_computed_and_written_again(tmp_path, damage):
    key = jax.random.key(5)
    want = training.random_model(ARCH, key, str(tmp_path))
    (name,) = os.listdir(tmp_path)
    path = tmp_path / name
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[: size // 2] if damage == "truncated" else os.urandom(1000))
    assert_same_bits(training.random_model(ARCH, key, str(tmp_path)), want)
    assert path.stat().st_size == size
    assert_same_bits(model.load(path), want)


def test_without_a_folder_it_is_computed_and_the_folder_follows_the_cache_setting(tmp_path):
    key = jax.random.key(6)
    assert_same_bits(training.random_model(ARCH, key, None), jax.jit(model.init, static_argnums=1)(key, ARCH))
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    assert step_export.cache_folder(env, name="init") == os.path.join(str(tmp_path), "pcjax", "init")
    assert step_export.cache_folder({**env, "PCJAX_COMPILATION_CACHE": "0"}, name="init") is None
