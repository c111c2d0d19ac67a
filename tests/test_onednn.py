"""pcjax.onednn: how the extension is chosen, built and reported, and the parts of its convolutions that
tests/test_speed_paths.py (values and first gradients against lax.conv_general_dilated) does not cover: higher-order
gradients, vmap, and the shape checks inside the handlers. Tolerances as there (float32, sums reordered)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcjax import nn, onednn
from tests.support.cli_runs import REPO
from tests.support.conv_checks import assert_close, needs_onednn, needs_onednn_bf16


def test_mode_reads_the_setting_and_refuses_unknown_values():
    assert onednn.mode({}) == "auto"
    assert [onednn.mode({"PCJAX_ONEDNN": v}) for v in ("auto", "0", "off", "1", "ON")] == ["auto", "off", "off"] + [
        "on"
    ] * 2
    with pytest.raises(ValueError, match="PCJAX_ONEDNN='sometimes'"):
        onednn.mode({"PCJAX_ONEDNN": "sometimes"})


def test_cache_path_follows_xdg_and_the_compiler_command(tmp_path):
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    path = onednn.library_path(env)
    assert path.startswith(os.path.join(str(tmp_path), "pcjax", "onednn", "conv-")) and path.endswith(".so")
    assert onednn.library_path({**env, "CXX": "clang++"}) != path
    assert onednn.library_path({**env, "PCJAX_ONEDNN_ROOT": "/opt/dnnl"}) != path
    command = onednn.compile_command("out.so", {"PCJAX_ONEDNN_ROOT": "/opt/dnnl"})
    assert command[-3:] == ["-o", "out.so", "-ldnnl"] and "/opt/dnnl/include" in command


def test_a_failed_build_names_the_command_and_leaves_no_file(tmp_path):
    env = {"XDG_CACHE_HOME": str(tmp_path), "CXX": "false"}
    with pytest.raises(onednn.OneDNNUnavailable, match="building onednn_conv.cc failed"):
        onednn.build(env)
    env["CXX"] = str(tmp_path / "no-such-compiler")
    with pytest.raises(onednn.OneDNNUnavailable, match="cannot run the compiler"):
        onednn.build(env)
    assert os.listdir(tmp_path / "pcjax" / "onednn") == []
    (tmp_path / "file").write_text("a file where the cache folder should go")
    with pytest.raises(onednn.OneDNNUnavailable, match="cannot write the extension"):
        onednn.build({"XDG_CACHE_HOME": str(tmp_path / "file")})


def _in_fresh_interpreter(code: str, tmp_path, **env):
    environ = {**os.environ, "XDG_CACHE_HOME": str(tmp_path), "PYTHONPATH": str(REPO), **env}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=environ)


CHOICE = "from pcjax import nn, onednn; print(nn.conv_impl((7, 7), (112, 112), 'cpu'), onednn.status()['reason'])"


def test_without_a_compiler_auto_falls_back_and_on_refuses(tmp_path):
    auto = _in_fresh_interpreter(CHOICE, tmp_path, CXX="false", PCJAX_ONEDNN="auto")
    assert auto.returncode == 0, auto.stderr
    assert auto.stdout.startswith("xla building onednn_conv.cc failed")
    off = _in_fresh_interpreter(CHOICE, tmp_path, PCJAX_ONEDNN="0")
    assert off.returncode == 0 and off.stdout.strip() == "xla PCJAX_ONEDNN=off", off.stderr
    required = _in_fresh_interpreter(CHOICE, tmp_path, CXX="false", PCJAX_ONEDNN="1")
    assert required.returncode != 0 and "OneDNNUnavailable: building onednn_conv.cc failed" in required.stderr


@needs_onednn
def test_a_fresh_build_is_used_and_reported(tmp_path):
    """A new cache folder: the extension is compiled there, loaded, and status() says so."""
    done = _in_fresh_interpreter(CHOICE + "; print(onednn.status()['library'])", tmp_path, PCJAX_ONEDNN="1")
    assert done.returncode == 0, done.stderr
    choice, library = done.stdout.splitlines()
    assert choice == "onednn None" and library.startswith(str(tmp_path)) and os.path.exists(library)
    assert onednn.status()["version"].count(".") == 2


def _random(rng, *shape):
    return jnp.asarray(rng.normal(size=shape).astype(np.float32))


@needs_onednn
@pytest.mark.parametrize(("kernel", "stride", "padding"), [(3, 1, 1), (3, 2, 0), (3, 2, 3), (1, 2, 0), (1, 2, 1)])
def test_second_order_gradients_equal_the_plain_convolution(kernel, stride, padding):
    """d/d(x, w) of |d/dx f|² with f = Σ sin(conv(x, w)): every custom VJP of the three oneDNN calls is used (1x1
    with stride 2: the strided pixels are picked before oneDNN, whose handlers refuse that geometry)."""
    rng = np.random.default_rng(17 + kernel + stride + padding)
    x, w = _random(rng, 2, 10, 11, 5), _random(rng, kernel, kernel, 5, 7)

    def curvature(impl):
        f = lambda x, w: jnp.sum(jnp.sin(nn.conv2d(x, w, stride=stride, padding=padding, impl=impl)))
        g = lambda x, w: jnp.sum(jax.grad(f, argnums=(0, 1))(x, w)[0] ** 2) + jnp.sum(jax.grad(f, 1)(x, w) ** 2)
        return jax.jit(jax.grad(g, argnums=(0, 1)))(x, w)

    for got, want in zip(curvature("onednn"), curvature("xla"), strict=True):
        assert_close(got, want, 1e-4)


@needs_onednn
def test_vmap_over_an_extra_batch_axis_equals_the_plain_convolution():
    rng = np.random.default_rng(3)
    x, w = _random(rng, 3, 2, 8, 8, 4), _random(rng, 3, 3, 4, 6)
    conv = lambda impl: jax.vmap(lambda x: nn.conv2d(x, w, stride=2, padding=1, impl=impl))(x)
    assert_close(conv("onednn"), conv("xla"), 1e-5)


# bfloat16 keeps 8 significant bits: rounding to nearest moves a value by at most 2^-8 of itself. Both sides see the
# same bf16-rounded operands, so what differs is the one rounding of oneDNN's float32 result, plus float32
# summation order (1e-4 of the largest magnitude covers it, as for the float32 paths).
BF16_RTOL, BF16_ATOL = 2.0**-8, 1e-4


@needs_onednn
@needs_onednn_bf16
@pytest.mark.parametrize(
    ("n", "hw", "c_in", "c_out", "kernel", "stride", "padding"),
    [(2, 9, 16, 32, 3, 1, 1), (2, 12, 32, 16, 3, 2, 1), (2, 15, 3, 16, 7, 2, 3), (3, 6, 24, 40, 1, 1, 0)],
)
def test_bfloat16_convolutions_equal_the_float32_one_on_the_same_operands(n, hw, c_in, c_out, kernel, stride, padding):
    """Forward, backward-data and backward-weights in bfloat16 (float32 accumulation, bfloat16 results, as torch's
    CPU autocast) against XLA's float32 convolution and its VJP on the bfloat16 operands widened to float32: each
    element within one bfloat16 rounding of the float32 value."""
    rng = np.random.default_rng(1000 + hw + c_in)
    x = _random(rng, n, hw, hw, c_in).astype(jnp.bfloat16)
    w = (_random(rng, kernel, kernel, c_in, c_out) / np.sqrt(kernel * kernel * c_in)).astype(jnp.bfloat16)
    y16, vjp16 = jax.vjp(lambda x, w: onednn.conv2d(x, w, stride, padding), x, w)
    dy = _random(rng, *y16.shape).astype(jnp.bfloat16)
    got = (y16, *vjp16(dy))
    wide = lambda a: a.astype(jnp.float32)
    y32, vjp32 = jax.vjp(lambda x, w: nn.conv2d(x, w, stride=stride, padding=padding, impl="xla"), wide(x), wide(w))
    want = (y32, *vjp32(wide(dy)))
    for name, g, ref in zip(("output", "input gradient", "kernel gradient"), got, want, strict=True):
        assert g.dtype == jnp.bfloat16, name
        g, ref = np.asarray(g, np.float64), np.asarray(ref, np.float64)
        scale = float(np.abs(ref).max())
        np.testing.assert_allclose(g, ref, rtol=BF16_RTOL, atol=BF16_ATOL * scale, err_msg=name)


@needs_onednn
def test_the_handlers_refuse_mixed_or_unsupported_types():
    x, w = jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 4, 6), jnp.bfloat16)
    with pytest.raises(TypeError, match="float32 and bfloat16; expected both float32 or both bfloat16"):
        onednn.conv2d(x, w, 1, 1)
    with pytest.raises(TypeError, match="float16"):
        onednn.conv2d(x.astype(jnp.float16), w.astype(jnp.float16), 1, 1)


@needs_onednn
def test_bfloat16_is_refused_in_one_line_where_onednn_has_no_bfloat16_kernels(monkeypatch):
    """An AVX2-only CPU: oneDNN 2.x cannot make a bfloat16 convolution, so the call is refused before the handler
    (whose own error says only "could not create a primitive descriptor iterator")."""
    for flags, has in ((["avx2", "fma"], False), (["avx2", *onednn.AVX512_CORE], True), (["avx512_bf16"], True)):
        monkeypatch.setattr(onednn.platform, "cpu_info", lambda flags=flags: {"flags": flags})
        assert onednn.bf16_kernels.__wrapped__() == has, flags
    monkeypatch.setattr(onednn, "bf16_kernels", lambda: False)
    x, w = jnp.ones((1, 8, 8, 4), jnp.bfloat16), jnp.ones((3, 3, 4, 6), jnp.bfloat16)
    with pytest.raises(TypeError, match="oneDNN has no bfloat16 convolution for this CPU"):
        onednn.conv2d(x, w, 1, 1)


def test_bfloat16_goes_to_onednn_only_with_a_native_bfloat16_instruction_set(monkeypatch):
    """Emulated bfloat16 (AVX-512 without AVX512-BF16) is slower than oneDNN's float32 (benchmarks/README.md), so
    nn.conv2d keeps bfloat16 on XLA's kernels there; the choice reads the CPU's flags, not a timing."""
    monkeypatch.setattr(onednn, "enabled", lambda: True)
    for flags, isa in ((["avx512f", "amx_bf16", "avx512_bf16"], "amx_bf16"), (["avx512_bf16"], "avx512_bf16")):
        monkeypatch.setattr(onednn.platform, "cpu_info", lambda flags=flags: {"flags": flags})
        assert onednn.bf16_isa.__wrapped__() == isa
    monkeypatch.setattr(onednn.platform, "cpu_info", lambda: {"flags": ["avx2", "avx512f"]})
    assert onednn.bf16_isa.__wrapped__() is None
    monkeypatch.setattr(onednn, "avx512", lambda: True)  # every bfloat16 CPU has it; nn.conv_impl reads it too
    for isa, impl in (("avx512_bf16", "onednn"), (None, "xla")):
        monkeypatch.setattr(onednn, "bf16_isa", lambda isa=isa: isa)
        assert onednn.runs(jnp.float32) and onednn.runs(jnp.bfloat16) == (isa is not None)
        assert nn.conv_impl((3, 3), (56, 56), "cpu", jnp.bfloat16) == impl
        assert not onednn.runs(jnp.float16)
    monkeypatch.setattr(onednn, "enabled", lambda: False)
    assert not onednn.runs(jnp.float32) and not onednn.runs(jnp.bfloat16)


@needs_onednn
def test_the_handlers_refuse_shapes_that_do_not_fit_together():
    x, w = jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 4, 6))
    with pytest.raises(Exception, match="output spatial size does not match"):
        onednn._call("forward", (1, 7, 8, 6), x, w, 1, 1)
    with pytest.raises(Exception, match="batch or channel sizes do not match"):
        onednn._call("forward", (1, 8, 8, 5), x, w, 1, 1)


@needs_onednn
@pytest.mark.parametrize("kind", ["forward", "backward_data", "backward_weights"])
def test_the_handlers_refuse_strided_1x1_kernels(kind):
    """oneDNN's strided 1x1 weight gradient writes past its workspace for C_in below its channel block (oneDNN issue
    #6035: heap corruption, seen here as a worker crash in 1 of 3 runs of the per-layer test). pcjax.nn.conv2d
    never sends that geometry; a direct call gets an error, not a corrupted heap."""
    x, w, dy = jnp.ones((1, 10, 10, 5)), jnp.ones((1, 1, 5, 4)), jnp.ones((1, 5, 5, 4))
    operands, out_shape = {
        "forward": ((x, w), dy.shape),
        "backward_data": ((dy, w), x.shape),
        "backward_weights": ((x, dy), w.shape),
    }[kind]
    with pytest.raises(Exception, match="1x1 kernels with stride > 1 are not run"):
        onednn._call(kind, out_shape, *operands, 2, 0)


CONCURRENT = """
import jax, jax.numpy as jnp, numpy as np
from pcjax import nn
rng = np.random.default_rng(0)
x = jnp.asarray(rng.normal(size=(2, 4, 16, 16, 8)).astype(np.float32))
w = jnp.asarray(rng.normal(size=(2, 3, 3, 8, 8)).astype(np.float32))
def step(impl):
    conv = lambda x, w, stride: nn.conv2d(x, w, stride=stride, padding=1, impl=impl)
    def one_device(x, w):  # a forward and both gradients of another convolution: three independent calls
        y, vjp = jax.vjp(lambda x, w: conv(x, w, 2), x, w)
        return (conv(x, w, 1), *vjp(y))
    return jax.pmap(one_device)
want, fast = step("xla")(x, w), step("onednn")
for _ in range(50):
    for a, b in zip(fast(x, w), want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))
print("ok")
"""


@needs_onednn
def test_convolutions_running_at_once_stay_correct(tmp_path):
    """Two CPU devices (one XLA thread each), and per device a forward and both gradients of another convolution,
    which XLA may run at the same time, 50 times. Before the handlers ran one oneDNN call at a time this gave
    wrong gradients at the first step or deadlocked."""
    _run_ok(CONCURRENT, "concurrent oneDNN convolutions hung (deadlock)")


OTHER_THREADS = """
import threading, jax, jax.numpy as jnp, numpy as np
from pcjax import nn
rng = np.random.default_rng(0)
x = jnp.asarray(rng.normal(size=(2, 10, 12, 6)).astype(np.float32))
w = jnp.asarray(rng.normal(size=(2, 2, 6, 2)).astype(np.float32))
def grads(impl):
    f = lambda x, w: jnp.sum(jnp.sin(nn.conv2d(x, w, stride=1, padding=2, impl=impl)))
    return jax.jit(jax.grad(f, argnums=(0, 1)))(x, w)
want, results = grads("xla"), []
for _ in range(4):  # each from a new thread: the primitives were built on the first one
    thread = threading.Thread(target=lambda: results.append(grads("onednn")))
    thread.start()
    thread.join()
for got in results:
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))
print("ok")
"""


@needs_onednn
def test_primitives_built_on_one_thread_run_on_another():
    """XLA runs a handler on whichever of its threads is free, and here on the calling Python thread. This geometry
    (C_in 6, C_out 2, 2x2 kernel, padding 2) makes oneDNN 2.6 pick x64:gemm:jit for both gradients, which keeps
    oneDNN's own scratchpad in thread-local storage of the thread that built the primitive: run from another thread
    it segfaulted every time (2 of 2 before the handlers passed their own scratchpad). 12 of the 36 geometries the
    per-layer Hypothesis test draws pick that implementation: this crashed its worker now and then."""
    _run_ok(OTHER_THREADS, "oneDNN convolutions on other threads hung")


def _run_ok(script: str, hung: str):
    """Runs `script` in a fresh interpreter with two CPU devices; it must exit 0 and print ok (a crash is a failure
    here, not a lost test worker)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    try:
        done = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, env=env, timeout=240
        )
    except subprocess.TimeoutExpired:
        pytest.fail(hung)
    assert done.returncode == 0 and done.stdout.strip() == "ok", f"exit {done.returncode}: {done.stderr[-2000:]}"
