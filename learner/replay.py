"""Master and sub replay buffers that store every frame once.

Why it looks like this (docs/references.md, "DrQ-v2": its replay leaked, and stacking
frames multiplies RAM by T x 2):
- `FrameStore` keeps each observation once: a uint8 frame, the float32 state
  and a pointer to the previous observation of the same episode (itself at an
  episode start). A T-frame window is gathered by following the pointers, so
  a window never crosses an episode start (the first frame repeats) and
  observations of different actors may interleave freely.
- `TransitionRing`s hold only indices into the store plus action, reward and
  the terminated / truncated flags, kept apart: a crash or an arrival ends
  the return, a timeout does not (the target still bootstraps from s').
- Each sub-policy has its own ring (it learns from the transitions it made);
  the master's ring holds segments of N steps with their summed reward
  (Eq. 8). One store serves them all, sized so the oldest transition any ring
  can hold still has its frames.
- The whole replay travels with a run's newest checkpoint (`replay.npz`,
  plain arrays, no pickle), so a run resumed in the next session learns on
  the same data instead of refilling an empty replay.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.observation import STATE_SIZE

REPLAY_FILE = "replay.npz"


class _Saved:
    """Save/restore of a store or ring: its `_ARRAYS` (first min(counter,
    capacity) slots) and its `_COUNTER` (items ever added)."""

    _ARRAYS: tuple[str, ...] = ()
    _COUNTER = ""
    capacity: int

    def arrays(self) -> dict[str, np.ndarray]:
        count = getattr(self, self._COUNTER)
        n = min(count, self.capacity)
        return {**{name: getattr(self, name)[:n] for name in self._ARRAYS}, self._COUNTER: np.array(count)}

    def restore(self, arrays: dict[str, np.ndarray], what: str) -> None:
        """Refuses a missing key, another dtype or element shape, or a wrong length."""
        count = int(arrays.get(self._COUNTER, -1))
        if count < 0:
            raise ValueError(f"{what}: no valid {self._COUNTER!r}")
        n = min(count, self.capacity)
        for name in self._ARRAYS:
            mine, saved = getattr(self, name), arrays.get(name)
            if saved is None:
                raise ValueError(f"{what}: no {name!r} array")
            if saved.dtype != mine.dtype or saved.shape != (n, *mine.shape[1:]):
                raise ValueError(f"{what}: {name!r} is {saved.dtype}{list(saved.shape)}, this configuration "
                                 f"needs {mine.dtype}{[n, *mine.shape[1:]]}")
        for name in self._ARRAYS:
            getattr(self, name)[:n] = arrays[name]
        setattr(self, self._COUNTER, count)


class FrameStore(_Saved):
    _ARRAYS, _COUNTER = ("frames", "states", "prev"), "count"

    def __init__(self, capacity: int, height: int, width: int):
        self.capacity = capacity
        self.frames = np.zeros((capacity, height, width), np.uint8)
        self.states = np.zeros((capacity, STATE_SIZE), np.float32)
        self.prev = np.zeros(capacity, np.int64)
        self.count = 0  # observations ever added; an index is this counter's value

    def add(self, frame: np.ndarray, state: np.ndarray, prev: int | None) -> int:
        """Store one observation; `prev` is the index of the one before it in the
        same episode, None at an episode start. Returns its index."""
        i, slot = self.count, self.count % self.capacity
        if prev is not None and not self.count - self.capacity < prev < i:
            raise ValueError(f"previous observation {prev} is not in the store")
        self.frames[slot] = frame
        self.states[slot] = state
        self.prev[slot] = i if prev is None else prev
        self.count += 1
        return i

    def chain(self, idx: np.ndarray, frames: int) -> np.ndarray:
        """(B, T) indices of each window, oldest first."""
        links = [np.asarray(idx, np.int64)]
        for _ in range(frames - 1):
            links.append(self.prev[links[-1] % self.capacity])
        return np.stack(links[::-1], axis=1)

    def retained(self, idx: np.ndarray) -> np.ndarray:
        return (idx >= self.count - self.capacity) & (idx < self.count)

    def windows(self, idx: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
        """uint8 frames (B, T, H, W) and states (B, STATE_SIZE) of the windows ending at idx."""
        c = self.chain(idx, frames)
        return self.frames[c % self.capacity], self.states[np.asarray(idx) % self.capacity]

    @property
    def nbytes(self) -> int:
        return self.frames.nbytes + self.states.nbytes + self.prev.nbytes


class TransitionRing(_Saved):
    """The newest `capacity` transitions (s, a, r, s', terminated, truncated, steps)."""

    def __init__(self, capacity: int, discrete: bool):
        self.capacity = capacity
        self.obs = np.zeros(capacity, np.int64)
        self.next_obs = np.zeros(capacity, np.int64)
        self.oldest = np.zeros(capacity, np.int64)  # oldest frame the two windows need
        self.action = np.zeros(capacity, np.int64) if discrete else np.zeros((capacity, 1), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.truncated = np.zeros(capacity, bool)
        self.steps = np.ones(capacity, np.int16)  # env steps the transition spans (master: N)
        self.added = 0

    def add(self, obs: int, action, reward: float, next_obs: int, terminated: bool, truncated: bool,
            oldest: int, steps: int = 1) -> None:
        j = self.added % self.capacity
        self.obs[j], self.next_obs[j], self.oldest[j] = obs, next_obs, oldest
        self.action[j] = action
        self.reward[j], self.terminated[j], self.truncated[j], self.steps[j] = reward, terminated, truncated, steps
        self.added += 1

    def __len__(self) -> int:
        return min(self.added, self.capacity)

    _ARRAYS = ("obs", "next_obs", "oldest", "action", "reward", "terminated", "truncated", "steps")
    _COUNTER = "added"

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in self._ARRAYS)


@dataclass
class Batch:
    frames: torch.Tensor       # (B, T, H, W) uint8
    state: torch.Tensor        # (B, STATE_SIZE)
    action: torch.Tensor       # (B, 1) float, or (B,) int64 for the master
    reward: torch.Tensor       # (B, 1)
    next_frames: torch.Tensor
    next_state: torch.Tensor
    terminated: torch.Tensor   # (B, 1) float: 1 where the episode ended by crash or arrival
    truncated: torch.Tensor    # (B, 1) float: 1 where it was cut by the time limit
    steps: torch.Tensor        # (B, 1) float: env steps spanned


class Replay:
    """Sub rings (one per sub-policy), the master ring and their frame store."""

    def __init__(self, cfg: TrainConfig):
        self.frames = cfg.net.frames
        m = cfg.effective_m
        need = m * cfg.sub_capacity
        if cfg.algo.hierarchical:
            need = max(need, cfg.sub_steps * cfg.master_capacity)
        self.store = FrameStore(need + 1_000, cfg.height, cfg.width)
        self.sub = [TransitionRing(cfg.sub_capacity, discrete=False) for _ in range(m)]
        self.master = TransitionRing(cfg.master_capacity, discrete=True) if cfg.algo.hierarchical else None

    def add_obs(self, frame: np.ndarray, state: np.ndarray, prev: int | None) -> int:
        return self.store.add(frame, state, prev)

    def _oldest(self, obs: int) -> int:
        return int(self.store.chain(np.array([obs]), self.frames)[0, 0])

    def add_sub(self, k: int, obs: int, action: np.ndarray, reward: float, next_obs: int,
                terminated: bool, truncated: bool) -> None:
        self.sub[k].add(obs, np.asarray(action, np.float32).reshape(1), reward, next_obs, terminated,
                        truncated, self._oldest(obs))

    def add_master(self, obs: int, choice: int, reward: float, next_obs: int, terminated: bool,
                   truncated: bool, steps: int) -> None:
        assert self.master is not None
        self.master.add(obs, choice, reward, next_obs, terminated, truncated, self._oldest(obs), steps)

    def ready(self, rings: TransitionRing | list[TransitionRing], batch: int) -> bool:
        return sum(int(self._valid(r).sum()) for r in _listed(rings)) >= batch

    def _valid(self, ring: TransitionRing) -> np.ndarray:
        return self.store.retained(ring.oldest[: len(ring)])

    def sample(self, rings: TransitionRing | list[TransitionRing], batch: int, rng: np.random.Generator,
               device: torch.device | str = "cpu") -> Batch:
        """Uniform over the transitions of one ring, or of several together,
        whose frames are still stored."""
        rings = _listed(rings)
        valid = [np.flatnonzero(self._valid(r)) for r in rings]
        usable = sum(len(v) for v in valid)
        if usable < batch:
            raise ValueError(f"replay holds {usable} usable transitions, fewer than a batch of {batch}")
        if len(rings) == 1:
            ring, j = rings[0], rng.choice(valid[0], batch)
        else:
            ring, j = _concatenated(rings, valid), rng.choice(usable, batch)
        f, s = self.store.windows(ring.obs[j], self.frames)
        nf, ns = self.store.windows(ring.next_obs[j], self.frames)

        to_gpu = torch.device(device).type == "cuda"

        def t(x: np.ndarray) -> torch.Tensor:
            """On a GPU through page-locked memory, so the copy runs asynchronously."""
            tensor = torch.from_numpy(np.ascontiguousarray(x))
            return tensor.pin_memory().to(device, non_blocking=True) if to_gpu else tensor

        col = (lambda x: t(x.astype(np.float32)).unsqueeze(1))
        return Batch(frames=t(f), state=t(s), action=t(ring.action[j]), reward=col(ring.reward[j]),
                     next_frames=t(nf), next_state=t(ns), terminated=col(ring.terminated[j]),
                     truncated=col(ring.truncated[j]), steps=col(ring.steps[j]))

    def _parts(self) -> dict[str, FrameStore | TransitionRing]:
        parts: dict[str, FrameStore | TransitionRing] = {"store": self.store}
        parts.update({f"sub{k}": ring for k, ring in enumerate(self.sub)})
        if self.master is not None:
            parts["master"] = self.master
        return parts

    @property
    def nbytes(self) -> int:
        return sum(part.nbytes for part in self._parts().values())

    @property
    def transitions(self) -> int:
        return sum(len(ring) for ring in self.sub)

    def save(self, path: Path) -> None:
        """Every stored slot, uncompressed (depth frames compress poorly enough
        that the time is not worth it at a checkpoint)."""
        np.savez(path, **{f"{name}.{key}": a for name, part in self._parts().items()
                          for key, a in part.arrays().items()})

    def load(self, path: Path) -> None:
        """Fill this (empty) replay from `save`'s file; ValueError, saying what
        does not fit, for a file of another configuration or a damaged one."""
        try:
            with np.load(path, allow_pickle=False) as z:
                saved = {key: z[key] for key in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path} is unreadable: {e}") from None
        for name, part in self._parts().items():
            arrays = {key.split(".", 1)[1]: a for key, a in saved.items() if key.startswith(name + ".")}
            part.restore(arrays, name if name == "store" else f"{name} ring")

    def describe(self) -> str:
        mb = self.nbytes / 2 ** 20
        frame = self.store.frames.shape[1:]
        return (f"replay: {self.store.capacity} frames of {frame[0]}x{frame[1]} uint8, "
                f"{len(self.sub)} sub ring(s) of {self.sub[0].capacity}"
                + (f", master ring of {self.master.capacity}" if self.master else "")
                + f": {mb:.0f} MiB allocated, {bytes_per_transition(*frame):.0f} B per transition")


def _listed(rings: TransitionRing | list[TransitionRing]) -> list[TransitionRing]:
    return [rings] if isinstance(rings, TransitionRing) else list(rings)


def _concatenated(rings: list[TransitionRing], valid: list[np.ndarray]) -> TransitionRing:
    """One ring (not stored, not saved) of the `valid` transitions of `rings`, in order."""
    union = TransitionRing(0, discrete=rings[0].action.dtype == np.int64)
    for name in TransitionRing._ARRAYS:
        setattr(union, name, np.concatenate([getattr(r, name)[v] for r, v in zip(rings, valid)]))
    union.capacity = union.added = len(union.obs)
    return union


def bytes_per_transition(height: int, width: int) -> float:
    """Stored bytes one env step costs: its observation in the store (frame,
    state, predecessor pointer) plus one sub-ring record (master records are
    N times rarer and not counted)."""
    return float(FrameStore(1, height, width).nbytes + TransitionRing(1, discrete=False).nbytes)
