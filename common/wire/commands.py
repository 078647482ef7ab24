"""The bus's commands: `navctl router`, `zenoh-config` and `status` (faces
over navctl.common.wire)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (InsecureOpt, RunOpt, ZenohConfigOpt, bounded, default_connect, fail, say_error,
                           stop_on_signals)


def router(listen: list[str] = typer.Option([], help="endpoint(s) to listen on (default tcp/0.0.0.0:7447, or "
                                                    "the --zenoh-config file's)"),
           connect: list[str] = typer.Option([], help="other routers to link with"),
           zenoh_config: Optional[Path] = typer.Option(None, help="a Zenoh config file (auth, TLS, ACL)"),
           insecure: bool = InsecureOpt) -> None:
    """A Zenoh router (a Python session in router mode) for hosts without zenohd."""
    from navctl.common.wire.bus import Exposed, open_session

    stop = stop_on_signals()
    if not listen and not zenoh_config:
        listen = ["tcp/0.0.0.0:7447"]
    try:
        session = open_session("router", listen, connect, zenoh_config, insecure=insecure,
                               exposes="join every run and vehicle on it: train, steer and command them")
    except Exposed as e:
        fail(str(e))
    except Exception as e:  # zenoh reports bad endpoints and configs as generic errors
        fail(f"cannot start the router: {e}")
    typer.echo(f"router {session.zid()} listening on {', '.join(listen) or 'its config endpoints'}" +
               (f", linked to {', '.join(connect)}" if connect else ""))
    stop.wait()
    session.close()


def zenoh_config_cmd(role: str = typer.Option("", help="router, learner, actor, pilot, ground or vehicle"),
                     deployment: Optional[Path] = typer.Option(None, help="write the whole user/password set "
                                                               "here: every role, fresh passwords"),
                     router_host: str = typer.Option("", help="--deployment: where the others reach the router"),
                     port: int = bounded(7447, (1, 65535), help="--deployment: the router's port"),
                     listen_host: str = typer.Option("0.0.0.0", help="--deployment: the router's interface"),
                     auth: str = typer.Option("usrpwd", help="usrpwd (user/password) or mtls (certificates)"),
                     run: str = typer.Option("*", help="the run the access rules cover (* = every run)"),
                     endpoint: list[str] = typer.Option([], "--endpoint", help="listen (router) or connect (others)"),
                     user: str = typer.Option("", help="usrpwd: this process's user name (default: the role)"),
                     password: str = typer.Option("", help="usrpwd: its password"),
                     dictionary: str = typer.Option("", help="usrpwd, router: the user:password file"),
                     ca: str = typer.Option("", help="mtls: the CA certificate"),
                     cert: str = typer.Option("", help="mtls: this process's certificate"),
                     key: str = typer.Option("", help="mtls: its private key"),
                     out: Optional[Path] = typer.Option(None, "--out", "-o", help="write here (default: print)")) -> None:
    """A Zenoh config for one role of a secured bus, or with `--deployment
    DIR --router-host HOST` the whole user/password set at once: the router
    enforces navctl's access rules (actors publish only experience and stats,
    the learner alone weights, vehicle keys closed to both); pass each
    process its role's file as `--zenoh-config`."""
    from navctl.common.wire.bus import secure_config, write_deployment

    if deployment is not None:
        if not router_host or role:
            fail("--deployment writes every role: give --router-host (how the others reach the router), "
                  "not --role")
        files = write_deployment(deployment, router_host, port, run, listen_host)
        typer.echo(f"wrote a user/password bus to {deployment} (each file readable by you only):")
        for name, path in files.items():
            use = {"users": "the router's user file (router.json5 points at it: keep the two together)",
                   "router": f"navctl router --zenoh-config {path}  (listens on tcp/{listen_host}:{port})"}
            typer.echo(f"  {name:<8} {use.get(name, f'--zenoh-config {path}  (connects to {router_host}:{port})')}")
        return
    if not role:
        fail("give --role (one file) or --deployment (the whole set)")
    try:
        doc = secure_config(role, auth, run, endpoint, user, password, dictionary, ca, cert, key)
    except ValueError as e:
        fail(str(e))
    text = json.dumps(doc, indent=2) + "\n"
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        typer.echo(f"wrote {out}")


def status(run: str = RunOpt,
           connect: list[str] = typer.Option([], "--connect", help="a learner or router (default "
                                             "tcp/127.0.0.1:7447, or the --zenoh-config file's)"),
           zenoh_config: Optional[Path] = ZenohConfigOpt,
           wait: float = bounded(3.0, (0.5, 600.0), help="seconds to listen for status and stats"),
           as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
           insecure: bool = InsecureOpt) -> None:
    """The learner (version, updates, replay fill, rates, lost batches, policy
    lag) and every live actor (host, pid, env, steps/s, applied version, restarts)."""
    import zenoh

    from navctl.common.wire import protocol as P
    from navctl.common.wire.bus import Exposed, open_session
    from navctl.common.wire.status import gather, summary

    try:
        P.Keys(run)
        session = open_session("peer", connect=default_connect(connect, zenoh_config), config_file=zenoh_config,
                               insecure=insecure, exposes="forge the status this command shows")
    except (P.ProtocolError, Exposed) as e:
        fail(str(e))
    except zenoh.ZError as e:
        fail(f"cannot open the bus: {e}")
    doc = gather(session, run, wait)
    session.close()
    if doc["learner"] is None and not doc["actors"]:  # a wrong address, run or credentials look just like this
        if as_json:
            typer.echo(json.dumps(doc))
        say_error(f"run {run}: nothing answered within {wait:g} s (no learner, no actor): check --connect, "
                  "--run and, on a secured bus, the credentials")
        raise typer.Exit(1)
    if as_json:
        typer.echo(json.dumps(doc))
        return
    for line in summary(run, doc):
        typer.echo(line)
