"""`navctl bench env`: how fast the environment steps, and how much of that is
pybullet's renderer.

For each scene and image size the env is stepped with uniform random actions
(resets included, as in training) while every rendered pose is recorded; then
the bare pybullet depth render (view matrix + getCameraImage) is timed on
exactly those poses: the env's per-frame culling (see world.py) followed by
getCameraImage, which is the render. overhead_ratio = env time / bare render
time: 1.0 would mean everything that is not rendering is free. For reference
the same poses are also rendered with every body shown (`unculled_render_ms`).
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

import numpy as np
import pybullet as p

from navctl.common.sim.env import UAVNavEnv

SIZES = ((144, 256), (36, 64))
# The env's speed goals on a 2-core machine: scene A throughput per size, overhead ratio everywhere.
GOAL_STEPS_PER_S = {("A", 36, 64): 1000.0, ("A", 144, 256): 300.0}
GOAL_RATIO = 1.5


def bench_one(scene: str, height: int, width: int, steps: int, seed: int = 0) -> dict[str, Any]:
    env = UAVNavEnv(scene, height=height, width=width)
    try:
        actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 1)).astype(np.float32)
        env.reset(seed=seed)
        for a in actions[: min(20, steps)]:  # warm-up: first renders allocate buffers
            if any(env.step(a)[2:4]):
                env.reset()
        env.reset(seed=seed)
        poses = [(env.x, env.y, env.yaw)]
        episodes = 0
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            poses.append((env.x, env.y, env.yaw))
            if terminated or truncated:
                episodes += 1
                env.reset()
                poses.append((env.x, env.y, env.yaw))
        env_s = time.perf_counter() - t0
        world = env.world
        t0 = time.perf_counter()
        for x, y, yaw in poses:
            world.cull(x, y, yaw)
            world.render_zbuffer(x, y, yaw)
        render_s = time.perf_counter() - t0
        world.show_all()
        t0 = time.perf_counter()
        for x, y, yaw in poses:
            world.render_zbuffer(x, y, yaw)
        unculled_s = time.perf_counter() - t0
    finally:
        env.close()
    row = {"scene": scene, "height": height, "width": width, "steps": steps, "episodes": episodes,
           "renders": len(poses), "env_steps_per_s": steps / env_s,
           "step_ms": 1e3 * env_s / steps, "bare_render_ms": 1e3 * render_s / len(poses),
           "unculled_render_ms": 1e3 * unculled_s / len(poses), "overhead_ratio": env_s / render_s}
    goal = GOAL_STEPS_PER_S.get((scene, height, width))
    row["goal_steps_per_s"] = goal
    row["meets_goals"] = row["overhead_ratio"] <= GOAL_RATIO and (goal is None or row["env_steps_per_s"] >= goal)
    return row


def bench_env(scenes: tuple[str, ...] = ("A", "B", "C"), steps_full: int = 600,
              steps_small: int = 3000, seed: int = 0) -> dict[str, Any]:
    """Every scene at 144x256 (`steps_full` steps) and 36x64 (`steps_small`)."""
    rows = []
    for scene in scenes:
        for h, w in SIZES:
            rows.append(bench_one(scene, h, w, steps_full if h * w > 64 * 64 else steps_small, seed))
    return {"benchmark": "env", "machine": machine_info(), "goal_overhead_ratio": GOAL_RATIO,
            "results": rows}


def machine_info() -> dict[str, Any]:
    return {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "pybullet_api": p.getAPIVersion(),
            "numpy": np.__version__, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def format_table(report: dict[str, Any]) -> str:
    head = (f"{'scene':<6}{'size':>9}{'steps/s':>10}{'step ms':>9}{'render ms':>11}{'ratio':>7}"
            f"{'unculled ms':>13}  goals")
    lines = [head, "-" * len(head)]
    for r in report["results"]:
        goal = f">={r['goal_steps_per_s']:.0f}/s, " if r["goal_steps_per_s"] else ""
        lines.append(f"{r['scene']:<6}{r['height']:>4}x{r['width']:<4}{r['env_steps_per_s']:>10.0f}"
                     f"{r['step_ms']:>9.3f}{r['bare_render_ms']:>11.3f}{r['overhead_ratio']:>7.2f}"
                     f"{r['unculled_render_ms']:>13.3f}  "
                     f"{goal}ratio<={report['goal_overhead_ratio']}: "
                     f"{'met' if r['meets_goals'] else 'NOT met'}")
    return "\n".join(lines)
