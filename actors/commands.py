"""`navctl actors`: supervise a host's actor processes (a face over
navctl.actors.supervisor)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (MAX_LOCAL_ACTORS, InsecureOpt, RunOpt, ZenohConfigOpt, bounded, default_connect, fail,
                           scenes, stop_on_signals)


def actors_cmd(n: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--n", help="training actor processes"), run: str = RunOpt,
               env: Optional[str] = typer.Option(None, "--env", help="scene(s); A,B,C spreads the actors over "
                                                 "them (default: the run's, as its learner's weights say)"),
               connect: list[str] = typer.Option([], "--connect", help="the learner's (or a router's) endpoint "
                                                 "(default tcp/127.0.0.1:7447, or the --zenoh-config file's)"),
               zenoh_config: Optional[Path] = ZenohConfigOpt, seed: int = typer.Option(0),
               prefix: Optional[str] = typer.Option(None, help="actor id prefix (default: this host's name)"),
               evaluators: bool = typer.Option(True, help="also run one evaluation actor per scene "
                                                          "(keep it on one host only)"),
               insecure: bool = InsecureOpt) -> None:
    """Supervise N actor processes: spawned, restarted with backoff when they
    die, all stopped cleanly on SIGINT/SIGTERM."""
    import re
    import socket

    import zenoh

    from navctl.actors.actor import ACTOR_EXPOSES
    from navctl.actors.supervisor import Supervisor, actor_specs
    from navctl.common.wire import protocol as P
    from navctl.common.wire.bus import Exposed, session_config

    connect = default_connect(connect, zenoh_config)
    prefix = prefix or re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:48] or "actor"
    try:
        P.check_name("run", run)
        P.check_name("actor", f"{prefix}-{n}")
        # here, not in N restarting children
        session_config("peer", connect=connect, config_file=zenoh_config, insecure=insecure, exposes=ACTOR_EXPOSES)
    except (P.ProtocolError, Exposed) as e:
        fail(str(e))
    except zenoh.ZError as e:
        fail(f"bad bus options: {e}")
    stop = stop_on_signals()
    if env is None:
        env = run_scenes(run, connect, zenoh_config, insecure, stop)
        if env is None:
            return
    envs = scenes(env, n)
    specs = actor_specs(run, envs, n, seed, connect, str(zenoh_config) if zenoh_config else None,
                        evaluators, prefix, insecure)
    typer.echo(f"supervising {len(specs)} actor(s) of run {run!r} on {', '.join(envs)} -> "
               f"{', '.join(connect) or zenoh_config}")
    Supervisor(specs, typer.echo).run(stop)


def run_scenes(run: str, connect: list[str], zenoh_config: Optional[Path], insecure: bool, stop) -> str | None:
    """The scenes the run trains on, as its learner's weights say (asked for
    once a second until a learner answers); None if stopped first. Read
    here, before any actor starts: it decides which scene each flies and how
    many evaluators there are. The session is closed before the actors are
    spawned."""
    from navctl.actors.actor import ACTOR_EXPOSES
    from navctl.common.wire import protocol as P
    from navctl.common.wire.bus import open_session

    keys, said = P.Keys(run), False
    session = open_session("peer", connect=connect, config_file=zenoh_config, insecure=insecure,
                           exposes=ACTOR_EXPOSES)
    try:
        while not stop.is_set():
            for reply in session.get(keys.weights, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    weights = P.decode_sample(reply.ok, keys.weights)
                except P.ProtocolError:
                    continue   # counted by the actors, which see every copy; here only the scenes matter
                if not weights.scenes:
                    fail(f"the learner of run {run!r} does not say which scenes it trains on: give --env")
                return weights.scenes
            if not said:
                typer.echo(f"waiting for a learner of run {run!r} to say its scenes (--env to give them)")
                said = True
            stop.wait(0.5)
        return None
    finally:
        session.close()
