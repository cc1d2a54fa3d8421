"""The rate limiter between actors and learner: samples per inserted transition, as Reverb's SampleToInsertRatio.

Reverb's limiter tracks ``error = (inserts - min_size) * samples_per_insert -
samples`` and blocks sampling while the error is too low and inserting while it
is too high. Here the learner waits below the minimum size and whenever one
more batch would take it past the ratio, so a slow data stream is never
overfitted; the actors wait while they are more than ``tolerance`` transitions
ahead (Reverb's ``error_buffer`` is this tolerance times samples_per_insert).
Without a tolerance the actors never wait, as in Ape-X (a plant's control loop
runs at its own rate).

Plain bookkeeping: the driver, which both launches the actors' work and runs
the learner, consults it; nothing here waits or talks to Ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SampleToInsertRatio"]


@dataclass
class SampleToInsertRatio:
    """Counts inserts and samples, and says who may go on.

    With samples_per_insert = batch_size / replay_period and min_size =
    learning_starts this lets the learner do exactly the updates the
    single-process loop would do after the same number of steps.
    """

    samples_per_insert: float
    min_size: int
    tolerance: float | None = None
    inserts: int = 0
    samples: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.samples_per_insert) and self.samples_per_insert > 0):
            raise ValueError(f"samples_per_insert must be positive, got {self.samples_per_insert!r}")
        if self.min_size < 1:
            raise ValueError(f"min_size must be at least 1, got {self.min_size}")

    def can_sample(self, pending: int = 0) -> bool:
        """Whether the learner may draw its next batch: the replay has min_size transitions, and the samples used
        so far, with ``pending`` more drawn ahead, have not used up the inserts beyond it."""
        beyond = self.inserts - self.min_size
        return beyond >= 0 and self.samples + pending <= beyond * self.samples_per_insert

    def batches_allowed(self, batch_size: int, pending: int = 0, most: int = 1) -> int:
        """How many batches of ``batch_size`` the learner may draw now, up to ``most``, beyond ``pending`` samples
        drawn ahead: each must pass can_sample. Drawing fewer than ``most`` when only those fit keeps a learner that
        prefetches from waiting for a lead that actors held by a tolerance never build."""
        beyond = self.inserts - self.min_size
        if beyond < 0:
            return 0
        room = beyond * self.samples_per_insert - self.samples - pending
        return 0 if room < 0 else min(most, int(room // batch_size) + 1)

    def can_insert(self, count: int, in_flight: int = 0) -> bool:
        """Whether actors may collect ``count`` more transitions while ``in_flight`` are collected already."""
        if self.tolerance is None:
            return True
        return self.lead(self.inserts + in_flight + count) <= self.tolerance

    def lead(self, inserts: int | None = None) -> float:
        """How many transitions the actors are ahead of the learner (negative: behind); 0 before min_size."""
        inserts = self.inserts if inserts is None else inserts
        if inserts < self.min_size:
            return 0.0
        return (inserts - self.min_size) - self.samples / self.samples_per_insert

    def outrun(self, share: float = 0.25) -> bool:
        """Whether free actors (no tolerance) have left the learner below ``share`` of its target ratio."""
        return self.tolerance is None and self.achieved() < share * self.samples_per_insert

    def achieved(self) -> float:
        """Samples per transition inserted beyond min_size so far (nan before)."""
        beyond = self.inserts - self.min_size
        return self.samples / beyond if beyond > 0 else math.nan
