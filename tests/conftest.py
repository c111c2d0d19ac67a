"""Test session setup: two simulated CPU devices so pmap tests can run on one host, Hypothesis profiles, and the
fixtures that several test files share.

Profiles (HYPOTHESIS_PROFILE, else "ci" when CI is set, else "default"):
- ci: derandomized (the same examples on every clone and every run), no example database; `make test` uses it.
- explore: random examples, EXPLORE_FACTOR times as many (tests/support/examples.py); `make test-explore`.
"""

import os

import pytest
from hypothesis import settings

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

settings.register_profile("ci", derandomize=True, database=None, print_blob=True, deadline=None)
settings.register_profile("explore", derandomize=False, max_examples=2000, print_blob=True, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "default"))


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """(path, params, state) of a random ResNet-18 with random batch-norm statistics, saved with image_size 32 (the
    tests of pcjax.mcap; tests/test_evaluate.py has its own `weights`)."""
    import jax
    import numpy as np

    from pcjax import evaluation, model

    params, state = model.init(jax.random.key(3), "resnet18")
    rng = np.random.default_rng(0)
    state = jax.tree.map(lambda x: np.abs(rng.normal(1.0, 0.3, np.shape(x))).astype(np.asarray(x).dtype), state)
    path = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    model.save(path, params, state, metadata={"image_size": "32", "source": "random"})
    params, state, info = evaluation.load_weights(str(path))
    assert info["image_size"] == 32
    return str(path), params, state


def pytest_terminal_summary(terminalreporter):
    """One line on whether the oneDNN extension ran (shown under -q as well): its version, or why not and how many
    tests that need it were skipped (their skip reason starts with conv_checks.ONEDNN_SKIP_PREFIX)."""
    from pcjax import onednn
    from tests.support.conv_checks import ONEDNN_SKIP_PREFIX

    try:
        status = onednn.status()
    except onednn.OneDNNUnavailable as error:  # PCJAX_ONEDNN=1: the tests that needed it failed
        terminalreporter.write_line(f"oneDNN: required but unavailable: {error}", red=True)
        return
    if status["enabled"]:
        dtypes = " and ".join(status["dtypes"])
        no_bf16 = "" if onednn.bf16_kernels() else "; none in bfloat16 for this CPU (AVX2 only): those tests skipped"
        terminalreporter.write_line(
            f"oneDNN: {status['version']} ({status['library']}), {dtypes} convolutions{no_bf16}"
        )
        return
    skipped = [r for r in terminalreporter.stats.get("skipped", []) if ONEDNN_SKIP_PREFIX in str(r.longrepr)]
    terminalreporter.write_line(
        f"oneDNN: not used ({status['reason']}); {len(skipped)} tests that need it skipped", yellow=bool(skipped)
    )
