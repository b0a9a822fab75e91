"""The sample-to-insert rate limiter (Reverb's ``SampleToInsertRatio`` with ``MinSize``).

A run's updates per environment step should be a property of its configuration, not of how
fast the actors happen to be. The limiter keeps ``diff = inserts * samples_per_insert -
samples`` (samples are sampled *transitions*: a batch of 32 is 32 samples) inside
``[min_diff, max_diff]`` with

    min_diff = min_size * samples_per_insert - error_buffer
    max_diff = min_size * samples_per_insert + error_buffer

* **Sampling** is allowed only when the buffer holds ``min_size`` transitions and taking the
  batch keeps ``diff >= min_diff``: a learner faster than its actors waits for data.
* **Inserting** is allowed while ``diff <= max_diff``: actors faster than the learner wait
  for it. Actors live in other processes, so the replay server publishes the allowance as a
  *credit* (inserts still allowed now) and actors hold back while theirs is used up.

``error_buffer`` is the slack that keeps both sides from alternating step by step; it must
also absorb the chunks in flight from several actors. An actor that ignores its credit is not
obeyed: inserts more than ``OVER_CREDIT_SLACK`` error buffers past the allowance are refused
(``over_credit``), so no sender can outrun the ratio the run's configuration promises by more
than a constant. The slack is wide because honest actors overshoot a little: each takes its
share of the credit in *steps* and, with hindsight relabelling, inserts up to 1 + her_goals
transitions a step, until the next ``flow`` message.
"""
from __future__ import annotations

import math

OVER_CREDIT_SLACK = 4  # error buffers of inserts past the allowance before a sender is refused


class SampleToInsertRatio:
    def __init__(self, samples_per_insert: float, min_size: int, error_buffer: float):
        if samples_per_insert <= 0:
            raise ValueError(f"samples_per_insert must be > 0, got {samples_per_insert}")
        if min_size < 1:
            raise ValueError(f"min_size must be >= 1, got {min_size}")
        if error_buffer < samples_per_insert:
            raise ValueError(
                f"error_buffer ({error_buffer}) must be at least samples_per_insert "
                f"({samples_per_insert}), or inserts and samples would block each other"
            )
        self.samples_per_insert = samples_per_insert
        self.min_size = min_size
        self.error_buffer = error_buffer
        self.min_diff = min_size * samples_per_insert - error_buffer
        self.max_diff = min_size * samples_per_insert + error_buffer
        self.inserts = 0
        self.samples = 0

    @property
    def diff(self) -> float:
        return self.inserts * self.samples_per_insert - self.samples

    def can_sample(self, n: int, size: int) -> tuple[bool, str]:
        """Whether ``n`` transitions may be sampled from a buffer holding ``size``."""
        if size < self.min_size:
            return False, "min_size"
        if self.diff - n < self.min_diff:
            return False, "rate_limited"
        return True, ""

    def insert_credit(self) -> int:
        """How many more transitions may be inserted right now."""
        allowed_total = math.floor((self.max_diff + self.samples) / self.samples_per_insert)
        return max(0, allowed_total - self.inserts)

    def over_credit(self, n: int) -> bool:
        """Whether inserting ``n`` transitions now would take the inserts past the allowance by
        more than the slack honest actors need (``OVER_CREDIT_SLACK`` error buffers)."""
        allowed_total = (self.max_diff + self.samples) / self.samples_per_insert
        return self.inserts + n - allowed_total > OVER_CREDIT_SLACK * self.error_buffer / self.samples_per_insert

    def record_insert(self, n: int) -> None:
        self.inserts += n

    def record_sample(self, n: int) -> None:
        self.samples += n
