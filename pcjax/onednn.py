"""Convolutions through oneDNN on the CPU: an optional extension that pcjax builds on first use.

oneDNN is the library PyTorch runs its CPU convolutions on; benchmarks/README.md ("Where the time goes") has its
kernels against XLA's on ResNet-50's convolutions. Where oneDNN is installed, pcjax compiles `onednn_conv.cc` (three
XLA FFI handlers: forward, backward-data, backward-weights) with the system C++ compiler against jaxlib's FFI
headers, once, into `$XDG_CACHE_HOME/pcjax/onednn/` (else ~/.cache/pcjax/onednn; a few seconds), and
`pcjax.nn.conv2d` sends float32 convolutions on the CPU there, and bfloat16 ones where the CPU has a native bfloat16
instruction set (AMX-BF16 or AVX512-BF16; `runs`).

Settings, read once per process:
- PCJAX_ONEDNN: "auto" (the default: use oneDNN when it builds and loads, else XLA's kernels, and `status()` says
  why), "0"/"off" (never), "1"/"on" (required: the first convolution raises OneDNNUnavailable when it cannot build).
- PCJAX_ONEDNN_ROOT: the prefix of a oneDNN installation outside the compiler's default paths (headers in
  ROOT/include, library in ROOT/lib). Debian and Ubuntu: `apt-get install libdnnl-dev` needs none.
- CXX: the compiler (default c++).

The functions here are differentiable to any order (each of the three convolutions' VJPs is built from the other
two) and batch under vmap one example at a time; forward-mode differentiation (jvp) is not defined.
"""

import ctypes
import functools
import hashlib
import importlib.metadata
import os
import shlex
import subprocess
import tempfile
from importlib import resources

import jax
import numpy as np

from pcjax import platform
from pcjax.conv_geometry import conv_output_hw

ENV_MODE = "PCJAX_ONEDNN"
ENV_ROOT = "PCJAX_ONEDNN_ROOT"
SOURCE = "onednn_conv.cc"
_HANDLERS = {
    "forward": "PcjaxConvForward",
    "backward_data": "PcjaxConvBackwardData",
    "backward_weights": "PcjaxConvBackwardWeights",
}
_TARGET_PREFIX = "pcjax_onednn_conv_"
DTYPES = (np.dtype(np.float32), np.dtype(jax.numpy.bfloat16))
BF16_ISAS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo's names, in oneDNN's order of preference
# oneDNN's avx512_core, the least on which its 2.x releases have bfloat16 convolutions (emulated): F, BW, VL, DQ
AVX512_CORE = ("avx512f", "avx512bw", "avx512vl", "avx512dq")
_OFF, _ON = ("0", "off", "false", "no"), ("1", "on", "true", "yes", "required")


class OneDNNUnavailable(RuntimeError):
    """oneDNN was required (PCJAX_ONEDNN=1) but the extension could not be built or loaded."""


def mode(environ=None) -> str:
    """ "auto", "off" or "on", from PCJAX_ONEDNN (unknown values are an error, not a silent default)."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV_MODE, "auto").strip().lower()
    if value in ("", "auto"):
        return "auto"
    if value in _OFF:
        return "off"
    if value in _ON:
        return "on"
    raise ValueError(f"{ENV_MODE}={environ[ENV_MODE]!r}: expected auto, 0/off or 1/on")


def cache_dir(environ=None) -> str:
    environ = os.environ if environ is None else environ
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pcjax", "onednn")


def compile_command(output: str, environ=None) -> list[str]:
    """The compiler command line that builds the extension into `output`."""
    environ = os.environ if environ is None else environ
    source = resources.files("pcjax").joinpath(SOURCE)
    command = [*shlex.split(environ.get("CXX", "c++")), "-O2", "-std=c++17", "-shared", "-fPIC", "-w"]
    command += ["-I", jax.ffi.include_dir()]
    root = environ.get(ENV_ROOT)
    if root:
        command += ["-I", os.path.join(root, "include"), "-L", os.path.join(root, "lib"), f"-Wl,-rpath,{root}/lib"]
    return [*command, str(source), "-o", output, "-ldnnl"]


def library_path(environ=None) -> str:
    """Where the extension for this source, jaxlib and compiler command lives in the cache (built or not)."""
    command = compile_command("OUT", environ)
    digest = hashlib.sha256()
    digest.update(resources.files("pcjax").joinpath(SOURCE).read_bytes())
    digest.update(importlib.metadata.version("jaxlib").encode())
    digest.update(" ".join(command).encode())
    return os.path.join(cache_dir(environ), f"conv-{digest.hexdigest()[:16]}.so")


def build(environ=None) -> str:
    """Compile the extension unless the cache has it; returns its path. Raises OneDNNUnavailable with the compiler's
    first error lines. The library appears atomically (temp file + rename), so concurrent builds are safe."""
    path = library_path(environ)
    if os.path.exists(path):
        return path
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".conv-", suffix=".so", dir=os.path.dirname(path))
    except OSError as e:
        raise OneDNNUnavailable(f"cannot write the extension to {os.path.dirname(path)}: {e}") from e
    os.close(fd)
    try:
        command = compile_command(tmp, environ)
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise OneDNNUnavailable(f"cannot run the compiler {command[0]!r}: {e}") from e
        if done.returncode:
            errors = [line for line in done.stderr.splitlines() if "error" in line.lower()] or done.stderr.splitlines()
            raise OneDNNUnavailable(f"building {SOURCE} failed ({shlex.join(command)}): {' | '.join(errors[:3])}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@functools.cache
def _load() -> tuple[int, str]:
    """Build, load and register the FFI targets, once per process. Returns (oneDNN version as
    major·10000 + minor·100 + patch, library path)."""
    path = build()
    try:
        library = ctypes.CDLL(path)
    except OSError as e:
        raise OneDNNUnavailable(f"cannot load {path}: {e}") from e
    for name, symbol in _HANDLERS.items():
        jax.ffi.register_ffi_target(_TARGET_PREFIX + name, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    return int(library.pcjax_onednn_version()), path


@functools.cache
def bf16_isa() -> str | None:
    """The CPU's native bfloat16 instruction set, one of BF16_ISAS as /proc/cpuinfo names it, else None. Without one,
    oneDNN still runs bfloat16 convolutions (emulated on AVX-512) but slower than its float32 ones (2-3x on
    ResNet-50's layers here: benchmarks/README.md), so nn.conv2d sends them to XLA instead."""
    flags = platform.cpu_info()["flags"]
    return next((isa for isa in BF16_ISAS if isa in flags), None)


def _has_avx512_core(flags) -> bool:
    return all(flag in flags for flag in AVX512_CORE)


@functools.cache
def avx512() -> bool:
    """Whether the CPU has oneDNN's avx512_core (AVX512_CORE). Without it (AVX2 only) oneDNN's float32 3x3
    convolutions are slower than XLA's own at ResNet-50's sizes, and nn.conv_impl sends those to XLA
    (benchmarks/README.md, "A third CPU")."""
    return _has_avx512_core(set(platform.cpu_info()["flags"]))


@functools.cache
def bf16_kernels() -> bool:
    """Whether oneDNN has bfloat16 convolutions for this CPU at all: natively (bf16_isa) or emulated on AVX-512
    (avx512). An AVX2-only CPU has none: oneDNN cannot make the primitive, and the handlers refuse bfloat16."""
    flags = set(platform.cpu_info()["flags"])
    return any(isa in flags for isa in BF16_ISAS) or _has_avx512_core(flags)


@functools.cache
def status() -> dict:
    """{"mode", "enabled", "version" ("2.6.3"), "library" (path), "reason" (why not enabled, else None),
    "bf16_isa" (see bf16_isa), "dtypes" (the activation dtypes nn.conv2d sends here, by name), "avx512" (see
    avx512; False: nn.conv2d sends 3x3 kernels to XLA's kernels instead)}. Building happens here, on the first call,
    unless the mode is off."""
    chosen, isa = mode(), bf16_isa()
    off = {"mode": chosen, "enabled": False, "version": None, "library": None, "bf16_isa": isa, "dtypes": ()}
    off["avx512"] = avx512()
    if chosen == "off":
        return {**off, "reason": f"{ENV_MODE}=off"}
    try:
        version, path = _load()
    except OneDNNUnavailable as e:
        if chosen == "on":
            raise
        return {**off, "reason": str(e)}
    text = f"{version // 10000}.{version // 100 % 100}.{version % 100}"
    dtypes = ("float32", "bfloat16") if isa else ("float32",)
    return {**off, "enabled": True, "version": text, "library": path, "reason": None, "dtypes": dtypes}


def enabled() -> bool:
    return status()["enabled"]


def runs(dtype) -> bool:
    """Whether nn.conv2d sends convolutions with this activation dtype here: float32 when the extension is enabled,
    bfloat16 when the CPU also has a native bfloat16 instruction set (bf16_isa)."""
    dtype = np.dtype(dtype)
    if dtype not in DTYPES or not enabled():
        return False
    return dtype == np.float32 or bf16_isa() is not None


def _call(name: str, out_shape, a, b, stride: int, padding: int):
    if a.dtype not in DTYPES or b.dtype != a.dtype:
        raise TypeError(
            f"pcjax.onednn {name}: operands {a.dtype} and {b.dtype}; expected both float32 or both bfloat16"
        )
    if a.dtype != np.float32 and not bf16_kernels():
        raise TypeError(
            f"pcjax.onednn {name}: oneDNN has no bfloat16 convolution for this CPU (it needs AVX-512 or a bfloat16 "
            "instruction set); use float32 here, or nn.conv2d, which sends bfloat16 to XLA's kernels on this CPU"
        )
    target = _TARGET_PREFIX + name
    result = jax.ShapeDtypeStruct(out_shape, a.dtype)
    call = jax.ffi.ffi_call(target, result, vmap_method="sequential")
    return call(a, b, stride=np.int64(stride), padding=np.int64(padding))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x, w, stride: int, padding: int):
    """x (N, H, W, C_in), w (kH, kW, C_in, C_out), both float32 or both bfloat16 -> (N, H', W', C_out) of that type,
    as nn.conv2d, through the handlers (bfloat16: float32 accumulation inside oneDNN, every result rounded to bfloat16,
    the gradients too, as torch's CPU autocast). They refuse a 1x1 kernel with stride > 1 (oneDNN issue #6035):
    nn.conv2d sends those as unit-stride convolutions of the strided pixels."""
    _load()
    ho, wo = conv_output_hw(x.shape[1:3], w.shape[:2], stride=stride, padding=padding)
    return _call("forward", (x.shape[0], ho, wo, w.shape[3]), x, w, stride, padding)


def _conv2d_fwd(x, w, stride, padding):
    return conv2d(x, w, stride, padding), (x, w)


def _conv2d_bwd(stride, padding, residuals, dy):
    x, w = residuals
    return _backward_data(dy, w, x.shape[1:3], stride, padding), _backward_weights(x, dy, w.shape[:2], stride, padding)


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _backward_data(dy, w, in_hw, stride: int, padding: int):
    """The input gradient of conv2d: dy (N, H', W', C_out), w (kH, kW, C_in, C_out) -> (N, *in_hw, C_in)."""
    _load()
    return _call("backward_data", (dy.shape[0], *in_hw, w.shape[2]), dy, w, stride, padding)


def _backward_data_fwd(dy, w, in_hw, stride, padding):
    return _backward_data(dy, w, in_hw, stride, padding), (dy, w)


def _backward_data_bwd(in_hw, stride, padding, residuals, g):
    # <backward_data(dy, w), g> = <dy, conv2d(g, w)>
    dy, w = residuals
    return conv2d(g, w, stride, padding), _backward_weights(g, dy, w.shape[:2], stride, padding)


_backward_data.defvjp(_backward_data_fwd, _backward_data_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _backward_weights(x, dy, kernel_hw, stride: int, padding: int):
    """The kernel gradient of conv2d: x (N, H, W, C_in), dy (N, H', W', C_out) -> (*kernel_hw, C_in, C_out)."""
    _load()
    return _call("backward_weights", (*kernel_hw, x.shape[3], dy.shape[3]), x, dy, stride, padding)


def _backward_weights_fwd(x, dy, kernel_hw, stride, padding):
    return _backward_weights(x, dy, kernel_hw, stride, padding), (x, dy)


def _backward_weights_bwd(kernel_hw, stride, padding, residuals, g):
    # <backward_weights(x, dy), g> = <dy, conv2d(x, g)>
    x, dy = residuals
    return _backward_data(dy, g, x.shape[1:3], stride, padding), conv2d(x, g, stride, padding)


_backward_weights.defvjp(_backward_weights_fwd, _backward_weights_bwd)
