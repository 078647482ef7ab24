"""A rate over a sliding window of time, for progress lines, ETAs and the
actors' reported steps/s."""

from __future__ import annotations

from collections import deque


class RecentRate:
    """Counts per second over the last `window_s` seconds. Work that comes in
    bursts (an actor's 32-64-step batches, a learner-throttled actor waiting
    for credit) makes a rate over the few seconds between two reports jump
    between 0 and twice the truth; over the window it is steady."""

    def __init__(self, window_s: float = 300.0):
        self.window_s = window_s
        self.samples: deque[tuple[float, float]] = deque()

    def add(self, t: float, count: float) -> float:
        """Record the cumulative `count` at time `t`; the rate over the window
        (0.0 until two samples lie apart in time)."""
        self.samples.append((t, count))
        while len(self.samples) > 2 and t - self.samples[1][0] >= self.window_s:
            self.samples.popleft()
        (t0, s0), (t1, s1) = self.samples[0], self.samples[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    @property
    def known(self) -> bool:
        """Two samples lie apart in time: the rate means something."""
        return self.samples[-1][0] > self.samples[0][0] if self.samples else False
