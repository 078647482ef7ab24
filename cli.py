"""The `navctl` command line: the only module that knows every side.

Heavy imports (pybullet, torch, zenoh) happen inside the commands, so
`navctl --help` is instant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_show_locals=False,
                  help="navctl: train HTARADrQ UAV navigation policies and fly them.")
env_app = typer.Typer(no_args_is_help=True, help="The pybullet UAV environments (scenes A, B, C).")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: print figures, optionally write JSON.")
app.add_typer(env_app, name="env")
app.add_typer(bench_app, name="bench")

EnvOpt = typer.Option("A", "--env", "-e", help="scene: A, B, C, open (or its name / gymnasium id)")
SeedOpt = typer.Option(0, "--seed", help="seed of the first episode (episode k uses seed+k)")
LayoutOpt = typer.Option(0, "--layout-seed", help="layout of the scene; other seeds give unseen layouts")


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg="red", err=True)
    raise typer.Exit(2)


def _make_env(scene: str, height: int, width: int, layout_seed: int):
    from navctl.common.env import UAVNavEnv

    try:
        return UAVNavEnv(scene, height=height, width=width, layout_seed=layout_seed)
    except ValueError as e:
        _fail(str(e))


def _write_json(path: Optional[Path], obj: dict) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj, indent=2) + "\n")
        typer.echo(f"wrote {path}")


@env_app.command("list")
def env_list(as_json: bool = typer.Option(False, "--json", help="print JSON instead of a table")) -> None:
    """The scenes, their gymnasium ids and parameters."""
    from dataclasses import asdict

    from navctl.common.env import EnvConfig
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
                json_out: Optional[Path] = typer.Option(None, "--json", help="also write the result here")) -> None:
    """Fly a baseline policy and print its success / collision / timeout rates."""
    from navctl.common.baselines import make_baseline, run_episodes

    e = _make_env(env, height, width, layout_seed)
    try:
        pol = make_baseline(policy, e, seed)
    except ValueError as err:
        _fail(str(err))
    result = run_episodes(e, pol, episodes, seed)
    e.close()
    crash = f"{result.mean_collision_steps:.1f}" if result.mean_collision_steps is not None else "-"
    typer.echo(f"{e.scene.key} {policy}: {episodes} episodes  success {result.success_rate:.0%}  "
               f"collision {result.collision_rate:.0%}  timeout {result.timeout_rate:.0%}  "
               f"mean return {result.mean_return:+.2f}  mean steps {result.mean_steps:.1f}  "
               f"steps to crash {crash}")
    _write_json(json_out, {"env": e.scene.key, "policy": policy, "seed": seed,
                           "layout_seed": layout_seed, **result.to_dict()})


@bench_app.command("env")
def bench_env(json_out: Optional[Path] = typer.Option(None, "--json", help="write the figures here"),
              scenes: str = typer.Option("A,B,C", help="comma-separated scenes"),
              steps: int = typer.Option(600, help="steps per scene at 144x256 (5x that at 36x64)")) -> None:
    """Env steps/s per scene at 144x256 and 36x64, against the bare pybullet render."""
    from navctl.common.env_bench import bench_env as run, format_table

    report = run(tuple(s.strip() for s in scenes.split(",") if s.strip()), steps, 5 * steps)
    typer.echo(format_table(report))
    _write_json(json_out, report)


@app.command()
def demo(out: Path = typer.Option(Path("runs/demo"), "--out"),
         episodes: int = typer.Option(20, min=1)) -> None:
    """The README's main job for now: every scene flown by the greedy and the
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


if __name__ == "__main__":
    app()
