"""The learner's commands: `navctl learner up`, `eval`, `export`, `plot
...` and the learner's benchmarks (faces over navctl.learner and the
shared algorithm)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (MAX_LOCAL_ACTORS, AlgoOpt, ConnectOpt, EnvOpt, InsecureOpt, JsonOpt, LayoutOpt, LayoutsOpt,
                           OutOpt, PresetOpt, RunOpt, RunVariantOpt, SeedOpt, SetOpt, VariantOpt, ZenohConfigOpt,
                           bounded, check_device, diverged, fail, give_evaluation, give_result, make_env, or_fail,
                           parse_sets, progress, run_config, say_error, scenes, stop_if_trained, stop_on_signals,
                           torch_threads)
from navctl.common.threads import busy_beside_learner, learner_update_threads


def learner_up(run: str = RunOpt, algo: Optional[str] = AlgoOpt, preset: Optional[str] = PresetOpt,
               variant: Optional[str] = RunVariantOpt,
               env: Optional[str] = typer.Option(None, "--env", help="scene(s) the actors fly, recorded in run.json "
                                                 "(default A; on --resume the run's own)"),
               out: Path = typer.Option(..., "--out", "-o"),
               listen: list[str] = typer.Option([], "--listen", help="endpoint(s) (default tcp/127.0.0.1:7447 "
                                                "without --connect/--zenoh-config); tcp/0.0.0.0:7447 for other hosts"),
               connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
               resume: bool = typer.Option(False, help="continue the run in --out from its last checkpoint"),
               resume_if_any: bool = typer.Option(False, "--resume-if-any",
                                                  help="resume if --out has a checkpoint, else start it (what a "
                                                       "restarted container or pod needs)"),
               steps: Optional[int] = typer.Option(None, help="env steps (default: the preset's)"),
               seed: Optional[int] = typer.Option(None, help="default 0; on --resume the run's own"),
               free_running: bool = typer.Option(False, help="ignore the insert ratio"),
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

    from navctl.common import runfolder
    from navctl.common.algorithm import checkpoint
    from navctl.common.wire import protocol as P
    from navctl.common.wire.bus import Exposed, session_config
    from navctl.learner.core import TrainingDiverged
    from navctl.learner.service import LEARNER_EXPOSES, Learner, LearnerOptions

    try:
        P.check_name("run", run)
    except P.ProtocolError as e:
        fail(str(e))
    resume = resume or (resume_if_any and runfolder.latest_checkpoint(out) is not None)
    env, seed = or_fail(runfolder.scenes_and_seed, out, resume, env, seed)
    cfg = run_config(algo, preset, steps, sets, resume, out, variant)
    stop_if_trained(cfg, out, resume)
    scenes(env)
    torch_threads("learner", local_actors, threads, learner_update_threads(cfg.algo.hierarchical))
    check_device(device)
    stop = stop_on_signals()
    if not (listen or connect or zenoh_config):
        listen = ["tcp/127.0.0.1:7447"]
    opts = LearnerOptions(run=run, out=out, listen=listen, connect=connect, zenoh_config=zenoh_config,
                          resume=resume, free_running=free_running, publish_every=publish_every,
                          max_policy_lag=max_policy_lag, checkpoint_every_s=checkpoint_every, device=device,
                          insecure=insecure)
    try:
        session_config("peer", listen, connect, zenoh_config, insecure=insecure, exposes=LEARNER_EXPOSES)
        runfolder.claim(out)   # the last check: nothing is written before it
        Learner(cfg, opts, env, seed, typer.echo).run(stop=stop.is_set)
    except (checkpoint.CheckpointError, runfolder.RunError, Exposed) as e:
        fail(str(e))
    except TrainingDiverged as e:
        diverged(e)
    except zenoh.ZError as e:
        fail(f"cannot open the bus: {e}")


def eval_cmd(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c",
                                                  help="a run folder or one of its checkpoints"),
             env: str = EnvOpt, episodes: int = typer.Option(100, min=1), seed: int = SeedOpt,
             layout_seed: int = LayoutOpt, layouts: int = LayoutsOpt,
             sub_policy: Optional[int] = typer.Option(None, "--sub-policy", min=0, help="overrule the master: "
                                                      "fly this sub-policy alone"),
             keep_margin: Optional[float] = bounded(None, (0, 1e6), "--keep-margin", help="the master keeps the "
                                                    "flying sub-policy unless another's Q beats it by more (default: "
                                                    "as trained, master_keep_margin)"),
             by_detour: bool = typer.Option(False, "--by-detour", help="also split success by how far the "
                                            "shortest free path detours from the straight line"),
             flight_map: Optional[Path] = typer.Option(None, "--map", help="also draw the episodes on the "
                                                       "scene's top view, coloured by the sub-policy flying (PNG)"),
             sampled: bool = typer.Option(False, "--sampled", help="act with sampled actions, as training "
                                          "episodes do (the master still greedy), not each sub-policy's mean"),
             entropy: bool = typer.Option(False, "--entropy", help="also measure the flying policy's entropy at "
                                          "every step: what a soft target (Eq. 3) pays for an episode going on"),
             as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Evaluate a trained policy: success / collision / timeout rates (Figure 6),
    flight steps of collision episodes (Table II), mean return, the bearing
    of every obstacle hit, and for a hierarchical policy how its master
    shares the flying among the sub-policies."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.algorithm.agent import AgentPolicy, EntropyProbe
    from navctl.common.evaluation import Flight, run_episodes, soft_value, success_by_detour

    try:
        agent = checkpoint.load_agent(checkpoint_path, seed=seed)
    except checkpoint.CheckpointError as e:
        fail(str(e))
    cfg = agent.cfg
    if sub_policy is not None:
        if not cfg.algo.hierarchical or sub_policy >= cfg.n_sub_policies:
            fail(f"--sub-policy {sub_policy}: this {cfg.algo.name} policy has "
                  + (f"sub-policies 0-{cfg.n_sub_policies - 1}" if cfg.algo.hierarchical else "no master to overrule"))
        agent.overrule = sub_policy
    if keep_margin is not None:
        if not cfg.algo.hierarchical:
            fail(f"--keep-margin: this {cfg.algo.name} policy has no master")
        agent.keep_margin = keep_margin
    if flight_map is not None and layouts > 1:
        fail("--map draws one layout's top view: leave out --layouts")
    e = make_env(env, layout_seed, layouts, **cfg.env_options())
    flights: list[Flight] | None = [] if flight_map is not None else None   # kept only to be drawn
    mode = "eval"
    if sampled:
        import torch

        mode = "explore"
        torch.manual_seed(seed)   # the same seed samples the same actions
    policy = EntropyProbe(agent, mode) if entropy else AgentPolicy(agent, mode)
    result = run_episodes(e, policy, episodes, seed, flights)
    if flights is not None:
        from navctl.common.figures import flights_figure

        top, mpp = e.world.top_view(768)
        flights_figure(top, mpp, flights, flight_map,
                       f"{cfg.algo.name} on {e.scene.key}: {episodes} episodes from seed {seed}, success "
                       f"{result.success_rate:.0%}" + (f", {result.sub_policy_switches:.1f} hand-overs per episode"
                                                       if result.sub_policy_switches is not None else ""))
    doc = {"checkpoint": str(checkpoint.resolve(checkpoint_path)), "algo": cfg.algo.name, "env": e.scene.key,
           "seed": seed, "layout_seed": layout_seed, "layouts": layouts, "sub_policy_alone": sub_policy,
           "keep_margin": agent.keep_margin if cfg.algo.hierarchical else None,
           "actions": "sampled" if sampled else "mean", **result.to_dict()}
    if isinstance(policy, EntropyProbe):
        doc["soft_value"] = soft_value(policy.entropies, cfg)
    if by_detour:
        doc["success_by_detour"] = success_by_detour(e, result.outcomes, seed)
    e.close()
    give_evaluation(doc, as_json, out)


def plot_curves(runs: list[Path] = typer.Argument(..., help="run folders (their metrics.jsonl)"),
                out: Path = typer.Option(Path("curves.png"), "--out", "-o"),
                metric: str = typer.Option("success_rate", help="an eval field: success_rate, mean_return, ..."),
                baseline: list[Path] = typer.Option([], help="eval / rollout JSON drawn as a horizontal line")) -> None:
    """Training curves (Figure 5): evaluation `metric` against env steps, mean and
    spread across the seeds of each algorithm and scene."""
    from navctl.common.figures import curves_figure
    from navctl.learner.metrics import eval_curve

    groups: dict[str, list] = {}
    for run in runs:
        try:
            meta, points = eval_curve(run, metric)
        except ValueError as e:
            fail(str(e))
        if points:
            mode = " (distributed)" if meta.get("mode") == "distributed" else ""
            groups.setdefault(f"{meta['algo']} on {meta['env']}{mode}", []).append(points)
    if not groups:
        fail(f"no evaluation with {metric!r} in those runs")
    lines = {}
    for path in baseline:
        try:
            doc = json.loads(path.read_text())
            lines[f"{doc.get('algo') or doc['policy']} on {doc['env']}"] = float(doc[metric])
        except (OSError, ValueError, KeyError) as e:
            fail(f"{path} is not an evaluation result with {metric!r}: {e}")
    curves_figure(groups, out, metric.replace("_", " "), f"evaluation {metric} during training", lines)
    typer.echo(f"wrote {out}")


def plot_bars(evals: list[Path] = typer.Argument(..., help="JSON files of navctl eval / env rollout --out"),
              out: Path = typer.Option(Path("outcomes.png"), "--out", "-o"),
              labels: list[str] = typer.Option([], "--label", help="bar labels in the files' order "
                                                                   "(default: each file's algo or policy)")) -> None:
    """Success / collision / timeout bars per policy and scene (Figure 6)."""
    from navctl.common.figures import outcome_bars

    if labels and len(labels) != len(evals):
        fail(f"{len(labels)} --label for {len(evals)} files")
    rows = []
    for path in evals:
        try:
            doc = json.loads(path.read_text())
            rows.append({"env": doc["env"], "label": doc.get("algo") or doc["policy"],
                         **{k: doc[k] for k in ("success_rate", "collision_rate", "timeout_rate")}})
        except (OSError, ValueError, KeyError) as e:
            fail(f"{path} is not an evaluation result: {e}")
    for row, label in zip(rows, labels):
        row["label"] = label
    outcome_bars(rows, out, "test episodes by outcome")
    typer.echo(f"wrote {out}")


def plot_hierarchy(run: Path = typer.Argument(..., help="a hierarchical run's folder (its metrics.jsonl)"),
                   out: Path = typer.Option(Path("hierarchy.png"), "--out", "-o"),
                   env: Optional[str] = typer.Option(None, "--env", "-e", help="the scene's evaluations, where "
                                                     "the run evaluates on several (default: its first)"),
                   alone: int = typer.Option(0, "--alone", min=0, max=1000, help="also fly each checkpoint this "
                                             "many episodes with its master and with each sub-policy alone")) -> None:
    """How the master shared out the flying over training: evaluation success
    and hand-overs per episode, each sub-policy's share of the evaluation
    steps (and of the last steps before crashes) and of the transitions
    flown in training, the master's mean Q-value and TD loss; with --alone,
    each checkpoint's success with its master against each sub-policy's alone."""
    from navctl.common import runfolder
    from navctl.common.figures import hierarchy_figure
    from navctl.learner.metrics import hierarchy_history

    try:
        history = hierarchy_history(run, env)
    except ValueError as e:
        fail(str(e))
    if not history.evals and not history.train:
        fail(f"{run} has no train or eval records yet")
    if alone:
        history.alone = [_alone(ck, history.env, alone) for ck in runfolder.checkpoints(run)]
    for line in history.summary():
        typer.echo(line)
    hierarchy_figure(history, out, f"{run.name}: the master's choices on {history.env}")
    typer.echo(f"wrote {out}")


def _alone(ck: Path, env: str, episodes: int) -> dict:
    """A checkpoint's success on the training evaluations' episodes, with its
    master and with each sub-policy alone (the master overruled)."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.algorithm.agent import AgentPolicy
    from navctl.common.evaluation import EVAL_SEED, run_episodes

    agent = checkpoint.load_agent(ck)
    e = make_env(env, **agent.cfg.env_options())
    rates = []
    for k in [None, *range(agent.cfg.n_sub_policies)]:
        agent.overrule = k
        rates.append(run_episodes(e, AgentPolicy(agent), episodes, EVAL_SEED).success_rate)
    e.close()
    return {"step": int(checkpoint.read_state(ck)["step"]), "success": rates[0], "alone": rates[1:]}


def plot_attention(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c"), env: str = EnvOpt,
                   out: Path = typer.Option(Path("attention.png"), "--out", "-o"), seed: int = SeedOpt,
                   moment: str = typer.Option("turn", help="straight (smallest yaw rate), turn (largest) "
                                                           "or near (closest obstacle)")) -> None:
    """The T frames of one moment of a flight with their attention weights and
    the yaw rate chosen (Figures 7-9)."""
    from navctl.common.algorithm import checkpoint
    from navctl.common.figures import MOMENTS, attention_moment

    if moment not in MOMENTS:
        fail(f"unknown moment {moment!r}: straight, turn or near")
    try:
        agent = checkpoint.load_agent(checkpoint_path, seed=seed)
    except checkpoint.CheckpointError as e:
        fail(str(e))
    e = make_env(env, **agent.cfg.env_options())
    attention_moment(agent, e, seed, moment, out)
    e.close()
    typer.echo(f"wrote {out}")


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
                  dtype: str = typer.Option("", "--dtype", help="encoder dtype(s), comma-separated: float32, "
                                            "bfloat16; several are measured side by side (bfloat16 pays only "
                                            "where the CPU or GPU has bfloat16 units)"),
                  sets: list[str] = SetOpt,
                  as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Sub-policy and master updates per second for a preset (with --set
    overrides), GFLOP/s achieved beside the machine's rate on the same op,
    and speed-ups between variants, encoder dtypes or over another checkout."""
    from navctl.common.algorithm.config import VARIANTS
    from navctl.common.algorithm.config import preset as make_preset

    variants = tuple(v.strip() for v in variant.split(",") if v.strip())
    dtypes = tuple(d.strip() for d in dtype.split(",") if d.strip())
    overrides = parse_sets(sets)
    if not variants or not set(variants) <= set(VARIANTS):
        fail(f"--variant {variant!r}: one or more of {', '.join(VARIANTS)}")
    if against is not None and not (against / "learner" / "core.py").is_file():
        fail(f"--against {against}: not a navctl checkout (no learner/core.py)")
    plan = torch_threads("bench learner", busy_beside_learner(2, 1), threads)
    check_device(device)
    from navctl.learner.bench import bench_learner as run  # torch loads after the thread decision
    from navctl.learner.bench import measured

    try:
        for _, job_sets in measured(overrides, variants, dtypes):
            make_preset(preset, algo, **job_sets)
    except (ValueError, TypeError) as e:
        fail(str(e))
    report = run(preset, algo, overrides, variants, seconds, rounds, device, plan.torch_threads, against, dtypes)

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


def bench_time_to_success(workdir: Path = typer.Option(..., "--workdir", help="a new folder for the run and its log"),
                          env: str = typer.Option("A", "--env"),
                          target: float = bounded(0.9, (0.0, 1.0), help="success rate to reach"),
                          minutes: float = bounded(15.0, (0.5, 24 * 60.0), help="wall-clock limit"),
                          variant: str = VariantOpt,
                          actors: int = bounded(2, (1, MAX_LOCAL_ACTORS), "--actors"),
                          eval_every: int = typer.Option(1000, min=100, help="env steps between evaluations "
                                                         "(the main job's 5,000 gives one point in 10 minutes)"),
                          eval_episodes: int = typer.Option(40, min=1, max=1000),
                          seed: int = typer.Option(0, help="the training run's seed"),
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

    scenes(env)
    earlier = {}
    for path in compare:
        try:
            doc = json.loads(path.read_text())
            earlier[doc.get("label") or path.stem] = [(p["seconds"], p["success_rate"]) for p in doc["curve"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            fail(f"--compare {path}: not a time-to-success result ({e})")
    train_args = ("--algo", "htaradrq", "--preset", "cpu", "--variant", variant, "--actors", str(actors),
                  "--seed", str(seed), "--set", f"eval_every={eval_every}", "--set", f"eval_episodes={eval_episodes}",
                  *[a for item in sets for a in ("--set", item)])
    try:
        report = time_to_success(workdir, env, target, minutes, train_args, progress(as_json))
    except FileExistsError as e:
        fail(str(e))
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


def bench_gpu(workdir: Path = typer.Option(..., "--workdir", help="a new folder for the training run"),
              device: Optional[str] = typer.Option(None, help="default cuda where there is one, else cpu"),
              tiny: bool = typer.Option(False, "--tiny", help="tiny networks and frames: the path, not the figures "
                                        "(what the test suite runs on a CPU)"),
              actors: Optional[int] = typer.Option(None, "--actors", min=1, max=256,
                                                   help="default: the cores less 4, at most 12"),
              minutes: float = bounded(3.0, (0.1, 30.0), help="length of the training run"),
              as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """A GPU host's figures in one command (under ten minutes): paper and cpu
    preset updates/s, paper and fast variants in float32 and bfloat16, and a
    short training run's env steps/s with as many actors as the cores allow."""
    import torch

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    check_device(device)
    plan = torch_threads("bench gpu", 0, None)
    from navctl.learner.gpu_bench import bench_gpu as run

    try:
        report = run(workdir, device, tiny, actors, minutes, plan.torch_threads, progress(as_json))
    except FileExistsError as e:
        fail(str(e))

    def summary() -> None:
        for r in report["learner"]:
            typer.echo(f"{r['preset']} preset, {r['variant']}: {r['sub_updates_per_s']:.1f} sub-policy updates/s, "
                       f"{r['master_updates_per_s']:.1f} master updates/s on {r['device_name']} "
                       f"({r['sub_gflops']:.0f} GFLOP/s)")
        t = report["training"]
        if "problem" not in t:
            typer.echo(f"training, cpu preset, {t['actors']} actors: {t['env_steps_per_s']:.1f} env steps/s, "
                       f"{t['updates_per_s'] or 0:.1f} updates/s (learner's last progress record)")

    give_result(report, as_json, out, summary)
    if "problem" in report["training"]:
        say_error(f"no training figures: {report['training']['problem']}")
        raise typer.Exit(1)
