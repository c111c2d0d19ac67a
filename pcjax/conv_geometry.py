"""Convolution geometry shared by pcjax.nn and pcjax.onednn: output sizes, zero padding, the pixels a strided 1x1
kernel reads. Activations NHWC; padding symmetric and in pixels, as torch."""

import jax.numpy as jnp


def conv_output_hw(hw, kernel_hw, *, stride: int = 1, padding: int = 0):
    """Output (H', W') of a convolution with symmetric zero padding, as torch."""
    return tuple((n + 2 * padding - k) // stride + 1 for n, k in zip(hw, kernel_hw, strict=True))


def pad_hw(x, padding: int):
    """x (N, H, W, C) with `padding` zero rows and columns on each side -> (N, H + 2p, W + 2p, C)."""
    return x if not padding else jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))


def strided_pixels(x, stride: int, padding: int):
    """The pixels a 1x1 convolution with `stride` and `padding` reads: x (N, H, W, C) zero-padded, then every
    stride-th row and column -> (N, H', W', C)."""
    x = pad_hw(x, padding)
    return x[:, ::stride, ::stride, :] if stride > 1 else x
