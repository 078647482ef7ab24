"""Distributed training on one machine (`navctl train`, `make run`): the
learner in this process on a free loopback port, a supervisor thread that
keeps N actor processes and one evaluation actor per scene connected to it."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

from navctl.actors.supervisor import Supervisor, actor_specs
from navctl.common import runfolder
from navctl.common.algorithm.config import TrainConfig
from navctl.common.wire.bus import free_tcp_endpoint
from navctl.learner.service import Learner, LearnerOptions


def train_local(cfg: TrainConfig, envs: list[str], out: Path, seed: int, resume: bool, actors: int,
                free_running: bool, device: str, stop: threading.Event, log: Callable[[str], None] = print) -> None:
    """Until the budget or `stop`; the actors stop with the learner."""
    endpoint = free_tcp_endpoint()
    run = runfolder.bus_name(out)
    learner = Learner(cfg, LearnerOptions(run=run, out=out, listen=[endpoint], resume=resume,
                                          free_running=free_running, expect_evaluator=True, device=device),
                      ",".join(envs), seed, log)
    sup = Supervisor(actor_specs(run, envs, actors, seed, [endpoint], None, evaluators=True), log)
    sup_stop = threading.Event()
    thread = threading.Thread(target=sup.run, args=(sup_stop,), name="supervisor", daemon=True)
    thread.start()
    try:
        learner.run(stop=stop.is_set)
    finally:
        sup_stop.set()
        thread.join(timeout=60)
