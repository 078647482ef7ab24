"""A rate over a sliding window of time, for progress lines, ETAs and the
actors' reported steps/s."""

from __future__ import annotations

from collections import deque


class RecentRate:
    """Counts per second over the last `window_s` seconds, or over the last
    `bursts` increases of the count where those reach further back.

    Work comes in bursts (an actor's 32-64-step batches; a learner-throttled
    actor flies one, then waits for credit, sometimes longer than the
    window): a rate over a fixed window jumps between 0 and twice the truth
    when a burst or none falls inside it. Reaching back over at least
    `bursts` increases, it stays near the truth; nothing older than
    `bursts` windows counts, so a count that stopped reads 0 after that."""

    def __init__(self, window_s: float = 300.0, bursts: int = 4):
        self.window_s, self.bursts = window_s, bursts
        self.samples: deque[tuple[float, float]] = deque()  # (time, count) where the count changed
        self.now = float("-inf")

    def add(self, t: float, count: float) -> float:
        """Record the cumulative `count` at time `t`; the rate (0.0 until
        time has passed since the first sample)."""
        self.now = t
        if not self.samples or count != self.samples[-1][1]:
            self.samples.append((t, count))
        # the oldest goes while the rest still span the window and hold `bursts` increases
        while len(self.samples) > self.bursts + 1 and t - self.samples[1][0] >= self.window_s:
            self.samples.popleft()
        while len(self.samples) > 1 and t - self.samples[0][0] > self.bursts * self.window_s:
            self.samples.popleft()
        t0, s0 = self.samples[0]
        return (self.samples[-1][1] - s0) / (t - t0) if t > t0 else 0.0

    @property
    def known(self) -> bool:
        """Time has passed since the first sample: the rate means something."""
        return bool(self.samples) and self.now > self.samples[0][0]
