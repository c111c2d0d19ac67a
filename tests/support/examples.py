"""Example counts of the property tests, scaled by the Hypothesis profile that tests/conftest.py loads."""

import os

EXPLORE_FACTOR = 20


def examples(n: int) -> int:
    """max_examples for a property test: n (profiles "ci" and "default"), EXPLORE_FACTOR·n under "explore"."""
    return n * EXPLORE_FACTOR if os.environ.get("HYPOTHESIS_PROFILE") == "explore" else n
