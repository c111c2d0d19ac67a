"""What the tests of pcjax.nn's convolution paths share (tests/test_speed_paths.py, tests/test_onednn.py): the mark
that skips a test without oneDNN, naming why (the build error, or PCJAX_ONEDNN=off), and the closeness check."""

import numpy as np
import pytest

from pcjax import onednn

ONEDNN_SKIP_PREFIX = "oneDNN extension not used"
needs_onednn = pytest.mark.skipif(not onednn.enabled(), reason=f"{ONEDNN_SKIP_PREFIX}: {onednn.status()['reason']}")
# oneDNN's bfloat16 kernels exist on AVX-512 and bf16-ISA CPUs only (onednn.bf16_kernels); not a oneDNN-missing skip
needs_onednn_bf16 = pytest.mark.skipif(
    not onednn.bf16_kernels(), reason="oneDNN has no bfloat16 convolution for this CPU (AVX2 only)"
)


def assert_close(got, want, tol):
    """Every element of got within tol of want's largest magnitude (and rtol 1e-5), compared in float64."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    scale = max(float(np.abs(want).max()), 1e-30)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=tol * scale)
