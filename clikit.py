"""What every navctl command shares: its options, failing with one line
(every room raises ValueError with the reason, a command turns it into
`error: ...` and exit 2), giving a result (--json / --out), stopping on
signals, and the bus options. The commands themselves are faces in each
room (`*/commands.py`), wired together in navctl.cli."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import typer

from navctl.common.files import write_atomic
from navctl.common.sim.scenes import MAX_LAYOUTS

if TYPE_CHECKING:
    from navctl.common.algorithm.config import TrainConfig


class _Group(typer.core.TyperGroup):
    """Lists each command with its whole summary, wrapped (click cuts it
    with "..." at the terminal's width)."""

    def format_commands(self, ctx, formatter) -> None:
        rows = [(name, cmd.get_short_help_str(limit=10 ** 6)) for name in self.list_commands(ctx)
                if (cmd := self.get_command(ctx, name)) is not None and not cmd.hidden]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def command_group(help: str, **kwargs) -> typer.Typer:
    """A `navctl` command group. Plain help (click's formatter), not typer's
    rich tables: those cut option names, choices and defaults with an
    ellipsis in an 80-column terminal; this one wraps every line."""
    return typer.Typer(no_args_is_help=True, rich_markup_mode=None, cls=_Group, help=help, **kwargs)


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


class SignalStop(threading.Event):
    """An event that SIGINT/SIGTERM set, whose `wait` wakes at least twice a
    second. Python runs a signal's handler in the main thread only, once
    that thread runs again, and the kernel may hand a process's signal to
    any of its threads (zenoh's, torch's): a main thread asleep in one long
    wait would hear of it only when the wait ended (for the router, which
    waits for the signal alone, never)."""

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = 0.5 if deadline is None else min(0.5, deadline - time.monotonic())
            if left <= 0:
                break
            super().wait(left)
        return self.is_set()


def stop_on_signals() -> SignalStop:
    """SIGINT/SIGTERM set the returned event: long commands finish what is in
    flight, checkpoint and exit."""
    import signal

    stop = SignalStop()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def default_connect(connect: list[str], zenoh_config: Optional[Path]) -> list[str]:
    """Explicit endpoints, else the config file's, else the local learner's or
    router's (tcp/127.0.0.1:7447)."""
    return connect or ([] if zenoh_config else ["tcp/127.0.0.1:7447"])


# actor processes one command starts on one host: each is a pybullet scene and a
# policy (~150 MB); a larger fleet is several hosts' `navctl actors`
MAX_LOCAL_ACTORS = 128
EnvOpt = typer.Option("A", "--env", "-e", help="scene: A, B, C, open (or its name / gymnasium id)")
SeedOpt = typer.Option(0, "--seed", help="seed of the first episode (episode k uses seed+k)")
LayoutOpt = typer.Option(0, "--layout-seed", help="layout of the scene; other seeds give unseen layouts")
LayoutsOpt = typer.Option(1, "--layouts", min=1, max=MAX_LAYOUTS, help="fly the layouts --layout-seed ... +N-1 in turn "
                          "(episode seed mod N): many unseen layouts in one evaluation")
RunOpt = typer.Option(..., "--run", help="the run's name on the bus (letters, digits, _ and -)")
AlgoOpt = typer.Option(None, help="sac, drq, adrq, taradrq, htaradrq or switches a+b (default htaradrq; on "
                       "--resume the run's own)")
PresetOpt = typer.Option(None, help="cpu or paper (default cpu; on --resume the run's own)")
SetOpt = typer.Option([], "--set", help="override a config field: key=value or net.key=value")
VARIANT_HELP = ("paper (the paper's update) or fast (one augmented view each, Eq. 2's estimates on one target "
                "trunk: docs/performance.md)")
VariantOpt = typer.Option("paper", "--variant", help=VARIANT_HELP)
RunVariantOpt = typer.Option(None, "--variant", help=VARIANT_HELP + "; default paper, on --resume the run's own")


def or_fail(fn: Callable, *args):
    """`fn(*args)`, or for the ValueError a room raises, its reason as one
    line and exit 2."""
    try:
        return fn(*args)
    except ValueError as e:
        fail(str(e))


def make_env(scene: str, layout_seed: int = 0, layouts: int = 1, **options: Any):
    """The env of a scene (`options`: UAVNavEnv's keywords, such as a
    policy's TrainConfig.env_options()), or one line and exit 2 for a name
    that is none."""
    from navctl.common.sim.env import UAVNavEnv

    return or_fail(lambda: UAVNavEnv(scene, layout_seed=layout_seed, layouts=layouts, **options))


def scenes(env: str, actors: int | None = None) -> list[str]:
    """navctl.common.sim.scenes.scene_list, or one line and exit 2."""
    from navctl.common.sim.scenes import scene_list

    return or_fail(scene_list, env, actors)


def parse_sets(items: list[str]) -> dict:
    """--set items as config overrides, or one line and exit 2."""
    from navctl.common.algorithm.config import parse_sets as parse

    return or_fail(parse, items)


def run_config(algo: Optional[str], preset: Optional[str], steps: Optional[int], items: list[str], resume: bool,
               out: Path, variant: Optional[str]):
    """The run's TrainConfig: a preset in a variant with --set overrides
    (htaradrq, cpu and paper where not given), or on --resume the
    checkpoint's own config with them. A resumed run keeps its algorithm,
    preset, variant and networks: given ones that differ are refused."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.algorithm.config import preset as make_preset
    from navctl.common.algorithm.config import resume_refusal, resumed

    try:
        overrides = parse_sets(items)
        if steps is not None:
            overrides["total_steps"] = steps
        if not resume:
            return make_preset(preset or "cpu", algo or "htaradrq", variant or "paper", **overrides)
        old = checkpoint.config_of(out)
        if why := resume_refusal(old, overrides, algo, preset, variant):
            fail(f"{out} {why}")
        return resumed(old, overrides)
    except (ValueError, TypeError) as e:   # CheckpointError is a ValueError
        fail(str(e))


def stop_if_trained(cfg: TrainConfig, out: Path, resume: bool) -> None:
    """On --resume of a run whose newest checkpoint is at its env-step
    budget: one line and exit 0 before anything starts. Started, the learner
    would update (up to its limiter's slack) with no new data and overwrite
    the final checkpoint, the one that was evaluated."""
    from navctl.common import runfolder

    if resume and (done := runfolder.trained_steps(out)) >= cfg.total_steps:
        typer.echo(f"{out} is at its budget: {done} of {cfg.total_steps} env steps trained, nothing to do "
                   f"(--resume --steps N trains on to N)")
        raise typer.Exit(0)


def torch_threads(role: str, others: int, requested: Optional[int], update_threads: int = 1):
    """This process's torch threads (navctl.common.threads), decided and
    applied before torch is imported, and said on the first line."""
    from navctl.common.threads import start

    return start(role, others, requested, typer.echo, update_threads)


def check_device(name: str) -> str:
    """A torch device this machine has, or one line and exit 2."""
    from navctl.learner.core import check_device as check

    return or_fail(check, name)


def diverged(e: Exception) -> None:
    """Training that cannot go on (updates keep failing): one line, exit 1."""
    say_error(f"training stopped: {e}")
    raise typer.Exit(1)


def give_evaluation(doc: dict, as_json: bool, out: Optional[Path]) -> None:
    """One evaluation result (`navctl eval`, `env rollout`), as give_result gives it."""
    from navctl.common.evaluation import summary

    give_result(doc, as_json, out, lambda: [typer.echo(line) for line in summary(doc)])
