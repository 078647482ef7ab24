"""`navctl actors`: supervise a host's actor processes (a face over
navctl.actors.supervisor)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (MAX_LOCAL_ACTORS, InsecureOpt, RunOpt, ZenohConfigOpt, bounded, default_connect, fail,
                           scenes, stop_on_signals)


def actors_cmd(n: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--n", help="training actor processes"), run: str = RunOpt,
               env: str = typer.Option("A", "--env", help="scene(s); A,B,C spreads the actors over them"),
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

    envs = scenes(env, n)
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
    specs = actor_specs(run, envs, n, seed, connect, str(zenoh_config) if zenoh_config else None,
                        evaluators, prefix, insecure)
    typer.echo(f"supervising {len(specs)} actor(s) of run {run!r} on {', '.join(envs)} -> "
               f"{', '.join(connect) or zenoh_config}")
    Supervisor(specs, typer.echo).run(stop)
