"""What every navctl command shares: failing with a message, writing JSON
reports, stopping on signals, and the bus options."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer


def command_group(help: str, **kwargs) -> typer.Typer:
    """A `navctl` command group. Markdown help: with typer's default (rich)
    markup the command listings keep the docstrings' line breaks, so every
    summary came out broken mid-sentence; markdown joins them (and renders
    `code`; a `<placeholder>` would be read as HTML, so help texts write
    NAME instead)."""
    return typer.Typer(no_args_is_help=True, rich_markup_mode="markdown", help=help, **kwargs)


ConnectOpt = typer.Option([], "--connect", help="Zenoh endpoint(s) to connect to, e.g. tcp/HOST:7447")
ZenohConfigOpt = typer.Option(None, "--zenoh-config", help="a Zenoh config file (auth, TLS, access control)")
InsecureOpt = typer.Option(False, "--insecure", help="allow listening on or connecting beyond loopback without "
                                                     "authentication (anyone on the network may join the bus)")


def say_error(message: str) -> None:
    typer.secho(f"error: {message}", fg="red", err=True)


def fail(message: str) -> None:
    say_error(message)
    raise typer.Exit(2)


def bounded(default, limits: tuple, *decls: str, help: str = ""):
    """A numeric option that must be finite and lie in `limits` = (lo, hi)
    or (lo, hi, lo_open), checked as the command line is parsed: anything
    else is one line and exit 2 (typer's own `min`/`max` let NaN and inf
    through)."""
    from navctl.common.limits import within

    lo, hi, lo_open = (*limits, False)[:3]

    def check(ctx: typer.Context, param, value):
        if value is None or ctx.resilient_parsing:
            return value
        try:
            return within(param.opts[0], value, lo, hi, lo_open)
        except ValueError as e:
            fail(str(e))

    interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
    return typer.Option(default, *decls, callback=check, help=f"{help} {interval}".strip())


def write_atomic(path: Path, text: str) -> None:
    """`path` holds the old text or the new, never part of one: files that a
    later command reads (a final test, the experiment's record) survive a
    kill in the middle of the write."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Optional[Path], obj: dict) -> None:
    if path is not None:
        write_atomic(path, json.dumps(obj, indent=2) + "\n")
        typer.echo(f"wrote {path}")


def stop_on_signals():
    """SIGINT/SIGTERM set the returned event: long commands finish what is in
    flight, checkpoint and exit."""
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def default_connect(connect: list[str], zenoh_config: Optional[Path]) -> list[str]:
    """Explicit endpoints, else the config file's, else the local learner's or
    router's (tcp/127.0.0.1:7447)."""
    return connect or ([] if zenoh_config else ["tcp/127.0.0.1:7447"])
