"""A training run's folder: its layout, its metadata, and the rules for
starting and resuming one. Everything that creates or reads a run's
metadata comes here; the checkpoints inside are navctl.common.algorithm.checkpoint's.

    RUN/config.json       the TrainConfig the run was started with
    RUN/run.json          algorithm, scenes, seed, mode, name on the bus and
                          the observation normalisation (RunMeta)
    RUN/metrics.jsonl     progress and evaluation records (navctl.learner.metrics)
    RUN/tb/               TensorBoard scalars
    RUN/checkpoints/      step_*/ folders and `latest` (navctl.common.algorithm.checkpoint)
    RUN/.lock             held (flock) by the one process that trains the run (`claim`)
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from navctl.common.algorithm.config import TrainConfig
from navctl.common.files import write_atomic
from navctl.common.sim.observation import Normalisation
from navctl.common.sim.scenes import scene_list

CONFIG = "config.json"
META = "run.json"
METRICS = "metrics.jsonl"
TENSORBOARD = "tb"
CHECKPOINTS = "checkpoints"
LOCK = ".lock"
_claimed: dict[Path, int] = {}   # run folders this process trains, and the lock's file descriptor


class RunError(ValueError):
    """A run folder that cannot be started or read as asked, in words."""


@dataclass(frozen=True)
class RunMeta:
    """run.json: what a run flies and how it was started."""

    algo: str
    env: str                      # a scene, or a comma list the actors are spread over
    seed: int
    mode: str                     # "serial" or "distributed"
    observation: Normalisation
    run: str | None = None        # its name on the bus (distributed)

    def to_json(self) -> str:
        doc: dict[str, Any] = {"algo": self.algo, "env": self.env, "seed": self.seed, "mode": self.mode,
                               "observation": self.observation.to_dict()}
        if self.run is not None:
            doc["run"] = self.run
        return json.dumps(doc, indent=1) + "\n"


def holds_run(out: Path) -> bool:
    """True once a run in `out` has written a checkpoint."""
    return (Path(out) / CHECKPOINTS / "latest").exists()


def claim(out: Path) -> None:
    """Make this process the one that trains the run in `out` until it exits:
    an exclusive lock on RUN/.lock, which the kernel lets go of however the
    process ends (so a kill leaves no stale lock). RunError where another
    process holds it: two trainers of one folder (`make run` in two
    terminals) would each overwrite the other's checkpoints and interleave
    their metrics. Claiming a folder twice in one process is a no-op."""
    out = Path(out).resolve()
    if out in _claimed:
        return
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise RunError(f"{out} is being trained by another process (pid {holder}): stop it first, or train "
                       f"into another --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _claimed[out] = fd


def normalisation_of(env: str, cfg: TrainConfig) -> Normalisation:
    """What a run of `cfg` over the scenes `env` records of its observations."""
    return Normalisation.of(env, cfg.height, cfg.width, cfg.net.frames, distance_input=cfg.distance_input)


def create(out: Path, cfg: TrainConfig, env: str, seed: int, mode: str, run: str | None = None) -> RunMeta:
    """Start a run in `out`: its config and metadata, each written whole.
    Refused where `out` already holds a run (resume it, or choose another)."""
    out = Path(out)
    if holds_run(out):
        raise RunError(f"{out} already holds a run: pass --resume or another --out")
    meta = RunMeta(cfg.algo.name, env, seed, mode, normalisation_of(env, cfg), run)
    write_atomic(out / CONFIG, cfg.to_json())
    write_atomic(out / META, meta.to_json())
    return meta


def read(out: Path, cfg: TrainConfig | None = None) -> RunMeta:
    """The run's metadata. A run.json from before the normalisation was
    recorded gets it rebuilt from its scenes and `cfg` (the run's config,
    read from config.json when not given)."""
    path = Path(out) / META
    try:
        doc = json.loads(path.read_text())
        env, seed, algo = str(doc["env"]), int(doc["seed"]), str(doc.get("algo", "?"))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunError(f"{path} does not say the run's scenes and seed: {e}") from None
    try:
        if "observation" in doc:
            obs = Normalisation.from_dict(doc["observation"])
        else:
            if cfg is None:
                cfg = TrainConfig.from_dict(json.loads((Path(out) / CONFIG).read_text()))
            obs = normalisation_of(env, cfg)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunError(f"{path}: no observation normalisation can be read or rebuilt for it: {e}") from None
    return RunMeta(algo, env, seed, str(doc.get("mode", "serial")), obs, doc.get("run"))


def scenes_and_seed(out: Path, resume: bool, env: str | None, seed: int | None) -> tuple[str, int]:
    """What a run flies and its seed: those given (default A, 0), or on
    resume the run's own. A resumed run keeps them: a scene list or seed
    that differs is refused (a B run resumed on A would go on learning A
    under B's name)."""
    if not resume:
        return env or "A", 0 if seed is None else seed
    try:
        meta = read(out)
    except RunError as e:
        raise RunError(f"--resume needs the run's scenes and seed: {e}") from None
    if env is not None and scene_list(env) != scene_list(meta.env):
        raise RunError(f"{out} trains on {meta.env}: --resume keeps its scenes (--env {env} refused)")
    if seed is not None and seed != meta.seed:
        raise RunError(f"{out} has seed {meta.seed}: --resume keeps it (--seed {seed} refused)")
    return meta.env, meta.seed


def bus_name(out: Path) -> str:
    """A run name for the bus from its folder's name (letters, digits, _ and -)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", Path(out).resolve().name)[:64] or "run"


def latest_checkpoint(out: Path) -> Path | None:
    """The run's newest complete checkpoint folder (as `latest` names it), or None."""
    latest = Path(out) / CHECKPOINTS / "latest"
    return latest.parent / latest.read_text().strip() if latest.is_file() else None


def checkpoints(out: Path) -> list[Path]:
    """The run's checkpoint folders, oldest first."""
    return sorted((Path(out) / CHECKPOINTS).glob("step_*"))


def trained_steps(out: Path) -> int:
    """Env steps of the newest checkpoint (0 for none), without loading it."""
    ck = latest_checkpoint(out)
    return int(json.loads((ck / "state.json").read_text())["step"]) if ck is not None else 0

