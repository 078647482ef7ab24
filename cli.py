"""The `navctl` command line: the only module that knows every side.

Heavy imports (pybullet, torch, zenoh) happen inside the commands, so
`navctl --help` is instant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import ConnectOpt, InsecureOpt, ZenohConfigOpt, bounded, command_group
from navctl.clikit import default_connect as _default_connect
from navctl.clikit import fail as _fail
from navctl.clikit import say_error
from navctl.clikit import stop_on_signals as _stop_on_signals
from navctl.clikit import JsonOpt, OutOpt, give_result, progress
from navctl.deploy.commands import deploy_app

app = command_group("navctl: train HTARADrQ UAV navigation policies and fly them.", add_completion=False,
                    pretty_exceptions_show_locals=False)
env_app = command_group("The pybullet UAV environments (scenes A, B, C).")
bench_app = command_group("Benchmarks: print figures, optionally write JSON.")
plot_app = command_group("Figures of the paper from runs and evaluations (PNG).")
app.add_typer(env_app, name="env")
app.add_typer(bench_app, name="bench")
app.add_typer(plot_app, name="plot")
app.add_typer(deploy_app, name="deploy")
experiment_app = command_group("The paper's experiments on A, B, C: one resumable protocol.")
app.add_typer(experiment_app, name="experiment")

# actor processes one command starts on one host: each is a pybullet scene and a
# policy (~150 MB); a larger fleet is several hosts' `navctl actors`
MAX_LOCAL_ACTORS = 128
EnvOpt = typer.Option("A", "--env", "-e", help="scene: A, B, C, open (or its name / gymnasium id)")
SeedOpt = typer.Option(0, "--seed", help="seed of the first episode (episode k uses seed+k)")
LayoutOpt = typer.Option(0, "--layout-seed", help="layout of the scene; other seeds give unseen layouts")


def _make_env(scene: str, height: int, width: int, layout_seed: int):
    from navctl.common.env import UAVNavEnv

    try:
        return UAVNavEnv(scene, height=height, width=width, layout_seed=layout_seed)
    except ValueError as e:
        _fail(str(e))


@env_app.command("list")
def env_list(as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table")) -> None:
    """The scenes, their gymnasium ids and parameters."""
    from dataclasses import asdict

    from navctl.common.envconfig import EnvConfig
    from navctl.common.scenes import SCENES

    rows = []
    for spec in SCENES.values():
        env = _make_env(spec.key, 36, 64, 0)
        d = env.describe()
        env.close()
        rows.append({"key": spec.key, "id": spec.env_id, "name": spec.name, "size_m": d["size_m"],
                     "obstacles": d["obstacles"], "max_steps": d["max_steps"],
                     "flyable_area_m2": round(d["flyable_area_m2"], 1), "description": spec.description})
    if as_json:
        typer.echo(json.dumps({"scenes": rows, "defaults": asdict(EnvConfig())}, indent=2))
        return
    typer.echo(f"{'key':<5}{'gymnasium id':<27}{'size (m)':>10}{'obstacles':>10}{'max steps':>10}"
               f"{'flyable m2':>11}  description")
    for r in rows:
        size = f"{r['size_m'][0]:.0f}x{r['size_m'][1]:.0f}"
        typer.echo(f"{r['key']:<5}{r['id']:<27}{size:>10}{r['obstacles']:>10}{r['max_steps']:>10}"
                   f"{r['flyable_area_m2']:>11.0f}  {r['description']}")
    cfg = EnvConfig()
    typer.echo(f"\nall scenes: depth {cfg.height}x{cfg.width} (any HxW by --height/--width), "
               f"{cfg.hfov_deg:.0f} deg HFOV, range {cfg.far:.0f} m; speed {cfg.speed} m/s, "
               f"step {cfg.dt} s, yaw rate +-{cfg.yaw_rate_max_deg:.0f} deg/s (lag {cfg.yaw_lag_tau} s), "
               f"altitude {cfg.altitude} m, UAV radius {cfg.uav_radius} m, "
               f"arrival radius {cfg.arrival_radius} m, start-goal >= {cfg.min_separation} m; "
               f"starts and goals lie in the flyable area (a {cfg.passage_radius} m probe fits)")


@env_app.command("show")
def env_show(env: str = EnvOpt, out: Path = typer.Option(Path("env.png"), "--out", "-o"),
             seed: int = SeedOpt, layout_seed: int = LayoutOpt,
             steps: int = typer.Option(12, help="steps flown before the picture"),
             policy: str = typer.Option("greedy", help="who flies them: greedy, random or planner"),
             height: int = 144, width: int = 256) -> None:
    """Top view and one depth frame, side by side, as a PNG."""
    from navctl.common.baselines import make_baseline
    from navctl.common.figures import env_figure

    e = _make_env(env, height, width, layout_seed)
    obs, info = e.reset(seed=seed)
    try:
        pilot = make_baseline(policy, e, seed)
    except ValueError as err:
        _fail(str(err))
    for _ in range(steps):
        obs, _, terminated, truncated, info = e.step(pilot.act(obs))
        if terminated or truncated:
            break
    depth_m = obs["depth"][0] * (e.cfg.max_range or e.cfg.far)
    title = (f"{e.scene.key}: {e.scene.name} (layout {layout_seed}, episode seed {seed}, {policy}) - "
             f"step {info['step']}, {info['outcome']}, {info['distance']:.1f} m to goal")
    env_figure(e.top_view(), depth_m, title, out, e.cfg.max_range or e.cfg.far)
    e.close()
    typer.echo(f"wrote {out}")


@env_app.command("rollout")
def env_rollout(env: str = EnvOpt,
                policy: str = typer.Option("greedy", help="random or greedy"),
                episodes: int = typer.Option(20, min=1), seed: int = SeedOpt,
                layout_seed: int = LayoutOpt, height: int = 144, width: int = 256,
                as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Fly a baseline policy and print its success / collision / timeout rates."""
    from navctl.common.baselines import make_baseline, run_episodes

    e = _make_env(env, height, width, layout_seed)
    try:
        pol = make_baseline(policy, e, seed)
    except ValueError as err:
        _fail(str(err))
    result = run_episodes(e, pol, episodes, seed)
    e.close()
    _report({"env": e.scene.key, "policy": policy, "seed": seed, "layout_seed": layout_seed,
             **result.to_dict()}, as_json, out)


@bench_app.command("env")
def bench_env(as_json: bool = JsonOpt, out: Optional[Path] = OutOpt,
              scenes: str = typer.Option("A,B,C", help="comma-separated scenes"),
              steps: int = typer.Option(600, help="steps per scene at 144x256 (5x that at 36x64)")) -> None:
    """Env steps/s per scene at 144x256 and 36x64, against the bare pybullet render."""
    from navctl.common.env_bench import bench_env as run, format_table

    report = run(tuple(s.strip() for s in scenes.split(",") if s.strip()), steps, 5 * steps)
    give_result(report, as_json, out, lambda: typer.echo(format_table(report)))


def _parse_sets(sets: list[str]) -> dict:
    """--set key=value overrides of TrainConfig fields (values parsed as JSON
    when they parse, else kept as strings); net.key=value for NetConfig."""
    out: dict = {}
    for item in sets:
        if "=" not in item:
            _fail(f"--set wants key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("net."):
            out.setdefault("net", {})[key[4:]] = value
        else:
            out[key] = value
    return out


def _config(algo: str, preset: str, steps: Optional[int], sets: list[str], resume: bool, out: Path,
            variant: str = "paper"):
    """The run's TrainConfig: a preset in a variant with --set overrides, or on
    --resume the checkpoint's own config with them (networks cannot change
    then; the variant is in the config's fields)."""
    from dataclasses import asdict

    from navctl.common import checkpoint
    from navctl.common.config import TrainConfig, preset as make_preset

    overrides = _parse_sets(sets)
    if steps is not None:
        overrides["total_steps"] = steps
    try:
        if resume:
            old = checkpoint.config_of(out).to_dict()
            net = {**old["net"], **overrides.pop("net", {})}
            cfg = TrainConfig.from_dict({**old, **overrides, "net": net})   # refuses unknown keys, validates
            if asdict(cfg.net) != old["net"]:
                _fail("--resume keeps the run's networks: net.* cannot change")
        else:
            cfg = make_preset(preset, algo, variant, **overrides)
    except (ValueError, TypeError, checkpoint.CheckpointError) as e:
        _fail(str(e))
    return cfg


def _scenes_and_seed(out: Path, resume: bool, env: Optional[str], seed: Optional[int]) -> tuple[str, int]:
    """What a run flies and its seed: the options (default A, 0), or on
    --resume the run's own from its run.json. A resumed run keeps them: an
    --env or --seed that differs is refused (a B run resumed on A would go on
    learning A under B's name)."""
    if not resume:
        return env or "A", 0 if seed is None else seed
    from navctl.common import runfolder

    try:
        meta = runfolder.read(out)
    except runfolder.RunError as e:
        _fail(f"--resume needs the run's scenes and seed: {e}")
    saved_env, saved_seed = meta.env, meta.seed
    if env is not None and _envs(env) != _envs(saved_env):
        _fail(f"{out} trains on {saved_env}: --resume keeps its scenes (--env {env} refused)")
    if seed is not None and seed != saved_seed:
        _fail(f"{out} has seed {saved_seed}: --resume keeps it (--seed {seed} refused)")
    return saved_env, saved_seed


def _envs(env: str, actors: int | None = None) -> list[str]:
    """The scenes of a comma list, checked here so a bad name fails before any
    work; with `actors`, checked that they fly every scene (actor i flies
    scene i mod the number of scenes, so fewer actors leave scenes unflown)."""
    from navctl.common.scenes import scene_spec

    envs = [e.strip() for e in env.split(",") if e.strip()]
    if not envs:
        _fail("--env names no scene")
    for e in envs:
        try:
            scene_spec(e)
        except ValueError as err:
            _fail(str(err))
    scenes = len(dict.fromkeys(envs))
    if actors is not None and actors < scenes:
        _fail(f"{actors} actor(s) cannot fly {scenes} scenes ({env}): actor i flies scene i mod {scenes}, "
              f"so give at least {scenes} actors")
    return envs


def _run_name(out: Path) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_-]", "-", out.resolve().name)[:64] or "run"


def _threads(role: str, others: int, requested: Optional[int]):
    """Decide and apply this process's torch threads (navctl.common.threads)
    before torch is imported, and say so on the start-up line."""
    from navctl.common.threads import apply, decide

    plan = apply(decide(role, others, requested))
    typer.echo(plan.line())
    return plan


def _train_others(actors: int, scenes: int) -> int:
    """Busy processes `navctl train` starts beside its learner: the actors and
    one evaluation actor per scene."""
    return actors + scenes


def _check_device(device: str) -> None:
    """A torch device this machine has, or one line and exit 2."""
    import torch

    try:
        dev = torch.device(device)
    except RuntimeError as e:
        _fail(f"--device {device}: {e}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        _fail(f"--device {device}: this machine has no CUDA device (torch {torch.__version__})")
    if dev.type not in ("cpu", "cuda"):
        _fail(f"--device {device}: use cpu or cuda")


RunOpt = typer.Option(..., "--run", help="the run's name on the bus (letters, digits, _ and -)")
AlgoOpt = typer.Option("htaradrq", help="sac, drq, adrq, taradrq, htaradrq or switches a+b")
SetOpt = typer.Option([], "--set", help="override a config field: key=value or net.key=value")
VariantOpt = typer.Option("paper", "--variant", help="paper (the paper's update) or fast (one augmented view "
                          "each, Eq. 2's estimates on one target trunk: README, \"Learner speed\")")


@app.command()
def train(algo: str = AlgoOpt,
          env: Optional[str] = typer.Option(None, "--env", "-e", help="scene(s): A, B, C, open; A,B,C spreads "
                                            "actors (default A; on --resume the run's own)"),
          preset: str = typer.Option("cpu", help="cpu or paper"), variant: str = VariantOpt,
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
    from navctl.common import checkpoint, runfolder
    from navctl.learner.core import TrainingDiverged

    env, seed = _scenes_and_seed(out, resume, env, seed)
    envs = _envs(env, None if serial else actors)
    cfg = _config(algo, preset, steps, sets, resume, out, variant)
    if serial and (len(envs) > 1 or device != "cpu"):
        _fail("--serial flies one scene on the CPU; several scenes or a GPU need actors")
    stop = _stop_on_signals()
    from navctl.common.config import variant_of

    typer.echo(f"train {cfg.algo.name} on {env} ({preset} preset, {variant_of(cfg)} variant, {cfg.height}x"
               f"{cfg.width}, batch {cfg.batch_size}, replay ratio {cfg.replay_ratio:g}) for {cfg.total_steps} "
               f"steps -> {out}"
               + ("" if serial else f" with {actors} actor process(es)"))
    _threads("serial" if serial else "learner", 0 if serial else _train_others(actors, len(set(envs))), threads)
    _check_device(device)
    try:
        if serial:
            from navctl.learner.serial import train_serial

            train_serial(cfg, envs[0], out, seed=seed, resume=resume, log=typer.echo, stop=stop.is_set)
        else:
            _train_distributed(cfg, envs, out, seed, resume, actors, free_running, device, stop)
    except (checkpoint.CheckpointError, runfolder.RunError) as e:
        _fail(str(e))
    except TrainingDiverged as e:
        _diverged(e)


def _diverged(e: Exception) -> None:
    """Training that cannot go on (updates keep failing): one line, exit 1."""
    say_error(f"training stopped: {e}")
    raise typer.Exit(1)


def _train_distributed(cfg, envs: list[str], out: Path, seed: int, resume: bool, n: int, free_running: bool,
                       device: str, stop) -> None:
    """One machine: the learner listens on a free loopback port, a supervisor
    thread keeps N actors (and one evaluation actor per scene) connected to it."""
    import threading

    from navctl.actors.supervisor import Supervisor, actor_specs
    from navctl.common.bus import free_tcp_endpoint
    from navctl.learner.service import Learner, LearnerOptions

    endpoint = free_tcp_endpoint()
    run = _run_name(out)
    learner = Learner(cfg, LearnerOptions(run=run, out=out, listen=[endpoint], resume=resume,
                                          free_running=free_running, expect_evaluator=True, device=device),
                      ",".join(envs), seed, typer.echo)
    sup = Supervisor(actor_specs(run, envs, n, seed, [endpoint], None, evaluators=True), typer.echo)
    sup_stop = threading.Event()
    thread = threading.Thread(target=sup.run, args=(sup_stop,), name="supervisor", daemon=True)
    thread.start()
    try:
        learner.run(stop=stop.is_set)
    finally:
        sup_stop.set()
        thread.join(timeout=60)


learner_app = command_group("The central learner of distributed training.")
app.add_typer(learner_app, name="learner")


@learner_app.command("up")
def learner_up(run: str = RunOpt, algo: str = AlgoOpt, preset: str = typer.Option("cpu", help="cpu or paper"),
               variant: str = VariantOpt,
               env: str = typer.Option("A", "--env", help="scene(s) the actors fly (recorded in run.json)"),
               out: Path = typer.Option(..., "--out", "-o"),
               listen: list[str] = typer.Option([], "--listen", help="endpoint(s) (default tcp/127.0.0.1:7447 "
                                                "without --connect/--zenoh-config); tcp/0.0.0.0:7447 for other hosts"),
               connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
               resume: bool = typer.Option(False, help="continue the run in --out from its last checkpoint"),
               steps: Optional[int] = typer.Option(None, help="env steps (default: the preset's)"),
               seed: int = typer.Option(0), free_running: bool = typer.Option(False, help="ignore the insert ratio"),
               publish_every: int = typer.Option(20, min=1, help="sub updates between weight publications"),
               max_policy_lag: int = typer.Option(5000, min=0, help="drop batches acted this many versions ago"),
               checkpoint_every: float = bounded(300.0, (1.0, 86_400.0), help="seconds between checkpoints"),
               device: str = typer.Option("cpu", help="torch device of the updates (cuda on a GPU host)"),
               threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="torch threads (default: the "
                                                     "cores less --local-actors, at least 1)"),
               local_actors: int = bounded(0, (0, MAX_LOCAL_ACTORS), "--local-actors",
                                                help="actor processes you run on this host beside it "
                                                     "(`navctl actors`), so its threads leave them cores"),
               insecure: bool = InsecureOpt, sets: list[str] = SetOpt) -> None:
    """Serve a run: take experience from any number of actors, update, publish
    weights, checkpoint; until its env-step budget or SIGINT/SIGTERM."""
    import zenoh

    from navctl.common import checkpoint, runfolder
    from navctl.common import protocol as P
    from navctl.common.bus import Exposed, session_config
    from navctl.learner.core import TrainingDiverged
    from navctl.learner.service import LEARNER_EXPOSES, Learner, LearnerOptions

    try:
        P.check_name("run", run)
    except P.ProtocolError as e:
        _fail(str(e))
    cfg = _config(algo, preset, steps, sets, resume, out, variant)
    _envs(env)
    _threads("learner", local_actors, threads)
    _check_device(device)
    stop = _stop_on_signals()
    if not (listen or connect or zenoh_config):
        listen = ["tcp/127.0.0.1:7447"]
    opts = LearnerOptions(run=run, out=out, listen=listen, connect=connect, zenoh_config=zenoh_config,
                          resume=resume, free_running=free_running, publish_every=publish_every,
                          max_policy_lag=max_policy_lag, checkpoint_every_s=checkpoint_every, device=device,
                          insecure=insecure)
    try:
        session_config("peer", listen, connect, zenoh_config, insecure=insecure, exposes=LEARNER_EXPOSES)
        Learner(cfg, opts, env, seed, typer.echo).run(stop=stop.is_set)
    except (checkpoint.CheckpointError, runfolder.RunError, Exposed) as e:
        _fail(str(e))
    except TrainingDiverged as e:
        _diverged(e)
    except zenoh.ZError as e:
        _fail(f"cannot open the bus: {e}")


@app.command("actors")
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
    from navctl.common import protocol as P
    from navctl.common.bus import Exposed, session_config

    envs = _envs(env, n)
    connect = _default_connect(connect, zenoh_config)
    prefix = prefix or re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:48] or "actor"
    try:
        P.check_name("run", run)
        P.check_name("actor", f"{prefix}-{n}")
        # here, not in N restarting children
        session_config("peer", connect=connect, config_file=zenoh_config, insecure=insecure, exposes=ACTOR_EXPOSES)
    except (P.ProtocolError, Exposed) as e:
        _fail(str(e))
    except zenoh.ZError as e:
        _fail(f"bad bus options: {e}")
    stop = _stop_on_signals()
    specs = actor_specs(run, envs, n, seed, connect, str(zenoh_config) if zenoh_config else None,
                        evaluators, prefix, insecure)
    typer.echo(f"supervising {len(specs)} actor(s) of run {run!r} on {', '.join(envs)} -> "
               f"{', '.join(connect) or zenoh_config}")
    Supervisor(specs, typer.echo).run(stop)


@app.command()
def status(run: str = RunOpt,
           connect: list[str] = typer.Option([], "--connect", help="a learner or router (default "
                                             "tcp/127.0.0.1:7447, or the --zenoh-config file's)"),
           zenoh_config: Optional[Path] = ZenohConfigOpt,
           wait: float = bounded(3.0, (0.5, 600.0), help="seconds to listen for status and stats"),
           as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
           insecure: bool = InsecureOpt) -> None:
    """The learner (version, updates, replay fill, rates, lost batches, policy
    lag) and every live actor (host, pid, env, steps/s, applied version, restarts)."""
    import time
    from dataclasses import asdict

    import zenoh

    from navctl.common import protocol as P
    from navctl.common.bus import Exposed, open_session

    try:
        keys = P.Keys(run)
        session = open_session("peer", connect=_default_connect(connect, zenoh_config), config_file=zenoh_config,
                               insecure=insecure, exposes="forge the status this command shows")
    except (P.ProtocolError, Exposed) as e:
        _fail(str(e))
    except zenoh.ZError as e:
        _fail(f"cannot open the bus: {e}")
    learner: dict = {}
    stats: dict[str, P.ActorStats] = {}

    def keep(kind: str, into: dict):
        def callback(sample) -> None:
            try:
                msg = P.decode(sample.payload.to_bytes(), kind)
            except P.ProtocolError:
                return
            into[getattr(msg, "actor", "learner")] = msg
        return callback

    subs = [session.declare_subscriber(keys.learner_status, keep("learner_status", learner)),
            session.declare_subscriber(keys.stats_all, keep("stats", stats))]
    time.sleep(wait)
    alive = {P.actor_of(r.ok.key_expr) for r in session.liveliness().get(keys.alive_actors, timeout=2.0)
             if r.ok is not None}
    learner_alive = any(r.ok is not None for r in session.liveliness().get(keys.alive_learner, timeout=2.0))
    for s in subs:
        s.undeclare()
    session.close()
    doc = {"learner": asdict(learner["learner"]) if learner and learner_alive else None,
           "actors": [{"id": a, **{k: v for k, v in asdict(stats[a]).items() if k != "actor"}}
                      if a in stats else {"id": a} for a in sorted(alive)]}
    if as_json:
        typer.echo(json.dumps(doc))
    ln = doc["learner"]
    if ln is None and not doc["actors"]:  # a wrong address, run or credentials look just like this
        say_error(f"run {run}: nothing answered within {wait:g} s (no learner, no actor): check --connect, "
                  "--run and, on a secured bus, the credentials")
        raise typer.Exit(1)
    if as_json:
        return
    if ln is None:
        typer.echo(f"run {run}: no learner seen")
    else:
        rejects = ", ".join(f"{k} {v}" for k, v in sorted(ln["rejects"].items()))
        typer.echo(f"run {run}: learner {ln['algo']} v{ln['version']}  {ln['updates']} updates  "
                   f"{ln['env_steps']} env steps  replay {ln['replay_fill']:.0%}  {ln['updates_per_s']:.1f} upd/s  "
                   f"{ln['ingest_per_s']:.1f} steps/s in  lost {ln['lost_batches']}  stale {ln['stale_dropped']}  "
                   f"rejected {ln['rejected']}{f' ({rejects})' if rejects else ''}  policy lag {ln['policy_lag']:.0f}")
    typer.echo(f"{'actor':<24}{'host':<16}{'pid':>8} {'env':<6}{'steps/s':>8}{'version':>9}{'restarts':>9}"
               f"{'episodes':>9}{'success':>8}{'rejected':>9}")
    for a in doc["actors"]:
        if "pid" not in a:
            typer.echo(f"{a['id']:<24}(alive, no stats yet)")
            continue
        rate = a["successes"] / a["episodes"] if a["episodes"] else 0.0
        typer.echo(f"{a['id']:<24}{a['host'][:15]:<16}{a['pid']:>8} {a['env']:<6}{a['steps_per_s']:>8.1f}"
                   f"{a['applied_version']:>9}{a['restarts']:>9}{a['episodes']:>9}{rate:>8.0%}{a['rejected']:>9}")


@app.command("eval")
def eval_cmd(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c",
                                                  help="a run folder or one of its checkpoints"),
             env: str = EnvOpt, episodes: int = typer.Option(100, min=1), seed: int = SeedOpt,
             layout_seed: int = LayoutOpt,
             as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Evaluate a trained policy: success / collision / timeout rates (Fig. 6),
    flight steps of collision episodes (Table II), mean return."""
    from navctl.common import checkpoint
    from navctl.common.agent import AgentPolicy
    from navctl.common.baselines import run_episodes

    try:
        agent = checkpoint.load_agent(checkpoint_path, seed=seed)
    except checkpoint.CheckpointError as e:
        _fail(str(e))
    cfg = agent.cfg
    e = _make_env(env, cfg.height, cfg.width, layout_seed)
    result = run_episodes(e, AgentPolicy(agent), episodes, seed)
    e.close()
    doc = {"checkpoint": str(checkpoint.resolve(checkpoint_path)), "algo": cfg.algo.name, "env": e.scene.key,
           "seed": seed, "layout_seed": layout_seed, **result.to_dict()}
    _report(doc, as_json, out)


def _report(doc: dict, as_json: bool, out: Optional[Path]) -> None:
    """One evaluation result: a line for people or JSON for programs."""
    def summary() -> None:
        crash = doc["mean_collision_steps"]
        name = doc.get("algo") or doc.get("policy")
        typer.echo(f"{doc['env']} {name}: {doc['episodes']} episodes  success {doc['success_rate']:.0%}  "
                   f"collision {doc['collision_rate']:.0%}  timeout {doc['timeout_rate']:.0%}  "
                   f"mean return {doc['mean_return']:+.2f}  mean steps {doc['mean_steps']:.1f}  "
                   f"steps to crash {'-' if crash is None else f'{crash:.1f}'}"
                   + (f"  crashes out of the camera's view {doc['crashes_out_of_view']}"
                      if doc.get("crash_bearings_deg") else ""))

    give_result(doc, as_json, out, summary)


@bench_app.command("learner")
def bench_learner(preset: str = typer.Option("cpu", help="cpu or paper"),
                  algo: str = typer.Option("htaradrq"),
                  variant: str = typer.Option("paper", "--variant", help="variant(s), comma-separated: paper, "
                                              "fast; several are measured side by side"),
                  seconds: float = bounded(5.0, (0.1, 3600.0), help="seconds per round"),
                  rounds: int = typer.Option(3, min=1, help="rounds per code tree and variant, interleaved"),
                  device: str = typer.Option("cpu", help="cpu or cuda"),
                  threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="torch threads (default: "
                                                        "what `navctl train`'s learner takes on this machine)"),
                  against: Optional[Path] = typer.Option(None, "--against", help="another checkout of navctl "
                                                         "(e.g. `git worktree add /tmp/base main`): its paper "
                                                         "update measured in the same run, rounds interleaved"),
                  sets: list[str] = SetOpt,
                  as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Sub-policy and master updates per second for a preset (with --set
    overrides), GFLOP/s achieved beside the machine's rate on the same op,
    and speed-ups between variants or over another checkout."""
    from navctl.common.config import preset as make_preset

    variants = tuple(v.strip() for v in variant.split(",") if v.strip())
    overrides = _parse_sets(sets)
    try:
        for v in variants or ("",):
            make_preset(preset, algo, v, **overrides)
    except (ValueError, TypeError) as e:
        _fail(str(e))
    if against is not None and not (against / "learner" / "core.py").is_file():
        _fail(f"--against {against}: not a navctl checkout (no learner/core.py)")
    plan = _threads("bench learner", _train_others(2, 1), threads)
    _check_device(device)
    from navctl.learner.bench import bench_learner as run

    report = run(preset, algo, overrides, variants, seconds, rounds, device, plan.torch_threads, against)

    def summary() -> None:
        for r in report["results"]:
            master = "-" if r["master_updates_per_s"] is None else f"{r['master_updates_per_s']:.1f}"
            what = f"{algo} {preset}, {r['variant']}" + (f" ({r['tree']})" if r["tree"] != "this" else "")
            typer.echo(f"{what}: {r['sub_updates_per_s']:.1f} sub-policy updates/s, {master} master updates/s "
                       f"(median of {rounds} rounds, {r['device_name']}, {r['torch_threads']} thread(s)), "
                       f"{r['sub_page_faults_per_update']:.0f} page faults per update")
            if "sub_gflop_per_update" in r:
                typer.echo(f"  batch {r['batch_size']}, {r['height']}x{r['width']}, K={r['averaged_k']}, views "
                           f"{r['aug_views'][0]}+{r['aug_views'][1]}, {'one' if r['shared_target_trunk'] else 'K'} "
                           f"target trunk(s), encoder {r['encoder_dtype']}: {r['sub_gflop_per_update']:.2f} GFLOP per "
                           f"update ({r['sub_conv_share']:.0%} convolutions), {r['sub_gflops']:.1f} GFLOP/s achieved = "
                           f"{r['sub_share_of_conv_peak']:.0%} of the same conv alone ({r['conv_gflops']:.1f}; a "
                           f"float32 matmul {r['matmul_gflops']:.1f})")
            if "sub_speedup" in r:
                typer.echo(f"  speed-up over {r['speedup_against']}: {r['sub_speedup']:.2f}x sub-policy"
                           + (f", {r['master_speedup']:.2f}x master" if "master_speedup" in r else "")
                           + " (median of per-round ratios)")

    give_result(report, as_json, out, summary)


@bench_app.command("time-to-success")
def bench_time_to_success(workdir: Path = typer.Option(..., "--workdir", help="a new folder for the run and its log"),
                          env: str = typer.Option("A", "--env"),
                          target: float = bounded(0.9, (0.0, 1.0), help="success rate to reach"),
                          minutes: float = bounded(15.0, (0.5, 24 * 60.0), help="wall-clock limit"),
                          variant: str = VariantOpt,
                          actors: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--actors"),
                          eval_every: int = typer.Option(1000, min=100, help="env steps between evaluations "
                                                         "(the main job's 5,000 gives one point in 10 minutes)"),
                          eval_episodes: int = typer.Option(40, min=1, max=1000),
                          sets: list[str] = SetOpt,
                          label: Optional[str] = typer.Option(None, help="this run's name in the figure"),
                          compare: list[Path] = typer.Option([], "--compare", help="earlier results (JSON) drawn "
                                                             "beside this one"),
                          as_json: bool = JsonOpt, out: Optional[Path] = OutOpt,
                          png: Optional[Path] = typer.Option(None, "--png", help="the curve against wall-clock "
                                                             "minutes")) -> None:
    """Wall-clock time until the main job (`make run`: HTARADrQ, cpu preset,
    a local learner and N actors) reaches a success rate on a scene; the
    success-against-time curve as JSON and PNG."""
    from navctl.learner.time_bench import time_to_success

    _envs(env)
    earlier = {}
    for path in compare:
        try:
            doc = json.loads(path.read_text())
            earlier[doc.get("label") or path.stem] = [(p["seconds"], p["success_rate"]) for p in doc["curve"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            _fail(f"--compare {path}: not a time-to-success result ({e})")
    train_args = ("--algo", "htaradrq", "--preset", "cpu", "--variant", variant, "--actors", str(actors),
                  "--set", f"eval_every={eval_every}", "--set", f"eval_episodes={eval_episodes}",
                  *[a for item in sets for a in ("--set", item)])
    try:
        report = time_to_success(workdir, env, target, minutes, train_args, progress(as_json))
    except FileExistsError as e:
        _fail(str(e))
    report["label"] = label or " ".join([variant, *sets])
    got = report["time_to_target_s"]
    if png is not None:
        from navctl.common.figures import time_curves_figure

        runs = {**earlier, report["label"]: [(p["seconds"], p["success_rate"]) for p in report["curve"]]}
        time_curves_figure(runs, target, png, f"time to {target:.0%} success on {env}")
        progress(as_json)(f"wrote {png}")

    def summary() -> None:
        typer.echo(f"{report['label']}: " + (f"{target:.0%} on {env} after {got / 60:.1f} min "
                                              f"({report['steps_at_target']} env steps)" if got is not None else
                                              f"{target:.0%} on {env} not reached in {minutes:g} min")
                   + (f"; {report['env_steps_per_s']} env steps/s" if report["env_steps_per_s"] else ""))

    give_result(report, as_json, out, summary)


@bench_app.command("gpu")
def bench_gpu(workdir: Path = typer.Option(..., "--workdir", help="a new folder for the training run"),
              device: Optional[str] = typer.Option(None, help="default cuda where there is one, else cpu"),
              tiny: bool = typer.Option(False, "--tiny", help="tiny networks and frames: the path, not the figures "
                                        "(what the test suite runs on a CPU)"),
              actors: Optional[int] = typer.Option(None, "--actors", min=1, max=256,
                                                   help="default: the cores less 4, at most 12"),
              minutes: float = bounded(3.0, (0.1, 30.0), help="length of the training run"),
              as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """A GPU host's figures in one command (under ten minutes): paper and cpu
    preset updates/s, paper and fast variants, and a short training run's env
    steps/s with as many actors as the cores allow."""
    import torch

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    _check_device(device)
    plan = _threads("bench gpu", 0, None)
    from navctl.learner.gpu_bench import bench_gpu as run

    try:
        report = run(workdir, device, tiny, actors, minutes, plan.torch_threads, progress(as_json))
    except FileExistsError as e:
        _fail(str(e))

    def summary() -> None:
        for r in report["learner"]:
            typer.echo(f"{r['preset']} preset, {r['variant']}: {r['sub_updates_per_s']:.1f} sub-policy updates/s, "
                       f"{r['master_updates_per_s']:.1f} master updates/s on {r['device_name']} "
                       f"({r['sub_gflops']:.0f} GFLOP/s)")
        t = report["training"]
        typer.echo(f"training, cpu preset, {t['actors']} actors: {t.get('env_steps_per_s') or 0:.1f} env steps/s, "
                   f"{t.get('updates_per_s') or 0:.1f} updates/s (learner's last progress record)")

    give_result(report, as_json, out, summary)


@bench_app.command("transport")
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


@bench_app.command("system")
def bench_system(env: str = typer.Option("A", "--env"), actors: str = typer.Option("1,2,4"),
                 seconds: float = bounded(60.0, (0.1, 3600.0), help="per actor count"), variant: str = VariantOpt,
                 threads: Optional[int] = bounded(None, (1, 1024), "--threads", help="the learner's torch threads "
                                                       "(default: as `navctl train` decides for each count)"),
                 sets: list[str] = SetOpt,
                 as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Learner + N actors training (cpu preset, with --set overrides such as
    replay_ratio=0.25): aggregate env steps/s, updates/s, policy lag; and an
    actor's speed against the bare env."""
    from navctl.common.config import preset as make_preset

    counts = tuple(int(n) for n in actors.split(","))
    overrides = _parse_sets(sets)
    try:
        make_preset("cpu", "htaradrq", variant, **overrides)
    except (ValueError, TypeError) as e:
        _fail(str(e))
    _threads("bench system", max(counts), threads)   # each run sets its learner's own count, as train would
    from navctl.bus_bench import bench_system as run

    report = run(env, counts, seconds, variant, threads, overrides)

    def summary() -> None:
        for r in report["training"]:
            typer.echo(f"{r['actors']} actor(s), learner on {r['learner_threads']} thread(s), {r['variant']} variant, "
                       f"replay ratio {r['replay_ratio']:g}: "
                       f"{r['env_steps_per_s']:.1f} env steps/s, {r['updates_per_s']:.1f} "
                       f"updates/s, policy lag {r['policy_lag']:.0f} versions")
        typer.echo(f"one actor, learner idle: {report['idle_learner_actor_steps_per_s']:.0f} steps/s vs bare env "
                   f"{report['bare_env_steps_per_s']:.0f} (ratio {report['actor_bus_ratio']:.2f}, goal >= 0.9)")

    give_result(report, as_json, out, summary)


@bench_app.command("deploy")
def bench_deploy(samples: int = typer.Option(40, min=5, help="decisions timed per network and runtime"),
                 as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Observation -> command -> MAVLink latency on loopback (p50, p99), cpu
    and paper networks, torch and onnxruntime pilots; and inference per step."""
    from navctl.deploy.bench import bench_deploy as run
    from navctl.deploy.bench import summary as line

    report = run(samples, log=progress(as_json))

    def summary() -> None:
        for r in report["results"]:
            typer.echo(line(r))
        typer.echo(f"goal: p99 observation -> MAVLink below one control period ({report['control_period_ms']:.0f} ms): "
                   f"{'met' if report['goal_met'] else 'NOT met'}")

    give_result(report, as_json, out, summary)


@plot_app.command("curves")
def plot_curves(runs: list[Path] = typer.Argument(..., help="run folders (their metrics.jsonl)"),
                out: Path = typer.Option(Path("curves.png"), "--out", "-o"),
                metric: str = typer.Option("success_rate", help="an eval field: success_rate, mean_return, ..."),
                baseline: list[Path] = typer.Option([], help="eval / rollout JSON drawn as a horizontal line")) -> None:
    """Training curves (Fig. 5): evaluation `metric` against env steps, mean and
    spread across the seeds of each algorithm and scene."""
    from navctl.common.figures import curves_figure
    from navctl.learner.metrics import eval_curve

    groups: dict[str, list] = {}
    for run in runs:
        try:
            meta, points = eval_curve(run, metric)
        except ValueError as e:
            _fail(str(e))
        if points:
            mode = " (distributed)" if meta.get("mode") == "distributed" else ""
            groups.setdefault(f"{meta['algo']} on {meta['env']}{mode}", []).append(points)
    if not groups:
        _fail(f"no evaluation with {metric!r} in those runs")
    lines = {}
    for path in baseline:
        try:
            doc = json.loads(path.read_text())
            lines[f"{doc.get('algo') or doc['policy']} on {doc['env']}"] = float(doc[metric])
        except (OSError, ValueError, KeyError) as e:
            _fail(f"{path} is not an evaluation result with {metric!r}: {e}")
    curves_figure(groups, out, metric.replace("_", " "), f"evaluation {metric} during training", lines)
    typer.echo(f"wrote {out}")


@plot_app.command("bars")
def plot_bars(evals: list[Path] = typer.Argument(..., help="JSON files of navctl eval / env rollout --out"),
              out: Path = typer.Option(Path("outcomes.png"), "--out", "-o"),
              labels: list[str] = typer.Option([], "--label", help="bar labels in the files' order "
                                                                   "(default: each file's algo or policy)")) -> None:
    """Success / collision / timeout bars per policy and scene (Fig. 6)."""
    from navctl.common.figures import outcome_bars

    if labels and len(labels) != len(evals):
        _fail(f"{len(labels)} --label for {len(evals)} files")
    rows = []
    for path in evals:
        try:
            doc = json.loads(path.read_text())
            rows.append({"env": doc["env"], "label": doc.get("algo") or doc["policy"],
                         **{k: doc[k] for k in ("success_rate", "collision_rate", "timeout_rate")}})
        except (OSError, ValueError, KeyError) as e:
            _fail(f"{path} is not an evaluation result: {e}")
    for row, label in zip(rows, labels):
        row["label"] = label
    outcome_bars(rows, out, "test episodes by outcome")
    typer.echo(f"wrote {out}")


@plot_app.command("attention")
def plot_attention(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c"), env: str = EnvOpt,
                   out: Path = typer.Option(Path("attention.png"), "--out", "-o"), seed: int = SeedOpt,
                   moment: str = typer.Option("turn", help="straight (smallest yaw rate), turn (largest) "
                                                           "or near (closest obstacle)")) -> None:
    """The T frames of one moment of a flight with their attention weights and
    the yaw rate chosen (Figs. 7-9)."""
    from navctl.common import checkpoint
    from navctl.common.figures import MOMENTS, attention_moment

    if moment not in MOMENTS:
        _fail(f"unknown moment {moment!r}: straight, turn or near")
    try:
        agent = checkpoint.load_agent(checkpoint_path, seed=seed)
    except checkpoint.CheckpointError as e:
        _fail(str(e))
    e = _make_env(env, agent.cfg.height, agent.cfg.width, 0)
    attention_moment(agent, e, seed, moment, out)
    e.close()
    typer.echo(f"wrote {out}")


@app.command()
def router(listen: list[str] = typer.Option([], help="endpoint(s) to listen on (default tcp/0.0.0.0:7447, or "
                                                    "the --zenoh-config file's)"),
           connect: list[str] = typer.Option([], help="other routers to link with"),
           zenoh_config: Optional[Path] = typer.Option(None, help="a Zenoh config file (auth, TLS, ACL)"),
           insecure: bool = InsecureOpt) -> None:
    """A Zenoh router (a Python session in router mode) for hosts without zenohd."""
    import signal
    import threading

    from navctl.common.bus import Exposed, open_session

    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    if not listen and not zenoh_config:
        listen = ["tcp/0.0.0.0:7447"]
    try:
        session = open_session("router", listen, connect, zenoh_config, insecure=insecure,
                               exposes="join every run and vehicle on it: train, steer and command them")
    except Exposed as e:
        _fail(str(e))
    except Exception as e:  # zenoh reports bad endpoints and configs as generic errors
        _fail(f"cannot start the router: {e}")
    typer.echo(f"router {session.zid()} listening on {', '.join(listen) or 'its config endpoints'}" +
               (f", linked to {', '.join(connect)}" if connect else ""))
    done.wait()
    session.close()


@app.command("zenoh-config")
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
    from navctl.common.bus import secure_config, write_deployment

    if deployment is not None:
        if not router_host or role:
            _fail("--deployment writes every role: give --router-host (how the others reach the router), "
                  "not --role")
        files = write_deployment(deployment, router_host, port, run, listen_host)
        typer.echo(f"wrote a user/password bus to {deployment} (each file readable by you only):")
        for name, path in files.items():
            use = {"users": "the router's user file (router.json5 points at it: keep the two together)",
                   "router": f"navctl router --zenoh-config {path}  (listens on tcp/{listen_host}:{port})"}
            typer.echo(f"  {name:<8} {use.get(name, f'--zenoh-config {path}  (connects to {router_host}:{port})')}")
        return
    if not role:
        _fail("give --role (one file) or --deployment (the whole set)")
    try:
        doc = secure_config(role, auth, run, endpoint, user, password, dictionary, ca, cert, key)
    except ValueError as e:
        _fail(str(e))
    text = json.dumps(doc, indent=2) + "\n"
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        typer.echo(f"wrote {out}")


ExpRootOpt = typer.Option(Path("runs/paper"), "--root", help="one folder per run under here")
BudgetOpt = typer.Option(100_000, "--budget", min=1, help="env steps every run gets (the paper: 100,000)")
RecordOpt = typer.Option(None, "--record", help="a report's results.json (the repository's: "
                         "docs/results/paper/results.json): runs finished there count as finished here")


def _record(path: Optional[Path]):
    from navctl.experiment import recorded

    if path is None:
        return {}
    try:
        return recorded(path)
    except ValueError as e:
        _fail(str(e))


def _selected(only: Optional[str], group: Optional[str]):
    from navctl.experiment import protocol

    runs = protocol()
    if only:
        # The order given is the order trained: a user finishing a half-done
        # run before starting the next one says so by naming it first.
        by_name = {r.name: r for r in runs}
        names = list(dict.fromkeys(n.strip() for n in only.split(",") if n.strip()))
        unknown = [n for n in names if n not in by_name]
        if unknown:
            _fail(f"not in the protocol: {', '.join(unknown)} (see `navctl experiment plan`)")
        runs = [by_name[n] for n in names]
    if group:
        runs = [r for r in runs if r.group == group]
    return runs


@experiment_app.command("plan")
def experiment_plan(root: Path = ExpRootOpt, budget: int = BudgetOpt, record: Optional[Path] = RecordOpt,
                    as_json: bool = typer.Option(False, "--json")) -> None:
    """Every run of the protocol, with how far it has got (here, or on the
    record where this machine holds less of it)."""
    from navctl.experiment import finished, standing

    recorded = _record(record)
    rows = []
    for spec in _selected(None, None):
        row, rec = standing(root, spec, recorded)
        rows.append({**row, "source": str(root if rec is None else record)})
    if as_json:
        typer.echo(json.dumps({"root": str(root), "budget": budget, "runs": rows}, indent=2))
        return
    typer.echo(f"{'run':<40}{'group':<10}{'trains on':<10}{'steps':>9}  tests")
    for r in rows:
        tests = ", ".join(r["tests_done"]) or "-"
        where = "" if r["source"] == str(root) else "  (on record)"
        typer.echo(f"{r['name']:<40}{r['group']:<10}{r['env']:<10}{r['steps']:>9}  {tests}{where}")
    done = sum(finished(r, budget) for r in rows)
    typer.echo(f"{done}/{len(rows)} runs complete at a budget of {budget:,} env steps ({root}"
               + (f", {record})" if record else ")"))


@experiment_app.command("run")
def experiment_run(root: Path = ExpRootOpt, budget: int = BudgetOpt,
                   only: Optional[str] = typer.Option(None, help="comma list of run names, trained in "
                                                      "that order"),
                   group: Optional[str] = typer.Option(None, help="main, ablation, joint or baseline"),
                   actors: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--actors", help="actor processes per run"),
                   jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="runs trained at the same time, "
                                            "each logging to ROOT/NAME.log"),
                   episodes: int = typer.Option(100, "--test-episodes", min=1, help="final test episodes per scene"),
                   hours: Optional[float] = bounded(None, (0.0, 10_000.0, True), help="wall-clock limit: then every run "
                                                         "checkpoints and stops, as on Ctrl-C"),
                   record: Optional[Path] = RecordOpt) -> None:
    """Train (or resume) each selected run to the budget and write its final
    tests; Ctrl-C (or --hours running out) stops every run with a checkpoint,
    run again to continue (on another machine: copy the run folders there
    first). A run finished on --record is not trained again unless --only
    names it."""
    from navctl.experiment import Launcher, finished, run_all, standing, stop_after

    recorded = _record(record)
    named = {n.strip() for n in only.split(",")} if only else set()
    specs = []
    for spec in _selected(only, group):
        row, rec = standing(root, spec, recorded)
        if rec is not None and finished(row, budget) and spec.name not in named:
            typer.echo(f"{spec.name}: finished on the record ({record}), skipped (--only {spec.name} reruns it)")
        else:
            specs.append(spec)
    launch = Launcher(actors=actors, episodes=episodes, stop=_stop_on_signals())
    if hours is not None:
        stop_after(launch.stop, hours, typer.echo)
    done = run_all(root, specs, budget, launch, jobs, typer.echo)
    if not done:
        raise typer.Exit(1)


@experiment_app.command("ship")
def experiment_ship(name: str = typer.Option(..., "--run", help="a single-scene training run, e.g. htaradrq-B-s0"),
                    out: Path = typer.Option(..., "--out", "-o", help="the model folder, e.g. models/htaradrq-B-cpu"),
                    root: Path = ExpRootOpt,
                    candidates: int = typer.Option(5, min=1, help="newest checkpoints to choose from"),
                    episodes: int = typer.Option(100, min=1, help="validation and test episodes")) -> None:
    """Pick a run's best recent checkpoint on validation episodes (never the
    test's), export it policy-only, test it and write EVAL.json beside it."""
    from navctl.common.checkpoint import CheckpointError
    from navctl.experiment import ship

    try:
        ship(root, name, out, candidates, episodes, typer.echo)
    except (ValueError, CheckpointError) as e:
        _fail(str(e))


@experiment_app.command("report")
def experiment_report(root: Path = ExpRootOpt, budget: int = BudgetOpt,
                      out: Path = typer.Option(..., "--out", "-o", help="the report's folder (the repository's: "
                                               "docs/results/paper)")) -> None:
    """Fig. 5 curves, Fig. 6 bars, Tables II and III (beside the paper's),
    unseen layouts and the joint run, from the runs that have finished."""
    from navctl.experiment import report

    try:
        r = report(root, out, budget)
    except ValueError as e:
        _fail(str(e))
    typer.echo(f"wrote {r['report']} ({len(r['missing'])} run(s) not finished at this budget)")


@app.command()
def export(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c", help="a run or checkpoint folder"),
           onnx: Optional[Path] = typer.Option(None, "--onnx", help="write one ONNX graph here"),
           policy: Optional[Path] = typer.Option(None, "--policy", help="write a policy-only checkpoint folder "
                                                                        "here (what models/ ships)")) -> None:
    """The acting networks alone: as one ONNX graph (config in its metadata)
    for `navctl deploy pilot --runtime onnx` on a computer without torch,
    and/or as a small checkpoint folder."""
    from navctl.common import checkpoint
    from navctl.deploy.onnx_policy import export as run

    if onnx is None and policy is None:
        _fail("say what to write: --onnx FILE and/or --policy DIR")
    try:
        if onnx is not None:
            meta = run(checkpoint_path, onnx)
            typer.echo(f"wrote {onnx} ({onnx.stat().st_size / 1e6:.1f} MB): {meta['config']['algo_name']} "
                       f"step {meta['step']}")
        if policy is not None:
            ck = checkpoint.save_policy(checkpoint_path, policy)
            size = sum(f.stat().st_size for f in ck.iterdir())
            typer.echo(f"wrote {policy} ({size / 1e6:.1f} MB)")
    except checkpoint.CheckpointError as e:
        _fail(str(e))


@app.command()
def demo(out: Path = typer.Option(Path("runs/demo"), "--out"),
         episodes: int = typer.Option(20, min=1)) -> None:
    """The quick look (`make demo`): every scene flown by the greedy and the
    random baseline, with a picture of each scene."""
    from navctl.common.baselines import make_baseline, run_episodes
    from navctl.common.scenes import SCENES

    typer.echo(f"{'scene':<18}{'policy':<8}{'success':>8}{'collision':>10}{'timeout':>8}")
    for key in ("A", "B", "C"):
        e = _make_env(key, 36, 64, 0)
        for name in ("greedy", "random"):
            r = run_episodes(e, make_baseline(name, e), episodes, seed=0)
            typer.echo(f"{key + ' ' + SCENES[key].name:<18}{name:<8}{r.success_rate:>8.0%}"
                       f"{r.collision_rate:>10.0%}{r.timeout_rate:>8.0%}")
        e.close()
        env_show(env=key, out=out / f"scene-{key}.png", seed=0, layout_seed=0, steps=20,
                 policy="planner", height=144, width=256)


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
