"""Neural-network primitives as pure functions, with torch semantics.

Layouts: activations NHWC (or NC), convolution kernels HWIO, linear weights (in, out).
Each layer with parameters is an `init(key, ...) -> (params, state)` and an
`apply(params, state, x, *, train, axis_name=None) -> (y, new_state)` pair.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from pcjax import onednn
from pcjax.conv_geometry import conv_output_hw, pad_hw, strided_pixels

BN_EPS = 1e-5
BN_MOMENTUM = 0.1


def conv2d_init(key, in_channels: int, out_channels: int, kernel_size: int):
    """Bias-free conv with the ResNet initialisation N(0, sqrt(2 / (k*k*out))). Returns (params, state)."""
    std = math.sqrt(2.0 / (kernel_size * kernel_size * out_channels))
    weight = std * jax.random.normal(key, (kernel_size, kernel_size, in_channels, out_channels), jnp.float32)
    return {"weight": weight}, {}


CONV_IMPLS = ("xla", "onednn", "dot", "patches")
# XLA's CPU convolution is pathologically slow when the output map is tiny (2x2 maps of a ResNet's last stages at
# 32-64 px inputs), and oneDNN's slower there than one matrix product of the patches too (benchmarks/README.md,
# "Where the time goes" and "The demo's convolutions").
_PATCHES_MAX_OUTPUT_PIXELS = 4


def conv_impl(kernel_hw, out_hw, backend: str | None = None, dtype=jnp.float32) -> str:
    """The algorithm conv2d uses for a kernel (kH, kW), an output map (H', W') and an activation dtype on `backend`
    (default: JAX's default backend), chosen by what the backend is, what is installed and the geometry, never by a
    timing:

    - "xla": lax.conv_general_dilated, the plain path (every non-CPU backend: cuDNN and friends);
    - "patches": kernels larger than 1x1 on the CPU when the output map has at most _PATCHES_MAX_OUTPUT_PIXELS
      pixels (a ResNet's last stages at 32-64 px inputs), with oneDNN or without: one matrix product of the taps that
      read the input (`_conv_patches`), where XLA's kernels are pathologically slow and oneDNN's 2-9x slower than it
      (the demo's ResNet-18 at 32 px: benchmarks/README.md, "The demo's convolutions");
    - "onednn": every other float32 convolution on the CPU when pcjax.onednn's extension builds (oneDNN installed;
      the PCJAX_ONEDNN setting), and every bfloat16 one where the CPU also has AMX-BF16 or AVX512-BF16
      (`onednn.runs`): oneDNN's kernels, forward and both gradients (benchmarks/README.md compares them with XLA's
      per ResNet convolution); except 3x3 kernels where the CPU has no AVX-512 (`onednn.avx512`), which take "xla":
      there oneDNN's AVX2 kernels lose to XLA's on them (benchmarks/README.md, "A third CPU");
    - without oneDNN, "dot": 1x1 kernels on the CPU, a strided slice then one matrix product
      (N·H'·W', C_in) @ (C_in, C_out): XLA's CPU dot kernels beat its convolution kernels on these (about half of
      ResNet-50's FLOPs).
    """
    backend = backend or jax.default_backend()
    if backend != "cpu":
        return "xla"
    one_by_one = tuple(kernel_hw) == (1, 1)
    if not one_by_one and math.prod(out_hw) <= _PATCHES_MAX_OUTPUT_PIXELS:
        return "patches"
    if onednn.runs(dtype):
        return "xla" if tuple(kernel_hw) == (3, 3) and not onednn.avx512() else "onednn"
    return "dot" if one_by_one else "xla"


@jax.custom_vjp
def _contract_channels(x, matrix):
    """(N, H, W, K) x (K, C) -> (N, H, W, C) as one (N·H·W, K) @ (K, C) product.

    The backward pass is written out as two more 2-D products, dx = dy @ matrixᵀ and dmatrix = xᵀ @ dy (one
    dot_general contracting the N·H·W rows of both): autodiff's own transposes of a 4-D dot_general made XLA's CPU
    backend materialise a transposed copy of dy, fused into batch norm's backward, for every weight gradient (what that
    cost the train step: benchmarks/README.md)."""
    return _matmul_rows(x, matrix)


def _matmul_rows(x, matrix):
    rows = x.reshape(-1, x.shape[-1])
    return jax.lax.dot_general(rows, matrix, (((1,), (0,)), ((), ()))).reshape(*x.shape[:-1], matrix.shape[1])


def _contract_channels_fwd(x, matrix):
    return _matmul_rows(x, matrix), (x, matrix)


def _contract_channels_bwd(residuals, dy):
    x, matrix = residuals
    dy_rows = dy.reshape(-1, dy.shape[-1])
    dx = jax.lax.dot_general(dy_rows, matrix, (((1,), (1,)), ((), ()))).reshape(x.shape)
    dmatrix = jax.lax.dot_general(x.reshape(-1, x.shape[-1]), dy_rows, (((0,), (0,)), ((), ())))
    return dx, dmatrix.astype(matrix.dtype)


_contract_channels.defvjp(_contract_channels_fwd, _contract_channels_bwd)


def _conv_dot(x, weight, stride: int, padding: int):
    """1x1 convolution as slice + matmul."""
    return _contract_channels(strided_pixels(x, stride, padding), weight[0, 0])


def taps_reading_input(size: int, kernel: int, stride: int, padding: int) -> list[int]:
    """The kernel offsets along one axis (input `size`, zero `padding` on each side) at which some output window
    reads an input row rather than padding only. The others multiply zeros at every output: a 3x3 kernel over a 1x1
    map with padding 1 reads the input through its centre tap alone."""
    out = conv_output_hw((size, 1), (kernel, 1), stride=stride, padding=padding)[0]
    return [i for i in range(kernel) if any(padding <= i + stride * t < padding + size for t in range(out))]


def _conv_patches(x, weight, stride: int, padding: int):
    """Convolution as the shifted, strided slices of the padded input side by side (channels minor, the order of an
    HWIO kernel reshaped to (taps·C_in, C_out)) times that matrix, over the taps that read the input
    (`taps_reading_input`): the others add exact zeros. Slices, not conv_general_dilated_patches, which XLA computes
    as a convolution itself."""
    kh, kw, cin, cout = weight.shape
    n, h, w, _ = x.shape
    ho, wo = conv_output_hw((h, w), (kh, kw), stride=stride, padding=padding)
    rows, cols = taps_reading_input(h, kh, stride, padding), taps_reading_input(w, kw, stride, padding)
    if not rows or not cols:  # every window lies in the padding
        return jnp.zeros((n, ho, wo, cout), x.dtype)
    x = pad_hw(x, padding)
    span_h, span_w = stride * (ho - 1) + 1, stride * (wo - 1) + 1
    columns = [x[:, i : i + span_h : stride, j : j + span_w : stride, :] for i in rows for j in cols]
    patches = columns[0] if len(columns) == 1 else jnp.concatenate(columns, axis=-1)
    read = weight[np.asarray(rows)][:, np.asarray(cols)]
    return _contract_channels(patches, read.reshape(len(rows) * len(cols) * cin, cout))


def conv2d(x, weight, *, stride: int = 1, padding: int = 0, impl: str | None = None):
    """x: (N, H, W, C_in), weight: (kH, kW, C_in, C_out) -> (N, H', W', C_out); zero padding on each side as torch.

    impl: one of CONV_IMPLS ("dot": 1x1 kernels only; "onednn": float32 or bfloat16); None picks `conv_impl(...)`
    for the default backend. All give the same values up to float rounding (tests/test_speed_paths.py,
    tests/test_onednn.py).

    "onednn" with a 1x1 kernel and stride > 1 hands oneDNN a unit-stride convolution of the strided pixels (whose
    gradient is then XLA's): oneDNN's own strided 1x1 weight gradient (its "reduce to unit stride" workspace) writes
    past that workspace when C_in is below its channel block (16 with AVX-512, 8 with AVX2) and corrupts the heap
    (oneDNN issue #6035, open; on 2.6.3 here with AVX-512 and 2-8 threads: C_in 1-15, in a sweep of maps up to 17 px
    the even square ones), so pcjax.onednn's handlers refuse that geometry outright. Its cost: benchmarks/README.md,
    "Where the time goes"."""
    kh, kw, _, _ = weight.shape
    weight = weight.astype(x.dtype)
    if impl is None:
        out_hw = conv_output_hw(x.shape[1:3], (kh, kw), stride=stride, padding=padding)
        impl = "xla" if x.size == 0 else conv_impl((kh, kw), out_hw, dtype=x.dtype)
    if impl == "onednn":
        if x.dtype not in onednn.DTYPES:
            raise ValueError(f"conv2d impl 'onednn' takes float32 or bfloat16, not {x.dtype}")
        if (kh, kw) == (1, 1) and stride > 1:  # pcjax.onednn refuses these (see above)
            return onednn.conv2d(strided_pixels(x, stride, padding), weight, 1, 0)
        return onednn.conv2d(x, weight, stride, padding)
    if impl == "dot":
        if (kh, kw) != (1, 1):
            raise ValueError(f"conv2d impl 'dot' takes 1x1 kernels, not {kh}x{kw}")
        return _conv_dot(x, weight, stride, padding)
    if impl == "patches":
        return _conv_patches(x, weight, stride, padding)
    if impl != "xla":
        raise ValueError(f"unknown conv2d impl {impl!r}; expected one of {CONV_IMPLS}")
    if _single_output_with_unread_padding(x.shape[1:3], (kh, kw), stride, padding):
        x, padding = pad_hw(x, padding), 0
    pads = ((padding, padding), (padding, padding))
    return jax.lax.conv_general_dilated(x, weight, (stride, stride), pads, dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _single_output_with_unread_padding(hw, kernel_hw, stride: int, padding: int) -> bool:
    """Whether an axis has one output position and trailing padded rows that no window reads. There (an input of 1,
    a kernel of 2, stride 2, padding 1) XLA's algebraic simplifier aborts the process while compiling the gradient
    of a padded convolution (jaxlib 0.10.2: "Window dimensions do not match RHS shape"; the only one of 190
    geometries with kernels 2-5, strides 2-3, paddings 0-k and inputs 1-6 that did), so conv2d pads the input
    itself first: the same values."""
    spans = [n + 2 * padding - k for n, k in zip(hw, kernel_hw, strict=True)]
    return padding > 0 and any(span // stride == 0 and span % stride for span in spans)


def batch_norm_init(num_features: int):
    """BatchNorm with weight 1, bias 0, running mean 0, running variance 1. Returns (params, state)."""
    params = {"weight": jnp.ones((num_features,), jnp.float32), "bias": jnp.zeros((num_features,), jnp.float32)}
    state = {
        "running_mean": jnp.zeros((num_features,), jnp.float32),
        "running_var": jnp.ones((num_features,), jnp.float32),
        "num_batches_tracked": jnp.zeros((), jnp.int32),
    }
    return params, state


def _global_mean(x, axes, axis_name):
    """Mean over `axes` of x, averaged across pmap devices when axis_name is set (equal per-device sizes)."""
    mean = jnp.mean(x, axis=axes)
    return mean if axis_name is None else jax.lax.pmean(mean, axis_name)


def batch_norm(params, state, x, *, train: bool, axis_name=None, momentum: float = BN_MOMENTUM, eps: float = BN_EPS):
    """torch BatchNorm1d/2d on the last axis of x: (N, C) or (N, H, W, C) -> same shape, new_state.

    Train mode normalises with the biased batch variance and updates the running variance with the unbiased one;
    with `axis_name` the statistics are those of the global batch across pmap devices. Statistics and the
    normalisation in float32 (float64 for float64 inputs), the result in x's dtype: for bfloat16 activations, as
    torch's batch norm on bfloat16 inputs, and so the gradients of weight and bias are sums in float32 (in bfloat16
    they drifted the bf16 step's gradient further from the float32 one than torch autocast's: tests/test_train_step.py).
    """
    weight, bias = params["weight"], params["bias"]
    if not train:
        mean, var = state["running_mean"], state["running_var"]
        new_state = state
    else:
        axes = tuple(range(x.ndim - 1))
        xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
        mean = _global_mean(xf, axes, axis_name)
        var = _global_mean(jnp.square(xf - mean), axes, axis_name)
        count = math.prod(x.shape[:-1]) * (1 if axis_name is None else jax.lax.psum(1, axis_name))
        unbiased = var * (count / max(count - 1, 1))
        new_state = {
            "running_mean": (1 - momentum) * state["running_mean"] + momentum * jax.lax.stop_gradient(mean),
            "running_var": (1 - momentum) * state["running_var"] + momentum * jax.lax.stop_gradient(unbiased),
            "num_batches_tracked": state["num_batches_tracked"] + 1,
        }
    scale = weight * jax.lax.rsqrt(var + eps)
    shift = bias - mean * scale
    wide = jnp.promote_types(x.dtype, jnp.float32)
    return (x.astype(wide) * scale + shift).astype(x.dtype), new_state


def linear_init(key, in_features: int, out_features: int):
    """Linear layer with torch's default initialisation U(-1/sqrt(in), 1/sqrt(in)). Returns (params, state)."""
    wkey, bkey = jax.random.split(key)
    bound = 1.0 / math.sqrt(in_features)
    params = {
        "weight": jax.random.uniform(wkey, (in_features, out_features), jnp.float32, -bound, bound),
        "bias": jax.random.uniform(bkey, (out_features,), jnp.float32, -bound, bound),
    }
    return params, {}


def linear(params, x):
    """x: (N, in_features) -> (N, out_features)."""
    return x @ params["weight"].astype(x.dtype) + params["bias"].astype(x.dtype)


def relu(x):
    """max(x, 0) with derivative 0 at 0, as torch (jnp.maximum would give 1/2 there)."""
    return jax.nn.relu(x)


def max_pool_3x3_s2(x, *, impl: str | None = None):
    """torch MaxPool2d(3, stride=2, padding=1) on NHWC: padding never wins the max; the gradient goes to the first
    maximum of each window in row-major order, as torch's (and XLA's select-and-scatter).

    impl: "xla" (reduce_window and its autodiff: a select-and-scatter, which XLA's CPU backend expands into a
    scatter over iotas of the whole padded input; its cost: benchmarks/README.md) or "masks" (the same
    gradient as nine masked, interior-padded copies of the output gradient, summed in one fusion); None: "masks"
    on the CPU, "xla" elsewhere (tests/test_nn.py checks they agree, ties included)."""
    if impl is None:
        impl = "masks" if jax.default_backend() == "cpu" else "xla"
    if impl == "masks":
        return _max_pool_by_masks(x)
    if impl != "xla":
        raise ValueError(f"unknown max-pool impl {impl!r}; expected 'xla' or 'masks'")
    return _max_pool_window(x)


_POOL_PADDING = ((0, 0), (1, 1), (1, 1), (0, 0))


def _max_pool_window(x):
    # A Python-scalar init lets lax recognise the max monoid (reduce_window_max), which is differentiable;
    # an array init makes a generic reduce_window that reverse-mode autodiff rejects.
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), _POOL_PADDING)


@jax.custom_vjp
def _max_pool_by_masks(x):
    return _max_pool_window(x)


def _max_pool_by_masks_fwd(x):
    y = _max_pool_window(x)
    return y, (x, y)


def _max_pool_by_masks_bwd(residuals, dy):
    """dx: each output gradient added at the first input of its 3x3 window (row-major) that equals the output."""
    x, y = residuals
    padded = jnp.pad(x, _POOL_PADDING, constant_values=-jnp.inf)
    (_, hp, wp, _), (_, ho, wo, _) = padded.shape, y.shape
    span_h, span_w = 2 * (ho - 1) + 1, 2 * (wo - 1) + 1
    taken = jnp.zeros(y.shape, bool)
    dx = jnp.zeros(padded.shape, dy.dtype)
    zero = jnp.zeros((), dy.dtype)
    for i in range(3):
        for j in range(3):
            hit = (padded[:, i : i + span_h : 2, j : j + span_w : 2, :] == y) & ~taken
            taken = taken | hit
            spread = ((0, 0, 0), (i, hp - i - span_h, 1), (j, wp - j - span_w, 1), (0, 0, 0))
            dx = dx + jax.lax.pad(jnp.where(hit, dy, zero), zero, spread)
    return (dx[:, 1:-1, 1:-1, :],)


_max_pool_by_masks.defvjp(_max_pool_by_masks_fwd, _max_pool_by_masks_bwd)


def global_avg_pool(x):
    """(N, H, W, C) -> (N, C), as torch AdaptiveAvgPool2d(1) + flatten."""
    return jnp.mean(x, axis=(1, 2))
