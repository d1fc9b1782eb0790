"""Errors the science raises that other layers act on; no torch here, so the dispatcher can
recognise them without loading it."""

from __future__ import annotations


class Diverged(RuntimeError):
    """A loss became NaN or inf; training stops and the run gets no score.

    Deterministic under the run's seed, so retrying it would diverge again: the dispatcher
    fails such a run at once instead of spending its attempts.
    """

    def __init__(self, step: int) -> None:
        super().__init__(f"diverged at step {step}")
        self.step = step

    def __reduce__(self) -> tuple[type[Diverged], tuple[int]]:
        # keep the step across pickling (Ray ships exceptions between processes)
        return (Diverged, (self.step,))
