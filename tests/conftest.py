"""Shared set-up: the signal dispositions every test's children start with, and the hypothesis profiles.

Hypothesis profiles (choose with the environment variable HYPOTHESIS_PROFILE):
  ci    (default) bounded: 50 examples, 30 steps per state-machine run, fixed seed
  dev   the same bounds, random seeds (finds new examples on every run)
  long  many examples and longer state-machine runs, for a nightly or pre-release run
"""

from __future__ import annotations

import os
import signal

from hypothesis import HealthCheck, settings

# A background job of a non-interactive shell (`nohup python -m pytest &`) starts with SIGINT ignored, and an
# ignored signal stays ignored across exec: every run a test started would then be deaf to the Ctrl-C it sends.
# A handled signal is reset to its default in a child, so the suite handles SIGINT (and SIGTERM) as Python does
# by default, whatever it was started with; pytest-xdist's workers import this file too.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

# One thread per test process for torch's kernels (before any test imports torch; its children inherit it): the
# workers (one per core) already fill the machine, and torch's default of a thread per core in each of them
# oversubscribes it (the fast tier took 12% longer so). Runs set their own threads (Config.torch_threads, 1), so
# this changes what the tests of Stable-Baselines3 and the benchmarks see, not what any assertion is about.
os.environ.setdefault("OMP_NUM_THREADS", "1")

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
