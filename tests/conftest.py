"""Test session setup: two simulated CPU devices so pmap tests can run on one host, and Hypothesis profiles.

Profiles (HYPOTHESIS_PROFILE, else "ci" when CI is set, else "default"):
- ci: derandomized (the same examples on every clone and every run), no example database; `make test` uses it.
- explore: random examples, EXPLORE_FACTOR times as many (tests/support/examples.py); `make test-explore`.
"""

import os

from hypothesis import settings

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

settings.register_profile("ci", derandomize=True, database=None, print_blob=True, deadline=None)
settings.register_profile("explore", derandomize=False, max_examples=2000, print_blob=True, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "default"))
