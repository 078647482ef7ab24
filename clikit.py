"""What every navctl command shares: failing with a message, writing JSON
reports, stopping on signals, and the bus options."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Optional

import typer

from navctl.common.files import write_atomic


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


JsonOpt = typer.Option(False, "--json", help="print the result as one JSON object (instead of the summary)")
OutOpt = typer.Option(None, "--out", "-o", help="also write the result as JSON to this file")


def give_result(doc: dict, as_json: bool, out: Optional[Path], summary: Callable[[], None] = lambda: None) -> None:
    """How every command with a result gives it: a summary for people, or
    with `--json` the JSON alone on stdout; `--out FILE` writes the JSON as
    well (whole or not at all)."""
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
    else:
        summary()
    if out is not None:
        write_atomic(out, json.dumps(doc, indent=2) + "\n")
        if not as_json:
            typer.echo(f"wrote {out}")


def progress(as_json: bool) -> Callable[[str], None]:
    """Where a command's progress lines go: stdout, or stderr under `--json`
    (stdout then holds the JSON alone, for a program to read)."""
    return (lambda line: typer.echo(line, err=True)) if as_json else typer.echo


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
