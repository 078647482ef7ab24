"""Spawn N actor processes, restart the ones that die, stop them all cleanly.

The supervisor never opens a Zenoh session: a session does not survive fork
(docs/references.md, "Sessions and fork"), so every actor is started with the spawn method and opens its
own. A process that dies is restarted after a backoff that doubles with each
quick failure (0.5 s, 1 s, 2 s ... up to 30 s) and resets once a process has
lived a minute, so a crash loop does not spin the machine while a rare crash
costs half a second. Stopping sends SIGTERM (actors finish their step, close
their session), waits, then kills what is left.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

from navctl.actors.actor import ActorSpec, actor_main

BACKOFF_S = (0.5, 30.0)
HEALTHY_AFTER_S = 60.0


@dataclass
class Slot:
    spec: ActorSpec
    process: mp.Process | None = None
    started: float = 0.0
    restart_at: float = 0.0
    failures: int = 0  # quick deaths in a row


class Supervisor:
    def __init__(self, specs: list[ActorSpec], log: Callable[[str], None] = print):
        self.ctx = mp.get_context("spawn")
        self.slots = [Slot(s) for s in specs]
        self.log = log

    def _start(self, slot: Slot) -> None:
        slot.process = self.ctx.Process(target=actor_main, args=(slot.spec,), name=slot.spec.actor, daemon=False)
        slot.process.start()
        slot.started = time.monotonic()

    def poll(self) -> None:
        """Start what should run; schedule a restart for what died."""
        now = time.monotonic()
        for slot in self.slots:
            p = slot.process
            if p is not None and p.is_alive():
                continue
            if p is not None:  # it died: schedule the restart once
                lived = now - slot.started
                slot.failures = 0 if lived > HEALTHY_AFTER_S else slot.failures + 1
                delay = min(BACKOFF_S[1], BACKOFF_S[0] * 2 ** max(0, slot.failures - 1))
                slot.restart_at = now + delay
                slot.spec = replace(slot.spec, restarts=slot.spec.restarts + 1)
                self.log(f"actor {slot.spec.actor} (pid {p.pid}) exited with code {p.exitcode} after "
                         f"{lived:.1f} s; restart {slot.spec.restarts} in {delay:.1f} s")
                slot.process = None
            if now >= slot.restart_at:
                self._start(slot)

    def run(self, stop: threading.Event, every_s: float = 0.2) -> None:
        """Supervise until `stop` is set, then stop every actor."""
        try:
            while not stop.is_set():
                self.poll()
                stop.wait(every_s)
        finally:
            self.stop_all()

    def stop_all(self, timeout: float = 15.0) -> None:
        running = [s.process for s in self.slots if s.process is not None and s.process.is_alive()]
        for p in running:
            p.terminate()
        deadline = time.monotonic() + timeout
        for p in running:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                self.log(f"actor {p.name} (pid {p.pid}) ignored SIGTERM: killed")
                p.kill()
                p.join(5)


def actor_specs(run: str, envs: list[str], n: int, seed: int, connect: list[str], zenoh_config: str | None,
                evaluators: bool, prefix: str = "actor", insecure: bool = False) -> list[ActorSpec]:
    """N training actors spread over the scenes (actor i flies envs[i % len]),
    each with its own seed, plus one evaluation actor per scene if asked."""
    bus = {"connect": connect, "zenoh_config": zenoh_config, "insecure": insecure}
    specs = [ActorSpec(run=run, actor=f"{prefix}-{i}", env=envs[i % len(envs)], seed=seed * 1000 + i, **bus)
             for i in range(n)]
    if evaluators:
        specs += [ActorSpec(run=run, actor=f"eval-{e}", env=e, seed=seed * 1000 + 999, role="eval", **bus)
                  for e in dict.fromkeys(envs)]
    return specs
