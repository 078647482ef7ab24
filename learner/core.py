"""The whole learning state of a run: M sub-learners, the master learner, the
replay and the counters, with checkpoint save/load. The serial loop and the
distributed learner both drive this object; in the distributed learner one
thread inserts, one updates the sub-policies and one the master, so replay
access goes through `lock` (held for inserting, sampling and saving the
replay, not for the gradient step), and whatever reads the master's
parameters from another thread (`finite`, `save`, the learner's weights)
holds `master_lock`, which each master update holds: a copy taken while an
optimiser step changes the parameters in place mixes old and new values,
and `torch.isfinite` on a tensor being changed can report non-finite values
that were never there (docs/performance.md, "The master's update thread").

An update whose loss or gradient is not finite or explodes is skipped
(`updates.BadUpdate`) and counted in `skipped`; `MAX_BAD_STREAK` of them in
a row raise `TrainingDiverged`, and weights that are not finite are never
checkpointed (nor published: the learner asks `finite()` first)."""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import Agent
from navctl.common.algorithm.config import TrainConfig
from navctl.learner.replay import REPLAY_FILE, Replay
from navctl.learner.updates import BadUpdate, MasterLearner, SubLearner

MAX_BAD_STREAK = 100  # skipped updates in a row that end training


class TrainingDiverged(RuntimeError):
    """Training cannot go on: updates keep failing, or the weights are not finite."""


@dataclass
class Counters:
    env_steps: int = 0
    episodes: int = 0
    version: int = 0  # bumped whenever acting weights change (one per sub-policy update)
    sub_updates: list[int] = field(default_factory=list)
    master_updates: int = 0


class HTARADrQ:
    def __init__(self, cfg: TrainConfig, seed: int = 0, device: torch.device | str = "cpu"):
        cfg.validate()
        self.cfg, self.device = cfg, device
        torch.manual_seed(seed)
        self.subs = [SubLearner(cfg, device) for _ in range(cfg.effective_m)]
        self.master = MasterLearner(cfg, device) if cfg.algo.hierarchical else None
        self.replay = Replay(cfg)
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        self.counters = Counters(sub_updates=[0] * cfg.effective_m)
        self.lock = threading.Lock()
        self.master_lock = threading.RLock()
        self._tally = threading.Lock()  # skipped and bad_streak, counted by both update threads
        self.skipped = 0        # updates skipped (BadUpdate) in this process
        self.bad_streak = 0

    def make_agent(self, seed: int) -> Agent:
        """An agent acting with this learner's own networks (serial training)."""
        return Agent(self.cfg, [s.policy for s in self.subs], self.master.net if self.master else None,
                     seed=seed, device=self.device)

    def epsilon(self) -> float:
        """Master exploration after the seed phase: linear decay."""
        cfg = self.cfg
        t = max(0, self.counters.env_steps - cfg.seed_steps) / max(1, cfg.eps_decay_steps)
        return cfg.eps_start + (cfg.eps_end - cfg.eps_start) * min(1.0, t)

    def data_shares(self) -> dict[str, list[int]]:
        """For a train record: the transitions each sub-policy has flown (its
        ring's count), so a run shows how its master shared out the data."""
        return {"sub_transitions": [ring.added for ring in self.replay.sub]} if self.master is not None else {}

    def sub_for_update(self, flew: int) -> int:
        """The sub-policy an env step's update goes to in the serial loop: the
        one that flew it (Algorithm 1), or with `shared_sub_replay` the one
        with the fewest updates, so each gets an M-th of them."""
        return int(np.argmin(self.counters.sub_updates)) if self.cfg.shared_sub_replay else flew

    def update_order(self, inserted: np.ndarray, done: np.ndarray) -> np.ndarray:
        """The distributed trainer's sub-policies, furthest behind first:
        each owes `replay_ratio` updates per transition it flew (`inserted`),
        or with `shared_sub_replay` per M-th of all transitions; `done` are
        the updates made against them."""
        owed = np.full(len(inserted), np.sum(inserted) / len(inserted)) if self.cfg.shared_sub_replay \
            else np.asarray(inserted, float)
        return np.argsort(-(owed * self.cfg.replay_ratio - done))

    def update_sub(self, k: int) -> dict[str, float] | None:
        """One update of sub-policy k from its own ring, or from every
        sub-policy's with `shared_sub_replay` (None until it holds a batch)."""
        rings = self.replay.sub if self.cfg.shared_sub_replay else self.replay.sub[k]
        with self.lock:
            if not self.replay.ready(rings, self.cfg.batch_size):
                return None
            batch = self.replay.sample(rings, self.cfg.batch_size, self.rng, self.device)
        out = self._guarded(lambda: self.subs[k].update(batch, self.gen), f"sub-policy {k}")
        if out is not None:
            self.counters.sub_updates[k] += 1
            self.counters.version += 1
        return out

    def _guarded(self, update, what: str) -> dict[str, float] | None:
        """Run one update; a BadUpdate is counted and yields None."""
        try:
            out = update()
        except BadUpdate as e:
            with self._tally:
                self.skipped += 1
                self.bad_streak += 1
                streak = self.bad_streak
            if streak >= MAX_BAD_STREAK:
                raise TrainingDiverged(
                    f"{streak} updates in a row skipped (latest: {what}, {e}): the replay holds data "
                    "these networks cannot learn from; the last checkpoint holds the last good weights") from None
            return None
        with self._tally:
            self.bad_streak = 0
        return out

    def finite(self) -> bool:
        """Every parameter of every network is finite."""
        modules, _ = self._named()
        with self.master_lock:
            return all(bool(torch.isfinite(t).all()) for m in modules.values() for t in m.state_dict().values()
                       if t.is_floating_point())

    def update_master(self, times: int) -> dict[str, float] | None:
        if self.master is None or not self.replay.ready(self.replay.master, self.cfg.batch_size):
            return None
        out: dict[str, float] = {}
        for _ in range(times):
            with self.master_lock:  # a checkpoint reads the generators too
                with self.lock:
                    batch = self.replay.sample(self.replay.master, self.cfg.batch_size, self.rng, self.device)
                done = self._guarded(lambda: self.master.update(batch, self.gen), "master")
                if done is not None:
                    out = done
                    self.counters.master_updates += 1
        return out or None

    # -- checkpoints -------------------------------------------------------------

    def _named(self) -> tuple[dict[str, torch.nn.Module], dict[str, torch.optim.Optimizer]]:
        modules: dict[str, torch.nn.Module] = {}
        optims: dict[str, torch.optim.Optimizer] = {}
        for k, sub in enumerate(self.subs):
            modules.update({f"sub{k}.{n}": m for n, m in sub.modules().items()})
            optims.update({f"sub{k}.{n}": o for n, o in sub.optimizers().items()})
            if sub.cfg.auto_alpha:
                modules[f"sub{k}.alpha"] = _AlphaHolder(sub)
        if self.master is not None:
            modules.update({f"master.{n}": m for n, m in self.master.modules().items()})
            optims.update({f"master.{n}": o for n, o in self.master.optimizers().items()})
        return modules, optims

    def save(self, run: Path, extra: dict[str, Any]) -> Path:
        """A checkpoint of everything, called between two sub-policy updates;
        the master's and the inserter's threads wait while it is written."""
        with self.master_lock:
            if not self.finite():
                raise TrainingDiverged("the weights are not finite: not checkpointed (the last checkpoint stays)")
            modules, optims = self._named()
            state = {"counters": asdict(self.counters), "epsilon": self.epsilon(),
                     "rng": self.rng.bit_generator.state, "torch_gen": self.gen.get_state().tolist(),
                     "torch_rng": torch.get_rng_state().tolist(),
                     "updates": [s.updates for s in self.subs],
                     "master_net_updates": self.master.updates if self.master else 0, **extra}
            return checkpoint.save(Path(run), self.counters.env_steps, modules, optims, state, self.cfg,
                                   large={REPLAY_FILE: self._save_replay})

    def _save_replay(self, path: Path) -> None:
        with self.lock:  # an insert while the arrays are written would leave them out of step
            self.replay.save(path)

    def load(self, path: Path, with_optimizers: bool = True) -> dict[str, Any]:
        """Networks, optimisers, counters, RNG states and, where the checkpoint
        carries one, the replay."""
        modules, optims = self._named()
        state = checkpoint.load(path, modules, optims if with_optimizers else {}, self.cfg)
        saved = checkpoint.resolve(path) / REPLAY_FILE
        if with_optimizers and saved.is_file():
            replay = Replay(self.cfg)
            try:
                replay.load(saved)
            except ValueError as e:
                raise checkpoint.CheckpointError(f"replay: {e} (delete {saved} to resume with an empty "
                                                 "replay, refilled as at the start)") from None
            self.replay = replay
        self.counters = Counters(**state["counters"])
        self.rng.bit_generator.state = state["rng"]
        self.gen.set_state(torch.tensor(state["torch_gen"], dtype=torch.uint8))
        torch.set_rng_state(torch.tensor(state["torch_rng"], dtype=torch.uint8))
        for sub, n in zip(self.subs, state["updates"]):
            sub.updates = n
        if self.master is not None:
            self.master.updates = state["master_net_updates"]
        return state


class _AlphaHolder(torch.nn.Module):
    """Lets the tuned temperature travel in the networks file."""

    def __init__(self, sub: SubLearner):
        super().__init__()
        self.sub = sub

    def state_dict(self, *args, **kwargs):  # type: ignore[override]
        return {"log_alpha": self.sub.log_alpha.detach().reshape(1)}

    def load_state_dict(self, sd, strict: bool = True, assign: bool = False):  # type: ignore[override]
        with torch.no_grad():
            self.sub.log_alpha.copy_(sd["log_alpha"].reshape(()))


def check_device(device: str) -> str:
    """`device` if this machine has it (cpu, or cuda with a GPU), else ValueError."""
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"--device {device}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: this machine has no CUDA device (torch {torch.__version__})")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {device}: use cpu or cuda")
    return device
