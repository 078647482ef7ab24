"""Policies that need no learning (flown by navctl.common.evaluation).

`greedy` steers straight at the goal: it is the baseline that shows obstacles
matter (the first row of every results table). `random` samples yaw rates
uniformly, as the seed phase of training does. `planner` is privileged: it
reads the map and the true pose, plans over the free-space grid and follows
the plan; it shows that sampled starts and goals are reachable with the
vehicle's turn rate, and is an upper reference for learned policies.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from navctl.common.evaluation import Policy
from navctl.common.sim.env import UAVNavEnv


class RandomPolicy:
    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, (1,)).astype(np.float32)


class GreedyPolicy:
    """Turn towards the goal as fast as allowed: the yaw rate that would close
    the bearing beta within one step, clipped to the limit."""

    def __init__(self, env: UAVNavEnv):
        cfg = env.cfg
        self.gain = math.pi / (math.radians(cfg.yaw_rate_max_deg) * cfg.dt)  # per unit of beta/pi

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.clip(np.array([self.gain * obs["state"][2]], np.float32), -1.0, 1.0)


class PlannerPolicy:
    """Shortest path over the env's free-space grid (8-connected Dijkstra,
    planned at each episode's first step), followed by pure pursuit: steer at
    the path point `lookahead` metres past the closest one."""

    def __init__(self, env: UAVNavEnv, lookahead: float = 1.5):
        self.env = env
        self.lookahead = lookahead
        self.gain = GreedyPolicy(env).gain / math.pi  # per radian of bearing
        self.path: np.ndarray | None = None

    def reset(self) -> None:
        self.path = None

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env = self.env
        if self.path is None:
            self.path = self.plan((env.x, env.y), env.goal)
        d = np.hypot(self.path[:, 0] - env.x, self.path[:, 1] - env.y)
        k = int(np.argmin(d))
        ahead = k + int(self.lookahead / env.cfg.grid_resolution)
        tx, ty = self.path[min(ahead, len(self.path) - 1)]
        beta = math.atan2(ty - env.y, tx - env.x) - env.yaw
        beta = math.atan2(math.sin(beta), math.cos(beta))
        if abs(beta) > math.pi / 4 and not env.turn_free(env.x, env.y, env.yaw, 1 if beta > 0 else -1):
            beta = -math.copysign(math.pi, beta)  # a sharp turn: go round the side with room
        return np.clip(np.array([self.gain * beta], np.float32), -1.0, 1.0)

    def plan(self, start: tuple[float, float], goal: tuple[float, float]) -> np.ndarray:
        """The shortest free path (metres, start to goal): also how far an
        episode must detour from the straight line."""
        env = self.env
        free, xs, ys = env.free_mask, env.grid_x, env.grid_y

        src, dst = env.nearest_free_cell(start), env.nearest_free_cell(goal)
        dist, parent = {src: 0.0}, {src: src}
        heap = [(0.0, src)]
        steps = [(dj, di, math.hypot(dj, di)) for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di]
        while heap:
            d0, c = heapq.heappop(heap)
            if c == dst:
                break
            if d0 > dist[c]:
                continue
            for dj, di, w in steps:
                n = (c[0] + dj, c[1] + di)
                if (0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n]
                        and free[c[0], n[1]] and free[n[0], c[1]] and d0 + w < dist.get(n, math.inf)):
                    dist[n], parent[n] = d0 + w, c
                    heapq.heappush(heap, (d0 + w, n))
        if dst not in parent:
            raise RuntimeError(f"no path from {start} to {goal}: they are not connected")
        cells = [dst]
        while cells[-1] != src:
            cells.append(parent[cells[-1]])
        pts = [(xs[i], ys[j]) for j, i in reversed(cells)]
        return np.array([start, *pts, goal], dtype=np.float64)


BASELINES = ("greedy", "random", "planner")


def make_baseline(name: str, env: UAVNavEnv, seed: int = 0) -> Policy:
    if name == "random":
        return RandomPolicy(seed)
    if name == "greedy":
        return GreedyPolicy(env)
    if name == "planner":
        return PlannerPolicy(env)
    raise ValueError(f"unknown baseline policy {name!r}; choose one of {', '.join(BASELINES)}")
