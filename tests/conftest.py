"""Shared set-up for the buffer tests: the hypothesis profiles.

Hypothesis profiles (choose with the environment variable HYPOTHESIS_PROFILE):
  ci    (default) bounded: 50 examples, 30 steps per state-machine run, fixed seed
  dev   the same bounds, random seeds (finds new examples on every run)
  long  many examples and longer state-machine runs, for a nightly or pre-release run
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

# Long state-machine programs are big inputs by nature; that is not a problem here.
SUPPRESSED = [HealthCheck.too_slow, HealthCheck.large_base_example, HealthCheck.data_too_large]

settings.register_profile(
    "ci",
    max_examples=50,
    stateful_step_count=30,
    deadline=None,
    derandomize=True,
    print_blob=True,
    suppress_health_check=SUPPRESSED,
)
settings.register_profile(
    "dev",
    max_examples=50,
    stateful_step_count=30,
    deadline=None,
    print_blob=True,
    suppress_health_check=SUPPRESSED,
)
settings.register_profile(
    "long",
    max_examples=2000,
    stateful_step_count=100,
    deadline=None,
    print_blob=True,
    suppress_health_check=SUPPRESSED,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
