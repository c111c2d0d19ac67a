"""The CPU fast paths compute what the plain paths compute, and pcjax's process settings touch only what is unset.

Every fast path of pcjax.nn.conv2d ("onednn": oneDNN's kernels through XLA FFI, where the extension builds; "dot":
1x1 kernels as slice + matmul; "patches": shifted slices + matmul) is compared with lax.conv_general_dilated
("xla"), forward and both gradients, on random shapes and values; the ResNet forward and its parameter gradients
with the paths conv_impl picks on this backend (with oneDNN and without) are compared with the all-"xla" model.
Tolerances (float32): one layer, each element of the output and of both gradients within ROUNDING_TOL of the sum
of the absolute products behind it (sums reordered, nothing else differs; a wrong index, stride or padding is off by
the order of those products); whole networks against the same network in float64, within FWD_TOL / GRAD_TOL of
each output's largest magnitude, or ACCURACY_FACTOR times the plain float32 network's error.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pcjax import model, nn, onednn, platform, resnet
from tests.support.cli_runs import REPO
from tests.support.conv_checks import assert_close, needs_onednn
from tests.support.examples import examples

FWD_TOL, GRAD_TOL = 1e-5, 2e-5
ROUNDING_TOL = 1e-5  # of the sum of absolute products behind an element (one layer; _check_impl)
# oneDNN's float32 kernels sum in their own blocked order: over a ResNet-50's outputs and gradients (64 px, below)
# their error against float64 measured median 1.6e-6, 90th percentile 1.1e-5, worst 2.0e-5 of each output's largest
# magnitude, against 1.0e-6 / 7.9e-6 / 1.1e-5 for XLA's own kernels: rounding, up to about twice XLA's. A wrong
# padding, stride or layout gives errors of order 1 (the per-layer tests above).
ACCURACY_FACTOR = {"xla-kernels": 2.0, "onednn": 3.0, "onednn-avx2": 3.0}


def conv_and_grads(impl, x, w, stride, padding, cotangent):
    def f(x, w):
        return nn.conv2d(x, w, stride=stride, padding=padding, impl=impl)

    y, vjp = jax.vjp(f, x, w)
    return (y, *vjp(cotangent))


@st.composite
def conv_cases(draw, kernels):
    k = draw(st.sampled_from(kernels))
    stride = draw(st.sampled_from((1, 2)))
    padding = draw(st.integers(0, k // 2 + 1))
    h = draw(st.integers(max(1, k - 2 * padding), 17))
    w = draw(st.integers(max(1, k - 2 * padding), 17))
    n, cin, cout = draw(st.integers(1, 3)), draw(st.integers(1, 9)), draw(st.integers(1, 9))
    return n, h, w, cin, cout, k, stride, padding, draw(st.integers(0, 2**32 - 1))


def _check_impl(impl, case):
    """impl's output and both gradients against the plain path's, element by element, within ROUNDING_TOL of the
    sum of the absolute products behind each element (the same convolution of |x|, |w|, |cotangent|): the float32
    rounding bound of a reordered sum, which a value that cancels to near 0 needs (a 1x1 kernel's gradient summed
    over 160 pixels to 0.016 from terms of order 1 differed by 1.6e-6: 1e-4 of itself, 2e-8 of its terms)."""
    n, h, w, cin, cout, k, stride, padding, seed = case
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(n, h, w, cin)).astype(np.float32))
    weight = jnp.asarray(rng.normal(size=(k, k, cin, cout)).astype(np.float32))
    ho, wo = nn.conv_output_hw((h, w), (k, k), stride=stride, padding=padding)
    cotangent = jnp.asarray(rng.normal(size=(n, ho, wo, cout)).astype(np.float32))
    want = conv_and_grads("xla", x, weight, stride, padding, cotangent)
    got = conv_and_grads(impl, x, weight, stride, padding, cotangent)
    bounds = conv_and_grads("xla", jnp.abs(x), jnp.abs(weight), stride, padding, jnp.abs(cotangent))
    assert got[0].shape == want[0].shape == (n, ho, wo, cout)
    for name, g, wnt, bound in zip(("output", "d/dx", "d/dweight"), got, want, bounds, strict=True):
        error = np.abs(np.asarray(g, np.float64) - np.asarray(wnt, np.float64))
        assert np.all(error <= ROUNDING_TOL * np.asarray(bound, np.float64)), (
            f"{name}: worst error / bound {float(np.max(error / np.maximum(np.asarray(bound), 1e-30))):.2e}"
        )


@settings(max_examples=examples(25), deadline=None)
@given(conv_cases(kernels=(1,)))
def test_dot_path_equals_the_plain_convolution(case):
    _check_impl("dot", case)


@settings(max_examples=examples(25), deadline=None)
@given(conv_cases(kernels=(1, 2, 3, 5, 7)))
def test_patches_path_equals_the_plain_convolution(case):
    _check_impl("patches", case)


@pytest.mark.parametrize(
    ("hw", "k", "stride", "padding"),
    [((1, 1), 3, 1, 1), ((2, 2), 3, 2, 1), ((1, 5), 3, 2, 1), ((2, 3), 5, 2, 2), ((1, 1), 1, 3, 2)],
)
def test_patches_path_over_maps_mostly_padding(hw, k, stride, padding):
    """The tiny maps where the patches path leaves out taps that read only padding (a 3x3 kernel on a 1x1 map: its
    centre alone; stride 3 over one pixel padded by 2: no tap at all, an output of zeros), against the plain path."""
    _check_impl("patches", (2, *hw, 5, 4, k, stride, padding, sum(hw) + k))


@given(size=st.integers(1, 9), kernel=st.integers(1, 7), stride=st.integers(1, 3), padding=st.integers(0, 4))
def test_taps_reading_input_are_those_some_window_reads_the_input_through(size, kernel, stride, padding):
    """Against a probe: the input marked 1 inside its zero padding, each output window's slice of it taken
    explicitly; a tap is kept iff it meets a 1 in some window."""
    assume(size + 2 * padding >= kernel)
    marked = np.pad(np.ones(size), padding)
    windows = [marked[start : start + kernel] for start in range(0, len(marked) - kernel + 1, stride)]
    read = [tap for tap in range(kernel) if any(window[tap] for window in windows)]
    assert nn.taps_reading_input(size, kernel, stride, padding) == read


@needs_onednn
@settings(max_examples=examples(40), deadline=None)
@given(conv_cases(kernels=(1, 2, 3, 5, 7)))
def test_onednn_path_equals_the_plain_convolution(case):
    _check_impl("onednn", case)


def _conv_and_grads_float64(x, w, stride, padding, cotangent):
    """Direct float64 convolution (window by window) and its VJP, the reference for the plain path's edge cases."""
    n, h, wd, _ = x.shape
    k = w.shape[0]
    xp = np.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    y = np.zeros(cotangent.shape)
    dxp, dw = np.zeros_like(xp), np.zeros_like(w)
    for i in range(y.shape[1]):
        for j in range(y.shape[2]):
            rows, cols = slice(i * stride, i * stride + k), slice(j * stride, j * stride + k)
            y[:, i, j] = np.einsum("nhwc,hwcd->nd", xp[:, rows, cols], w)
            dxp[:, rows, cols] += np.einsum("nd,hwcd->nhwc", cotangent[:, i, j], w)
            dw += np.einsum("nhwc,nd->hwcd", xp[:, rows, cols], cotangent[:, i, j])
    return y, dxp[:, padding : padding + h, padding : padding + wd], dw


@pytest.mark.parametrize("hw", [(1, 8), (8, 1), (1, 1)])
def test_plain_path_gradient_of_a_one_pixel_axis_with_unread_padding(hw):
    """An axis of 1 with kernel 2, stride 2, padding 1 (one output, one padded row no window reads): XLA's
    algebraic simplifier aborted the process compiling this gradient; nn.conv2d pads the input itself there."""
    rng = np.random.default_rng(sum(hw))
    x, w = rng.normal(size=(2, *hw, 3)), rng.normal(size=(2, 2, 3, 4))
    ho, wo = nn.conv_output_hw(hw, (2, 2), stride=2, padding=1)
    cotangent = rng.normal(size=(2, ho, wo, 4))
    got = conv_and_grads(
        "xla", *(jnp.asarray(a, jnp.float32) for a in (x, w)), 2, 1, jnp.asarray(cotangent, jnp.float32)
    )
    for g, want in zip(got, _conv_and_grads_float64(x, w, 2, 1, cotangent), strict=True):
        assert_close(g, want, GRAD_TOL)


@pytest.mark.parametrize("dtype", [jnp.bfloat16])
def test_fast_paths_keep_the_activation_dtype(dtype):
    x = jnp.ones((1, 6, 6, 4), dtype)
    for impl, k in (("dot", 1), ("patches", 3), ("xla", 3)):
        assert nn.conv2d(x, jnp.ones((k, k, 4, 2)), padding=k // 2, impl=impl).dtype == dtype


def test_conv_impl_is_chosen_by_the_backend(monkeypatch):
    monkeypatch.setattr(onednn, "enabled", lambda: True)
    monkeypatch.setattr(onednn, "avx512", lambda: True)
    for k, hw in (((1, 1), (56, 56)), ((3, 3), (56, 56)), ((1, 1), (2, 2)), ((3, 3), (3, 2)), ((7, 7), (112, 112))):
        assert nn.conv_impl(k, hw, "cpu") == "onednn"
        assert nn.conv_impl(k, hw, "cpu", jnp.float16) != "onednn"
    assert {nn.conv_impl((3, 3), hw, "cpu") for hw in ((2, 2), (1, 4), (1, 1))} == {"patches"}
    monkeypatch.setattr(onednn, "avx512", lambda: False)  # AVX2 only: 3x3 kernels to XLA, the rest as before
    assert nn.conv_impl((3, 3), (56, 56), "cpu") == "xla"
    assert nn.conv_impl((3, 3), (2, 2), "cpu") == "patches"
    assert {nn.conv_impl(k, (56, 56), "cpu") for k in ((1, 1), (7, 7), (5, 5))} == {"onednn"}
    monkeypatch.setattr(onednn, "avx512", lambda: True)
    monkeypatch.setattr(onednn, "bf16_isa", lambda: None)  # bfloat16 on oneDNN: tests/test_onednn.py
    assert nn.conv_impl((1, 1), (56, 56), "cpu", jnp.bfloat16) == "dot"
    for backend in ("gpu", "cuda", "rocm", "tpu"):
        assert nn.conv_impl((3, 3), (56, 56), backend) == "xla"
    with pytest.raises(ValueError, match="float32 or bfloat16, not float16"):
        nn.conv2d(jnp.ones((1, 4, 4, 2), jnp.float16), jnp.ones((3, 3, 2, 2)), impl="onednn")
    monkeypatch.setattr(onednn, "enabled", lambda: False)
    assert nn.conv_impl((1, 1), (56, 56), "cpu") == "dot"
    assert nn.conv_impl((3, 3), (56, 56), "cpu") == "xla"
    assert nn.conv_impl((3, 3), (2, 2), "cpu") == "patches"
    assert nn.conv_impl((7, 7), (112, 112), "cpu") == "xla"
    for backend in ("gpu", "cuda", "rocm", "tpu"):
        assert {nn.conv_impl(k, hw, backend) for k in ((1, 1), (3, 3)) for hw in ((1, 1), (56, 56))} == {"xla"}
    with pytest.raises(ValueError, match="1x1"):
        nn.conv2d(jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 2)), impl="dot")
    with pytest.raises(ValueError, match="unknown conv2d impl"):
        nn.conv2d(jnp.ones((1, 4, 4, 2)), jnp.ones((3, 3, 2, 2)), impl="winograd")


RESIDUAL_BN_SCALE = 0.2


def _well_conditioned(params):
    """Scale the weights of bn2 and bn3 in every residual block by 0.2 (small residual branches, as in a trained
    network). At plain initialisation, or with only bn3 scaled, a train-mode ResNet-50 on 4 images of 64 px is
    chaotic: in torch, a float64 forward moves some gradients by 6-25 % when the input moves by 1e-7, so float32
    rounding alone does too and would hide any error of a fast path. Scaled this way, the same nudge moves them by
    3e-6, and torch's float32 gradients are within 1e-5 of its float64 ones."""

    def scale(path, value):
        keys = [p.key for p in path]
        residual_bn = keys[0].startswith("layer") and keys[-2] in ("bn2", "bn3") and keys[-1] == "weight"
        return value * RESIDUAL_BN_SCALE if residual_bn else value

    return jax.tree_util.tree_map_with_path(scale, params)


def _resnet_runner(arch, size):
    """run_fn(dtype) jit-compiles, with the conv paths conv_impl picks at that moment, a function images -> flat dict
    of features, batch-norm statistics and every parameter gradient of a train-mode forward of a well-conditioned
    random ResNet, everything in `dtype` (float64 needs jax.enable_x64), and returns its values as float64 numpy."""
    params, state = model.init(jax.random.key(5), arch)
    enc_params, enc_state = _well_conditioned(params["encoder"]), state["encoder"]
    rng = np.random.default_rng(9)
    images = rng.normal(size=(4, size, size, 3))
    probe = rng.normal(size=(4, resnet.feature_dim(arch)))

    def run_fn(dtype):
        cast = lambda tree: jax.tree.map(lambda v: v.astype(dtype) if v.dtype == jnp.float32 else v, tree)
        p, s = cast(enc_params), cast(enc_state)

        @jax.jit
        def run(x, probe):
            def loss(p):
                feats, new_state = resnet.apply(p, s, x, train=True)
                return jnp.sum(feats * probe), (feats, new_state)

            (_, (feats, new_state)), grads = jax.value_and_grad(loss, has_aux=True)(p)
            return {"features": feats, **model.flatten({"state": new_state, "grad": grads})}

        out = run(jnp.asarray(images, dtype), jnp.asarray(probe, dtype))
        return {k: np.asarray(v, np.float64) for k, v in out.items()}

    return run_fn


def _smooth_avg_pool(x):
    """3x3 stride-2 average pool, zero padding 1: a smooth stand-in for the max pool (same shapes)."""
    window = jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0)))
    return window / 9.0


ONEDNN_PATHS = [pytest.param(paths, marks=needs_onednn) for paths in ("onednn", "onednn-avx2")]


@pytest.mark.parametrize("paths", ["xla-kernels", *ONEDNN_PATHS])
@pytest.mark.parametrize(("arch", "size"), [("resnet18", 40), pytest.param("resnet50", 64, marks=pytest.mark.slow)])
def test_resnet_with_the_fast_paths_is_as_accurate_as_the_plain_resnet(arch, size, paths, monkeypatch):
    """Train-mode forward (features, batch-norm statistics) and the gradient of every parameter in float32, with the
    fast paths and with the all-"xla" model, against the plain model in float64: each output within FWD_TOL /
    GRAD_TOL of its largest magnitude, or within ACCURACY_FACTOR times the plain float32 model's error if that is
    more. ReLU and the max pool are swapped for softplus and an average pool here: with them, dozens of
    pre-activations lie within float32 rounding of a kink (|x| < 1e-6 in float64) or of a max-pool tie, and any
    two float32 computations, torch's included, may take different branches there, which moves whole channels'
    gradients by up to ~0.5 % for reasons that have nothing to do with the convolutions under test.

    paths: "xla-kernels" (oneDNN off: the dot and patches paths), "onednn" (every convolution through oneDNN but
    those with at most 4 output pixels, which take the patches path: the last stage at 40 px) or "onednn-avx2" (the
    routing of a CPU without AVX-512: 3x3 kernels to XLA, the others to oneDNN)."""
    monkeypatch.setattr(onednn, "enabled", lambda: paths != "xla-kernels")
    monkeypatch.setattr(onednn, "avx512", lambda: paths == "onednn")
    monkeypatch.setattr(nn, "relu", jax.nn.softplus)
    monkeypatch.setattr(nn, "max_pool_3x3_s2", _smooth_avg_pool)
    run_fn = _resnet_runner(arch, size)
    want_impls = {"xla-kernels": {"dot", "xla"}, "onednn": {"onednn"}, "onednn-avx2": {"onednn", "xla"}}[paths]
    assert {nn.conv_impl((1, 1), (8, 8)), nn.conv_impl((3, 3), (8, 8))} == want_impls
    assert nn.conv_impl((3, 3), (1, 1)) == "patches"
    fast = run_fn(jnp.float32)
    monkeypatch.setattr(nn, "conv_impl", lambda *args, **kwargs: "xla")
    plain = run_fn(jnp.float32)
    with jax.enable_x64(True):
        exact = run_fn(jnp.float64)
    ratios = {}
    for name, want in exact.items():
        scale = max(float(np.abs(want).max()), 1e-30)
        plain_err = float(np.abs(plain[name] - want).max())
        relative = FWD_TOL if name == "features" or name.startswith("state") else GRAD_TOL
        tol = max(ACCURACY_FACTOR[paths] * plain_err, relative * scale)
        err = float(np.abs(fast[name] - want).max())
        ratios[name] = err / tol
        assert err <= tol, f"{name}: the fast paths are off by {err:.3g}, the plain float32 model by {plain_err:.3g}"
    print(f"{arch}: worst error / tolerance {max(ratios.values()):.2f} ({max(ratios, key=ratios.get)})")


# ------------------------------------------------------------------------------------------- process settings


def test_xla_flag_is_set_only_where_the_user_left_xla_flags_unset(monkeypatch):
    monkeypatch.setattr(platform, "_backend_started", lambda: False)
    monkeypatch.setattr(platform, "_accelerator_plugin_installed", lambda: False)
    env = {}
    assert platform.configure_xla_flags(env) == "set" and env["XLA_FLAGS"] == platform.YNN_CONV_FLAG
    for user in ("", "--xla_force_host_platform_device_count=2"):
        env = {"XLA_FLAGS": user}
        assert platform.configure_xla_flags(env) == "user XLA_FLAGS" and env == {"XLA_FLAGS": user}
    env = {"JAX_PLATFORMS": "cuda"}
    assert platform.configure_xla_flags(env) == "not a CPU-only JAX" and "XLA_FLAGS" not in env
    monkeypatch.setattr(platform, "_accelerator_plugin_installed", lambda: True)
    assert platform.configure_xla_flags({}) == "not a CPU-only JAX"
    assert platform.configure_xla_flags(env := {"JAX_PLATFORMS": "cpu"}) == "set" and "XLA_FLAGS" in env
    monkeypatch.setattr(platform, "_backend_started", lambda: True)
    assert platform.configure_xla_flags(env := {"JAX_PLATFORMS": "cpu"}) == "backend already initialised"
    assert "XLA_FLAGS" not in env
    monkeypatch.setattr(platform, "_backend_started", lambda: False)
    monkeypatch.setattr(platform, "_version", lambda dist: (0, 4, 30))
    assert platform.configure_xla_flags({"JAX_PLATFORMS": "cpu"}) == "jaxlib too old"


def test_compilation_cache_choices_that_do_not_touch_jax():
    assert platform.configure_compilation_cache({"PCJAX_COMPILATION_CACHE": "0"}) == "off"
    assert platform.configure_compilation_cache({"PCJAX_COMPILATION_CACHE": "off"}) == "off"
    mine = {"JAX_COMPILATION_CACHE_DIR": "/somewhere"}
    assert platform.configure_compilation_cache(mine) == "user: /somewhere"
    assert platform.default_cache_dir({"XDG_CACHE_HOME": "/x"}) == os.path.join("/x", "pcjax", "jax")


def _fresh_interpreter(code, tmp_path, **env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env.update({"XDG_CACHE_HOME": str(tmp_path), "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}, **env_changes)
    env = {k: v for k, v in env.items() if v is not None}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


PROBE = """
import json, os, pcjax, jax, jax.numpy as jnp
jax.jit(lambda x: jnp.sin(x) @ x)(jnp.ones((8, 8))).block_until_ready()
cache = jax.config.jax_compilation_cache_dir
print(json.dumps({"settings": pcjax.platform.settings(), "XLA_FLAGS": os.environ.get("XLA_FLAGS"), "cache": cache,
                  "devices": len(jax.devices()), "files": sorted(os.listdir(cache)) if cache else []}))
"""


def test_import_sets_the_flag_and_the_cache_in_a_fresh_interpreter(tmp_path):
    out = _fresh_interpreter(PROBE, tmp_path, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert out["XLA_FLAGS"] == platform.YNN_CONV_FLAG and out["settings"]["xla_flags"] == "set"
    assert out["devices"] == 1  # one device is the CPU default: simulated devices are for tests
    assert out["cache"] == str(tmp_path / "pcjax" / "jax") and out["files"], "the cache should hold the compiled code"


def test_user_settings_win_in_a_fresh_interpreter(tmp_path):
    mine = str(tmp_path / "mine")
    out = _fresh_interpreter(
        PROBE, tmp_path, XLA_FLAGS="--xla_force_host_platform_device_count=3", JAX_COMPILATION_CACHE_DIR=mine
    )
    assert out["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3" and out["devices"] == 3
    assert out["cache"] == mine and out["settings"]["compilation_cache"] == f"user: {mine}"
    out = _fresh_interpreter(PROBE, tmp_path, XLA_FLAGS="", PCJAX_COMPILATION_CACHE="0")
    assert out["XLA_FLAGS"] == "" and out["cache"] is None
