"""What a run looks like from the bus (`navctl status`): the learner's
latest status and every live actor's stats, heard for a few seconds."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

from navctl.common.wire import protocol as P


def gather(session, run: str, wait: float) -> dict[str, Any]:
    """{"learner": its status or None, "actors": one row per live actor}.
    Only messages that decode count, and the learner only while its
    liveliness token is there (a stale status is not a learner)."""
    keys = P.Keys(run)
    learner: dict = {}
    stats: dict[str, P.ActorStats] = {}

    def keep(topic: P.Topic, into: dict):
        def callback(sample) -> None:
            try:
                msg = P.decode_sample(sample, topic)
            except P.ProtocolError:
                return
            into[getattr(msg, "actor", "learner")] = msg
        return callback

    subs = [session.declare_subscriber(t, keep(t, into)) for t, into in ((keys.learner_status, learner),
                                                                         (keys.stats_all, stats))]
    time.sleep(wait)
    alive = {P.actor_of(r.ok.key_expr) for r in session.liveliness().get(keys.alive_actors, timeout=2.0)
             if r.ok is not None}
    learner_alive = any(r.ok is not None for r in session.liveliness().get(keys.alive_learner, timeout=2.0))
    for s in subs:
        s.undeclare()
    return {"learner": asdict(learner["learner"]) if learner and learner_alive else None,
            "actors": [{"id": a, **{k: v for k, v in asdict(stats[a]).items() if k != "actor"}}
                       if a in stats else {"id": a} for a in sorted(alive)]}


def summary(run: str, doc: dict[str, Any]) -> list[str]:
    """The table a person reads."""
    ln = doc["learner"]
    if ln is None:
        lines = [f"run {run}: no learner seen"]
    else:
        rejects = ", ".join(f"{k} {v}" for k, v in sorted(ln["rejects"].items()))
        lines = [f"run {run}: learner {ln['algo']} v{ln['version']}  {ln['updates']} updates  "
                 f"{ln['env_steps']} env steps  replay {ln['replay_fill']:.0%}  {ln['updates_per_s']:.1f} upd/s  "
                 f"{ln['ingest_per_s']:.1f} steps/s in  lost {ln['lost_batches']}  stale {ln['stale_dropped']}  "
                 f"rejected {ln['rejected']}{f' ({rejects})' if rejects else ''}  policy lag {ln['policy_lag']:.0f}"]
    lines.append(f"{'actor':<24}{'host':<16}{'pid':>8} {'env':<6}{'steps/s':>8}{'version':>9}{'restarts':>9}"
                 f"{'episodes':>9}{'success':>8}{'rejected':>9}")
    for a in doc["actors"]:
        if "pid" not in a:
            lines.append(f"{a['id']:<24}(alive, no stats yet)")
            continue
        rate = a["successes"] / a["episodes"] if a["episodes"] else 0.0
        lines.append(f"{a['id']:<24}{a['host'][:15]:<16}{a['pid']:>8} {a['env']:<6}{a['steps_per_s']:>8.1f}"
                     f"{a['applied_version']:>9}{a['restarts']:>9}{a['episodes']:>9}{rate:>8.0%}{a['rejected']:>9}")
    return lines
