"""The `navctl` command line: every command, by group, wired to its face.

The faces live in their rooms (`*/commands.py`); this module only puts
them together, plus the commands that span every side: `train` (learner
and actors on one machine), `experiment` (the paper's protocol) and the
benchmarks that run learner and actors together. Heavy imports (pybullet,
torch, zenoh) happen inside the commands, so `navctl --help` is instant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navctl.actors import commands as actors
from navctl.clikit import (MAX_LOCAL_ACTORS, AlgoOpt, JsonOpt, OutOpt, PresetOpt, RunVariantOpt, SetOpt, VariantOpt,
                           bounded, check_device, command_group, diverged, fail, give_result, or_fail, parse_sets,
                           run_config, say_error, scenes, stop_if_trained, stop_on_signals, torch_threads)
from navctl.common.sim import commands as sim
from navctl.common.threads import busy_beside_learner, learner_update_threads
from navctl.common.wire import commands as wire
from navctl.deploy import commands as deploy
from navctl.learner import commands as learner

app = command_group("navctl: train HTARADrQ UAV navigation policies and fly them.", add_completion=False,
                    pretty_exceptions_show_locals=False)
env_app = command_group("The pybullet UAV environments (scenes A, B, C).")
learner_app = command_group("The central learner of distributed training.")
bench_app = command_group("Benchmarks: print figures (--json prints them as JSON, --out FILE writes them).")
plot_app = command_group("Figures of the paper from runs and evaluations (PNG).")
experiment_app = command_group("The paper's experiments, on A, B, C and on their harder levels: resumable protocols.")
for group, name in ((env_app, "env"), (learner_app, "learner"), (bench_app, "bench"), (plot_app, "plot"),
                    (deploy.deploy_app, "deploy"), (experiment_app, "experiment")):
    app.add_typer(group, name=name)

# the table of contents: (group, command name, face)
FACES = [
    (env_app, "list", sim.env_list), (env_app, "show", sim.env_show), (env_app, "rollout", sim.env_rollout),
    (app, "demo", sim.demo), (learner_app, "up", learner.learner_up), (app, "actors", actors.actors_cmd),
    (app, "eval", learner.eval_cmd), (app, "export", deploy.export), (app, "models", deploy.models_cmd),
    (plot_app, "curves", learner.plot_curves), (plot_app, "bars", learner.plot_bars),
    (plot_app, "attention", learner.plot_attention), (plot_app, "hierarchy", learner.plot_hierarchy),
    (app, "router", wire.router),
    (app, "zenoh-config", wire.zenoh_config_cmd), (app, "status", wire.status), (bench_app, "env", sim.bench_env),
    (bench_app, "learner", learner.bench_learner), (bench_app, "time-to-success", learner.bench_time_to_success),
    (bench_app, "gpu", learner.bench_gpu), (bench_app, "deploy", deploy.bench_deploy),
]
for group, name, face in FACES:
    group.command(name)(face)


def train(algo: Optional[str] = AlgoOpt,
          env: Optional[str] = typer.Option(None, "--env", "-e", help="scene(s): A, B, C, open; A,B,C spreads "
                                            "actors (default A; on --resume the run's own)"),
          preset: Optional[str] = PresetOpt, variant: Optional[str] = RunVariantOpt,
          steps: Optional[int] = typer.Option(None, help="env steps (default: the preset's)"),
          seed: Optional[int] = typer.Option(None, help="default 0; on --resume the run's own"),
          out: Path = typer.Option(..., "--out", "-o"),
          resume: bool = typer.Option(False, help="continue the run in --out from its last checkpoint"),
          actors: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--actors", help="actor processes on this machine"),
          serial: bool = typer.Option(False, "--serial", help="Algorithm 1 in this one process, no bus"),
          free_running: bool = typer.Option(False, help="update as fast as possible (no insert ratio)"),
          threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="the learner's torch threads "
                                                "(default: the cores less the actor processes started "
                                                "beside it, at least 1; with --serial every core)"),
          device: str = typer.Option("cpu", help="torch device of the updates (cuda on a GPU host)"),
          sets: list[str] = SetOpt) -> None:
    """Train one algorithm: a learner and N local actor processes over a
    loopback Zenoh bus (no router), or with --serial the one-process loop."""
    from navctl.common import runfolder
    from navctl.common.algorithm import checkpoint
    from navctl.learner.core import TrainingDiverged

    env, seed = or_fail(runfolder.scenes_and_seed, out, resume, env, seed)
    envs = scenes(env, None if serial else actors)
    cfg = run_config(algo, preset, steps, sets, resume, out, variant)
    stop_if_trained(cfg, out, resume)
    if serial and (len(envs) > 1 or device != "cpu"):
        fail("--serial flies one scene on the CPU; several scenes or a GPU need actors")
    stop = stop_on_signals()
    from navctl.common.algorithm.config import PRESETS, named, variant_of

    typer.echo(f"train {cfg.algo.name} on {env} ({named(PRESETS, cfg)} preset, {variant_of(cfg)} variant, "
               f"{cfg.height}x{cfg.width}, batch {cfg.batch_size}, replay ratio {cfg.replay_ratio:g}"
               + (f", master ratio {cfg.master_ratio:g}" if cfg.algo.hierarchical and cfg.master_ratio else "")
               + (f", layouts 0-{cfg.layouts - 1}" if cfg.layouts > 1 else "")
               + (f", goal distance as {cfg.distance_input}(d / scale)" if cfg.distance_input != "linear" else "")
               + (f", {cfg.greedy_episodes:.0%} of episodes flown greedy" if cfg.greedy_episodes else "")
               + (", progress rewarded along the free path" if cfg.progress_reward == "path" else "")
               + f") for {cfg.total_steps} steps -> {out}"
               + ("" if serial else f" with {actors} actor process(es)"))
    if serial:
        torch_threads("serial", 0, threads)
    else:
        torch_threads("learner", busy_beside_learner(actors, len(set(envs))), threads,
                      learner_update_threads(cfg.algo.hierarchical))
    check_device(device)
    try:
        runfolder.claim(out)   # the last check: nothing is written before it
        if serial:
            from navctl.learner.serial import train_serial

            train_serial(cfg, envs[0], out, seed=seed, resume=resume, log=typer.echo, stop=stop.is_set)
        else:
            from navctl.local import train_local

            train_local(cfg, envs, out, seed, resume, actors, free_running, device, stop, typer.echo)
    except (checkpoint.CheckpointError, runfolder.RunError) as e:
        fail(str(e))
    except TrainingDiverged as e:
        diverged(e)


def bench_transport(actors: str = typer.Option("1,2,4", help="receiver counts for the weight broadcast"),
                    as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Transitions/s one learner ingests (36x64 and 144x256) and weight-broadcast
    latency to 1, 2, 4 actor processes (cpu and paper networks)."""
    from navctl.bus_bench import bench_transport as run

    report = run(tuple(int(n) for n in actors.split(",")))

    def summary() -> None:
        for r in report["ingestion"]:
            typer.echo(f"ingest {r['frames']}: {r['transitions_per_s']:,.0f} transitions/s ({r['mb_per_s']:.0f} MB/s "
                       f"of frames), {r['inserted']}/{r['transitions']} inserted, {r['lost_batches']} batches lost")
        for r in report["broadcast"]:
            typer.echo(f"weights {r['preset']} ({r['weights_mb']:.1f} MB) to {r['actors']} actor(s): "
                       f"median {r['latency_ms_median']:.1f} ms, max {r['latency_ms_max']:.1f} ms (received and loaded)")

    give_result(report, as_json, out, summary)


def bench_system(env: str = typer.Option("A", "--env"), actors: str = typer.Option("1,2,4"),
                 seconds: float = bounded(60.0, (0.1, 3600.0), help="per actor count"), variant: str = VariantOpt,
                 threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="the learner's torch threads "
                                                       "(default: as `navctl train` decides for each count)"),
                 sets: list[str] = SetOpt,
                 as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Learner + N actors training (cpu preset, with --set overrides such as
    replay_ratio=0.25): aggregate env steps/s, updates/s, policy lag; and an
    actor's speed against the bare env."""
    from navctl.common.algorithm.config import preset as make_preset

    counts = tuple(int(n) for n in actors.split(","))
    overrides = parse_sets(sets)
    try:
        make_preset("cpu", "htaradrq", variant, **overrides)
    except (ValueError, TypeError) as e:
        fail(str(e))
    torch_threads("bench system", max(counts), threads)   # each run sets its learner's own count, as train would
    from navctl.bus_bench import bench_system as run
    from navctl.learner.core import TrainingDiverged

    try:
        report = run(env, counts, seconds, variant, threads, overrides)
    except TrainingDiverged as e:
        diverged(e)

    def summary() -> None:
        for r in report["training"]:
            typer.echo(f"{r['actors']} actor(s), learner on {r['learner_threads']} thread(s), {r['variant']} variant, "
                       f"replay ratio {r['replay_ratio']:g}: "
                       f"{r['env_steps_per_s']:.1f} env steps/s, {r['updates_per_s']:.1f} "
                       f"updates/s, policy lag {r['policy_lag']:.0f} versions")
        typer.echo(f"one actor, learner idle: {report['idle_learner_actor_steps_per_s']:.0f} steps/s vs bare env "
                   f"{report['bare_env_steps_per_s']:.0f} (ratio {report['actor_bus_ratio']:.2f}, goal >= 0.9)")

    give_result(report, as_json, out, summary)


ExpRootOpt = typer.Option(None, "--root", help="one folder per run under here (default runs/PROTOCOL)")
BudgetOpt = typer.Option(None, "--budget", min=1, help="env steps every run gets (default the protocol's: "
                         "paper 100,000, hard 60,000)")
RecordOpt = typer.Option(None, "--record", help="a report's results.json (the repository's: "
                         "docs/results/PROTOCOL/results.json): runs finished there count as finished here")
ProtocolOpt = typer.Option("paper", "--protocol", help="paper (A, B, C as the paper has them) or hard "
                           "(A-hard and B-hard, with 95 % intervals and a verdict per claim)")


def _protocol(name: str, root: Optional[Path], budget: Optional[int]) -> tuple[Path, int]:
    """The run root and budget, the protocol's defaults where not given."""
    from navctl.experiment import PROTOCOLS

    if name not in PROTOCOLS:
        fail(f"unknown protocol {name!r}; known: {', '.join(PROTOCOLS)}")
    return root or Path("runs") / name, budget or PROTOCOLS[name].budget


def _record(path: Optional[Path], name: str):
    from navctl.experiment import recorded

    if path is None:
        return {}
    try:
        return recorded(path, protocol_name=name)
    except ValueError as e:
        fail(str(e))


def _selected(name: str, only: Optional[str], group: Optional[str]):
    from navctl.experiment import protocol

    runs = protocol(name)
    if only:
        # The order given is the order trained: a user finishing a half-done
        # run before starting the next one says so by naming it first.
        by_name = {r.name: r for r in runs}
        names = list(dict.fromkeys(n.strip() for n in only.split(",") if n.strip()))
        unknown = [n for n in names if n not in by_name]
        if unknown:
            fail(f"not in the {name} protocol: {', '.join(unknown)} (see `navctl experiment plan --protocol {name}`)")
        runs = [by_name[n] for n in names]
    if group:
        runs = [r for r in runs if r.group == group]
    return runs


def experiment_plan(root: Optional[Path] = ExpRootOpt, budget: Optional[int] = BudgetOpt,
                    record: Optional[Path] = RecordOpt, name: str = ProtocolOpt,
                    as_json: bool = typer.Option(False, "--json")) -> None:
    """Every run of the protocol, with how far it has got (here, or on the
    record where this machine holds less of it)."""
    from navctl.experiment import finished, standing

    root, budget = _protocol(name, root, budget)
    recorded = _record(record, name)
    rows = []
    for spec in _selected(name, None, None):
        row, rec = standing(root, spec, recorded)
        rows.append({**row, "source": str(root if rec is None else record)})
    if as_json:
        typer.echo(json.dumps({"protocol": name, "root": str(root), "budget": budget, "runs": rows}, indent=2))
        return
    typer.echo(f"{'run':<40}{'group':<10}{'trains on':<10}{'steps':>9}  tests")
    for r in rows:
        tests = ", ".join(r["tests_done"]) or "-"
        where = "" if r["source"] == str(root) else "  (on record)"
        typer.echo(f"{r['name']:<40}{r['group']:<10}{r['env']:<10}{r['steps']:>9}  {tests}{where}")
    done = sum(finished(r, budget) for r in rows)
    typer.echo(f"{done}/{len(rows)} runs of the {name} protocol complete at a budget of {budget:,} env steps ({root}"
               + (f", {record})" if record else ")"))


def experiment_run(root: Optional[Path] = ExpRootOpt, budget: Optional[int] = BudgetOpt, name: str = ProtocolOpt,
                   only: Optional[str] = typer.Option(None, help="comma list of run names, trained in "
                                                      "that order"),
                   group: Optional[str] = typer.Option(None, help="main, ablation, joint or baseline"),
                   actors: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--actors", help="actor processes per run"),
                   jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="runs trained at the same time, "
                                            "each logging to ROOT/NAME.log"),
                   episodes: int = typer.Option(100, "--test-episodes", min=1, help="final test episodes per scene"),
                   hours: Optional[float] = bounded(None, (0.0, 10_000.0, True), help="wall-clock limit: then every run "
                                                         "checkpoints and stops, as on Ctrl-C"),
                   threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="each run's learner torch "
                                                    "threads (default: train's own choice with one job, an equal "
                                                    "share of the cores with several)"),
                   record: Optional[Path] = RecordOpt) -> None:
    """Train (or resume) each selected run to the budget and write its final
    tests; Ctrl-C (or --hours running out) stops every run with a checkpoint,
    run again to continue (on another machine: copy the run folders there
    first). A run finished on --record is not trained again unless --only
    names it."""
    from navctl.experiment import Launcher, finished, run_all, standing, stop_after

    root, budget = _protocol(name, root, budget)
    recorded = _record(record, name)
    named = {n.strip() for n in only.split(",")} if only else set()
    specs = []
    for spec in _selected(name, only, group):
        row, rec = standing(root, spec, recorded)
        if rec is not None and finished(row, budget) and spec.name not in named:
            typer.echo(f"{spec.name}: finished on the record ({record}), skipped (--only {spec.name} reruns it)")
        else:
            specs.append(spec)
    launch = Launcher(actors=actors, episodes=episodes, threads=threads, stop=stop_on_signals())
    if hours is not None:
        stop_after(launch.stop, hours, typer.echo)
    done = run_all(root, specs, budget, launch, jobs, typer.echo)
    if not done:
        raise typer.Exit(1)


def experiment_ship(name: str = typer.Option(..., "--run", help="a single-scene training run: a protocol's "
                                             "(e.g. htaradrq-B-s0) or any run folder under --root"),
                    out: Path = typer.Option(..., "--out", "-o", help="the model folder, e.g. models/htaradrq-B-cpu"),
                    root: Optional[Path] = ExpRootOpt,
                    candidates: int = typer.Option(5, min=1, help="newest checkpoints to choose from"),
                    episodes: int = typer.Option(100, min=1, help="validation and test episodes (of layout 0)"),
                    layout_episodes: int = typer.Option(10, min=1, max=1000, help="a run trained on many layouts: "
                                                        "episodes per unseen layout it is chosen and tested on")
                    ) -> None:
    """Pick a run's best recent checkpoint on validation episodes (never the
    test's), export it policy-only, test it and write EVAL.json beside it
    (with the run's algorithm, variant and how it was trained). A run trained
    on many layouts is chosen on layouts 2000-2014 and tested on 1000-1019
    too, none of which it flew."""
    from navctl.common.algorithm.checkpoint import CheckpointError
    from navctl.experiment import find_run, ship

    spec = find_run(name)
    try:
        ship(root or Path("runs") / (spec.protocol if spec else "paper"), name, out, candidates, episodes,
             layout_episodes, typer.echo)
    except (ValueError, CheckpointError) as e:
        fail(str(e))


def experiment_report(root: Optional[Path] = ExpRootOpt, budget: Optional[int] = BudgetOpt, name: str = ProtocolOpt,
                      out: Path = typer.Option(..., "--out", "-o", help="the report's folder (the repository's: "
                                               "docs/results/PROTOCOL)")) -> None:
    """paper: Fig. 5 curves, Fig. 6 bars, Tables II and III (beside the
    paper's), unseen layouts and the joint run; hard: each policy's success
    with a 95 % interval and a verdict on each of the paper's claims; both
    from the runs that have finished."""
    from navctl.experiment import report

    root, budget = _protocol(name, root, budget)
    try:
        if name == "paper":
            r = report(root, out, budget)
        else:
            from navctl.claims import hard_report

            r = hard_report(root, out, budget)
    except ValueError as e:
        fail(str(e))
    typer.echo(f"wrote {r['report']} ({len(r['missing'])} run(s) not finished at this budget)")


for group, name, face in [(app, "train", train), (bench_app, "transport", bench_transport),
                          (bench_app, "system", bench_system), (experiment_app, "plan", experiment_plan),
                          (experiment_app, "run", experiment_run), (experiment_app, "ship", experiment_ship),
                          (experiment_app, "report", experiment_report)]:
    group.command(name)(face)


def main() -> None:
    """The `navctl` command. A path that cannot be read or written (a
    missing folder, no permission, a full disk) ends it with one line naming
    the path and exit status 2, as other bad input does, not a traceback."""
    import sys

    try:
        app()
    except OSError as e:
        say_error(str(e))
        sys.exit(2)


if __name__ == "__main__":
    main()
