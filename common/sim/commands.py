"""`navctl env ...`, `navctl bench env` and `navctl demo`: the simulator's
commands (faces over navctl.common.sim and navctl.common.evaluation)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (EnvOpt, JsonOpt, LayoutOpt, LayoutsOpt, OutOpt, SeedOpt, fail, give_evaluation, give_result,
                           make_env)


def env_list(as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table")) -> None:
    """The scenes, their gymnasium ids and parameters."""
    from dataclasses import asdict

    from navctl.common.sim.envconfig import EnvConfig
    from navctl.common.sim.scenes import SCENES

    rows = []
    for spec in SCENES.values():
        env = make_env(spec.key, height=36, width=64)
        d = env.describe()
        env.close()
        rows.append({"key": spec.key, "id": spec.env_id, "name": spec.name, "size_m": d["size_m"],
                     "obstacles": d["obstacles"], "max_steps": d["max_steps"],
                     "flyable_area_m2": round(d["flyable_area_m2"], 1), "description": spec.description,
                     "sensor": spec.sensor})
    if as_json:
        typer.echo(json.dumps({"scenes": rows, "defaults": asdict(EnvConfig())}, indent=2))
        return
    typer.echo(f"{'key':<7}{'gymnasium id':<31}{'size (m)':>9}{'obstacles':>10}{'max steps':>10}"
               f"{'flyable m2':>11}  description")
    for r in rows:
        size = f"{r['size_m'][0]:.0f}x{r['size_m'][1]:.0f}"
        typer.echo(f"{r['key']:<7}{r['id']:<31}{size:>9}{r['obstacles']:>10}{r['max_steps']:>10}"
                   f"{r['flyable_area_m2']:>11.0f}  {r['description']}")
    sensors = {str(r["sensor"]): r["sensor"] for r in rows if r["sensor"]}
    for sensor in sensors.values():
        typer.echo(f"\nreal sensor ({', '.join(r['key'] for r in rows if r['sensor'] == sensor)}): "
                   f"range {sensor['max_range']:g} m, multiplicative depth noise {sensor['depth_noise']:.0%}, "
                   f"{sensor['depth_dropout']:.0%} of pixels without a return (read 0)")
    cfg = EnvConfig()
    typer.echo(f"\nall scenes: depth {cfg.height}x{cfg.width} (any HxW by --height/--width), "
               f"{cfg.hfov_deg:.0f} deg HFOV, range {cfg.far:.0f} m (a real sensor: its own); speed {cfg.speed} m/s, "
               f"step {cfg.dt} s, yaw rate +-{cfg.yaw_rate_max_deg:.0f} deg/s (lag {cfg.yaw_lag_tau} s), "
               f"altitude {cfg.altitude} m, UAV radius {cfg.uav_radius} m, "
               f"arrival radius {cfg.arrival_radius} m, start-goal >= {cfg.min_separation} m; "
               f"starts and goals lie in the flyable area (a {cfg.passage_radius} m probe fits)")


# navctl.common.sim.baselines.BASELINES (not imported here: it loads pybullet)
BaselineOpt = typer.Option("greedy", help="who flies: greedy (straight at the goal), random, or planner "
                                          "(privileged: a shortest path around the scene's known obstacles)")


def env_show(env: str = EnvOpt, out: Path = typer.Option(Path("env.png"), "--out", "-o"),
             seed: int = SeedOpt, layout_seed: int = LayoutOpt,
             steps: int = typer.Option(12, help="steps flown before the picture"),
             policy: str = BaselineOpt,
             height: int = 144, width: int = 256) -> None:
    """Top view and one depth frame, side by side, as a PNG."""
    from navctl.common.figures import env_figure
    from navctl.common.sim.baselines import make_baseline

    e = make_env(env, layout_seed, height=height, width=width)
    obs, info = e.reset(seed=seed)
    try:
        pilot = make_baseline(policy, e, seed)
    except ValueError as err:
        fail(str(err))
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


def env_rollout(env: str = EnvOpt,
                policy: str = BaselineOpt,
                episodes: int = typer.Option(20, min=1), seed: int = SeedOpt,
                layout_seed: int = LayoutOpt, layouts: int = LayoutsOpt, height: int = 144, width: int = 256,
                as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Fly a baseline policy and print its success / collision / timeout rates."""
    from navctl.common.evaluation import run_episodes
    from navctl.common.sim.baselines import make_baseline

    e = make_env(env, layout_seed, layouts, height=height, width=width)
    try:
        pol = make_baseline(policy, e, seed)
    except ValueError as err:
        fail(str(err))
    result = run_episodes(e, pol, episodes, seed)
    e.close()
    give_evaluation({"env": e.scene.key, "policy": policy, "seed": seed, "layout_seed": layout_seed,
                     "layouts": layouts, **result.to_dict()}, as_json, out)


def bench_env(as_json: bool = JsonOpt, out: Optional[Path] = OutOpt,
              scenes: str = typer.Option("A,B,C", help="comma-separated scenes"),
              steps: int = typer.Option(600, help="steps per scene at 144x256 (5x that at 36x64)")) -> None:
    """Env steps/s per scene at 144x256 and 36x64, against the bare pybullet render."""
    from navctl.common.sim.bench import bench_env as run
    from navctl.common.sim.bench import format_table

    report = run(tuple(s.strip() for s in scenes.split(",") if s.strip()), steps, 5 * steps)
    give_result(report, as_json, out, lambda: typer.echo(format_table(report)))


def demo(out: Path = typer.Option(Path("runs/demo"), "--out"),
         episodes: int = typer.Option(20, min=1)) -> None:
    """The quick look (`make demo`): every scene flown by the greedy and the
    random baseline, with a picture of each scene."""
    from navctl.common.evaluation import run_episodes
    from navctl.common.sim.baselines import make_baseline
    from navctl.common.sim.scenes import SCENES

    typer.echo(f"{'scene':<18}{'policy':<8}{'success':>8}{'collision':>10}{'timeout':>8}")
    for key in ("A", "B", "C"):
        e = make_env(key, height=36, width=64)
        for name in ("greedy", "random"):
            r = run_episodes(e, make_baseline(name, e), episodes, seed=0)
            typer.echo(f"{key + ' ' + SCENES[key].name:<18}{name:<8}{r.success_rate:>8.0%}"
                       f"{r.collision_rate:>10.0%}{r.timeout_rate:>8.0%}")
        e.close()
        env_show(env=key, out=out / f"scene-{key}.png", seed=0, layout_seed=0, steps=20,
                 policy="planner", height=144, width=256)
