"""The UAV navigation environment (paper Section III-A, III-C): one gymnasium
class for every scene.

Observation (a Dict):
- ``depth``: (1, H, W) float32 in [0, 1], planar metric depth / max range.
  One frame per step: the T-frame window is the agent's business (its replay
  stores each frame once).
- ``state``: [d, yaw, beta] float32, normalised as d / site diagonal in [0, 1],
  yaw / pi and beta / pi in [-1, 1].

Conventions (ENU, right-handed): yaw is measured counter-clockwise from +x;
beta is the signed angle from the heading to the goal direction, positive when
the goal lies to the left. A positive action is a positive (counter-clockwise,
left) yaw rate, so steering at the goal is ``a = k * beta``. (MAVLink's body
NED frame turns clockwise for positive yaw rate: the vehicle bridge flips it.)

Action: Box(-1, 1, (1,)), yaw rate = 60 deg/s * a, reached through a
first-order lag; forward speed 1 m/s; fixed altitude. Out-of-range actions are
clipped; NaN/inf or a wrong shape raise ValueError.

Reward: Eq. 7 exactly: -1 on a crash, -1 on timeout, +1 on arrival within the
arrival radius, else d_pre - d_cur in metres (the straight-line distance; with
``progress="path"`` the shortest free path's, a training signal from the
map). Crash and arrival terminate; timeout truncates. ``info["outcome"]`` says which ("crash", "arrival",
"timeout" or "running") beside position, yaw, distance and step; a crash adds
``obstacle_bearing``, the bearing (rad, + left) of the obstacle it touched.

Layouts: ``layouts=N`` flies the N layouts ``layout_seed`` ...
``layout_seed + N - 1`` of the scene, episode seed s on ``layout_seed + s %
N`` (so consecutive seeds take them in turn, and an episode stays a function
of its seed); ``info["layout_seed"]`` says which. Training on many layouts is
how a policy learns the kind of scene rather than one layout of it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from navctl.common.sim.envconfig import EnvConfig
from navctl.common.sim.observation import STATE_HIGH, STATE_LOW, state_vector
from navctl.common.sim.scenes import MAX_LAYOUTS, Scene, build_scene, sensor_of
from navctl.common.sim.world import Camera, World, path_distances

OUTCOMES = ("running", "crash", "arrival", "timeout")


@dataclass(frozen=True)
class _Layout:
    """One layout and the free cells its starts and goals are drawn from,
    kept per layout: finding them costs 0.2-0.9 s, where building the world
    again costs 0.05 s (keeping it, a pybullet client's 28 MB)."""

    scene: Scene
    free_mask: np.ndarray
    grid_x: np.ndarray
    grid_y: np.ndarray
    free_cells: np.ndarray

    @classmethod
    def of(cls, world: World, cfg: EnvConfig) -> "_Layout":
        free_mask, xs, ys = world.free_grid(cfg.grid_resolution, cfg.passage_radius)
        cells = np.argwhere(free_mask)
        if len(cells) == 0:
            raise ValueError(f"scene {world.scene.name} (layout {world.scene.layout_seed}) has no free space to fly in")
        return cls(world.scene, free_mask, xs, ys, cells)


class UAVNavEnv(gym.Env):
    """Fly from a random start to a random goal in one scene without crashing."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, scene: str | Scene = "A", *, layout_seed: int = 0, layouts: int = 1,
                 render_mode: str | None = None, config: EnvConfig | None = None, **overrides: Any):
        unknown = set(overrides) - {f.name for f in fields(EnvConfig)}
        if unknown:
            raise TypeError(f"unknown env option(s): {', '.join(sorted(unknown))}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if (not isinstance(layouts, int) or isinstance(layouts, bool) or not 1 <= layouts <= MAX_LAYOUTS
                or (layouts > 1 and isinstance(scene, Scene))):
            raise ValueError(f"layouts must be an integer in [1, {MAX_LAYOUTS}] (1 for a Scene object), "
                             f"got {layouts!r}")
        first = scene if isinstance(scene, Scene) else build_scene(scene, layout_seed)
        # the scene's own sensor (a harder level's) over `config`, keywords over both
        self.cfg = replace(config or EnvConfig(), **{**sensor_of(first.key), **overrides})
        self.cfg.validate()
        self.render_mode = render_mode
        self.max_steps = self.cfg.max_steps or first.max_steps
        self.camera = Camera(self.cfg.height, self.cfg.width, self.cfg.hfov_deg, self.cfg.near, self.cfg.far)
        self.layout_seed, self.layouts = layout_seed, layouts
        self._layouts: dict[int, _Layout] = {}
        self.world: World | None = None
        self._enter(layout_seed, first)
        self._range = self.cfg.max_range or self.cfg.far
        self._rate_max = math.radians(self.cfg.yaw_rate_max_deg)

        self.observation_space = spaces.Dict({
            "depth": spaces.Box(0.0, 1.0, (1, self.cfg.height, self.cfg.width), np.float32),
            "state": spaces.Box(STATE_LOW, STATE_HIGH, dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._episode_open = False
        self.path: list[tuple[float, float]] = []

    # -- gymnasium API ------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """New start and goal in free space. ``options`` may fix ``start``
        (x, y), ``goal`` (x, y) and ``yaw`` (rad) for scripted episodes."""
        super().reset(seed=seed)
        if self.layouts > 1:  # the episode's layout: a function of its seed, as the rest of it is
            k = seed % self.layouts if seed is not None else int(self.np_random.integers(self.layouts))
            self._enter(self.layout_seed + k)
        options = options or {}
        start, goal = options.get("start"), options.get("goal")
        for name, xy in (("start", start), ("goal", goal)):
            if xy is not None and (len(xy) != 2 or not np.all(np.isfinite(xy))):
                raise ValueError(f"{name} must be two finite numbers, got {xy!r}")
        if start is not None and self.world.collides(float(start[0]), float(start[1])):
            raise ValueError(f"start {tuple(start)} is inside an obstacle")
        if start is None:
            self.x, self.y, self.yaw = self._sample_start()
        else:
            self.x, self.y = float(start[0]), float(start[1])
            self.yaw = float(self.np_random.uniform(-math.pi, math.pi))
        if "yaw" in options:
            self.yaw = float(options["yaw"])
        self.goal = self._sample_goal() if goal is None else (float(goal[0]), float(goal[1]))
        self._to_goal = (path_distances(self.free_mask, self.nearest_free_cell(self.goal), self.cfg.grid_resolution)
                         if self.cfg.progress == "path" else None)
        self.omega = 0.0
        self.steps = 0
        self.start = (self.x, self.y)
        self.path = [self.start]
        self._episode_open = True
        return self._observe(), self._info("running")

    def step(self, action):
        if not self._episode_open:
            raise RuntimeError("the episode has ended: call reset() before step()")
        a = self._check_action(action)
        cfg = self.cfg
        h = cfg.dt / cfg.substeps
        omega_c = a * self._rate_max
        d_pre = self._progress_distance()
        outcome = "running"
        for _ in range(cfg.substeps):
            self.x, self.y, self.yaw, self.omega = fly(self.x, self.y, self.yaw, self.omega, omega_c, cfg.speed,
                                                       h, cfg.yaw_lag_tau)
            self.path.append((self.x, self.y))
            if self.world.collides(self.x, self.y):
                outcome = "crash"
                break
            if self._distance() <= cfg.arrival_radius:
                outcome = "arrival"
                break
        self.steps += 1
        if outcome == "running" and self.steps >= self.max_steps:
            outcome = "timeout"
        progress = min(cfg.speed * cfg.dt, max(-cfg.speed * cfg.dt, d_pre - self._progress_distance()))
        reward = {"crash": -1.0, "timeout": -1.0, "arrival": 1.0}.get(outcome, progress)
        terminated = outcome in ("crash", "arrival")
        truncated = outcome == "timeout"
        self._episode_open = not (terminated or truncated)
        return self._observe(), float(reward), terminated, truncated, self._info(outcome)

    def render(self) -> np.ndarray | None:
        """Top-down RGB: obstacles, the path flown so far, start (green), goal
        (red, with its arrival circle) and the UAV with its heading (blue)."""
        if self.render_mode != "rgb_array":
            return None
        return self.top_view()

    def close(self) -> None:
        self.world.close()

    def _enter(self, layout_seed: int, scene: Scene | None = None) -> None:
        """Fly layout `layout_seed` from now on (its free cells found once)."""
        if self.world is not None and self.scene.layout_seed == layout_seed:
            return
        known = self._layouts.get(layout_seed)
        scene = known.scene if known else scene or build_scene(self.scene.key, layout_seed)
        if self.world is not None:
            self.world.close()
        self.world = World(scene, self.camera, self.cfg.altitude, self.cfg.uav_radius)
        try:
            here = known or self._layouts.setdefault(layout_seed, _Layout.of(self.world, self.cfg))
        except ValueError:
            self.world.close()
            raise
        self.scene, self.free_mask, self.grid_x, self.grid_y, self.free_cells = \
            here.scene, here.free_mask, here.grid_x, here.grid_y, here.free_cells

    # -- pieces -------------------------------------------------------------

    def top_view(self, size: int = 512) -> np.ndarray:
        img, mpp = self.world.top_view(size)
        half = len(img) * mpp / 2

        def px(x: float, y: float) -> tuple[float, float]:
            return (x + half) / mpp, (half - y) / mpp

        if hasattr(self, "x"):
            pts = [px(*q) for q in self.path]
            for (c0, r0), (c1, r1) in zip(pts, pts[1:]):
                n = int(max(abs(c1 - c0), abs(r1 - r0))) + 1
                for t in np.linspace(0.0, 1.0, n + 1):
                    _disk(img, c0 + (c1 - c0) * t, r0 + (r1 - r0) * t, 1.2, (40, 90, 220))
            _ring(img, *px(*self.goal), self.cfg.arrival_radius / mpp, (200, 30, 30))
            _disk(img, *px(*self.goal), 4, (200, 30, 30))
            _disk(img, *px(*self.start), 4, (30, 160, 60))
            cx, cy = px(self.x, self.y)
            for t in np.linspace(0, 12, 13):
                _disk(img, cx + t * math.cos(self.yaw), cy - t * math.sin(self.yaw), 1.0, (20, 20, 120))
            _disk(img, cx, cy, 3.5, (20, 20, 120))
        return img

    def _check_action(self, action) -> float:
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape not in ((), (1,)):
            raise ValueError(f"action must have shape (1,) (yaw rate in [-1, 1]), got shape {arr.shape}")
        a = float(arr.reshape(()))
        if not math.isfinite(a):
            raise ValueError(f"action must be finite, got {a}")
        return min(1.0, max(-1.0, a))

    def _distance(self) -> float:
        return math.hypot(self.goal[0] - self.x, self.goal[1] - self.y)

    def nearest_free_cell(self, pt: tuple[float, float]) -> tuple[int, int]:
        """The free cell (row, column) nearest a point."""
        cells = self.free_cells
        d = (self.grid_x[cells[:, 1]] - pt[0]) ** 2 + (self.grid_y[cells[:, 0]] - pt[1]) ** 2
        j, i = cells[int(np.argmin(d))]
        return int(j), int(i)

    def _progress_distance(self) -> float:
        """The distance whose decrease Eq. 7 rewards (EnvConfig.progress): the
        straight line, or the free path from the nearest free cell plus the
        step to it (free cells keep `passage_radius` from obstacles, so near
        a wall the nearest is on the vehicle's side of it). A step's progress
        is clipped to the distance flown: the grid's steps of 0.25 m are not
        the vehicle's."""
        if self._to_goal is None:
            return self._distance()
        j, i = self.nearest_free_cell((self.x, self.y))
        return float(self._to_goal[j, i]) + math.hypot(self.grid_x[i] - self.x, self.grid_y[j] - self.y)

    def bearing(self) -> float:
        """beta: signed angle (rad) from the heading to the goal, + = goal on the left."""
        return _wrap(math.atan2(self.goal[1] - self.y, self.goal[0] - self.x) - self.yaw)

    def _observe(self) -> dict[str, np.ndarray]:
        depth = self.world.depth(self.x, self.y, self.yaw)
        cfg = self.cfg
        if cfg.depth_noise > 0:
            depth *= 1.0 + cfg.depth_noise * self.np_random.standard_normal(depth.shape).astype(np.float32)
        depth *= 1.0 / self._range
        np.clip(depth, 0.0, 1.0, out=depth)
        if cfg.depth_dropout > 0:
            depth[self.np_random.random(depth.shape) < cfg.depth_dropout] = 0.0
        state = state_vector(self._distance(), self.yaw, self.bearing(), self.scene.diagonal,
                             self.cfg.distance_input)
        return {"depth": depth[None], "state": state}

    def _info(self, outcome: str) -> dict[str, Any]:
        info = {"outcome": outcome, "position": (self.x, self.y), "yaw": self.yaw,
                "distance": self._distance(), "step": self.steps, "goal": self.goal,
                "layout_seed": self.scene.layout_seed}
        if outcome == "crash":  # where the touched obstacle was: ahead, or beside, out of the camera's view
            info["obstacle_bearing"] = self.world.obstacle_bearing(self.x, self.y, self.yaw)
        return info

    def _sample_point(self) -> tuple[float, float]:
        j, i = self.free_cells[self.np_random.integers(len(self.free_cells))]
        jitter = self.np_random.uniform(-0.5, 0.5, 2) * self.cfg.grid_resolution
        return float(self.grid_x[i] + jitter[0]), float(self.grid_y[j] + jitter[1])

    def _sample_goal(self) -> tuple[float, float]:
        """A free point at least min_separation away (the farthest of 64 draws
        if the site is too small for that)."""
        best, best_d = None, -1.0
        for _ in range(64):
            g = self._sample_point()
            d = math.hypot(g[0] - self.x, g[1] - self.y)
            if d >= self.cfg.min_separation:
                return g
            if d > best_d:
                best, best_d = g, d
        return best

    def _sample_start(self) -> tuple[float, float, float]:
        """A random free pose from which the vehicle can reach any heading:
        `start_view` metres free ahead and room for a full turn to one side,
        so no episode begins with an unavoidable crash."""
        for _ in range(256):
            x, y = self._sample_point()
            yaw = float(self.np_random.uniform(-math.pi, math.pi))
            if self.world.ray_free(x, y, yaw, self.cfg.start_view) and (
                    self.turn_free(x, y, yaw, +1) or self.turn_free(x, y, yaw, -1)):
                return x, y, yaw
        raise RuntimeError(f"no start pose with room to turn in scene {self.scene.name}")

    @property
    def turn_radius(self) -> float:
        """Radius of the circle flown at full yaw rate (about 0.95 m)."""
        return self.cfg.speed / self._rate_max

    def turn_free(self, x: float, y: float, yaw: float, side: int) -> bool:
        """True when the full-rate turning circle on `side` (+1 left, -1 right)
        from pose (x, y, yaw) is clear of obstacles (with 0.1 m to spare)."""
        r = self.turn_radius
        cx, cy = x - side * r * math.sin(yaw), y + side * r * math.cos(yaw)
        return not self.world.collides(cx, cy, round(r + self.cfg.uav_radius + 0.1, 3))

    def describe(self) -> dict[str, Any]:
        """The scene's and the env's parameters, for `navctl env list`."""
        return {**asdict(self.cfg), "scene": self.scene.key, "name": self.scene.name,
                "size_m": list(self.scene.size), "obstacles": len(self.scene.obstacles),
                "max_steps": self.max_steps,
                "flyable_area_m2": float(self.free_mask.sum() * self.cfg.grid_resolution ** 2)}


def fly(x: float, y: float, yaw: float, omega: float, omega_c: float, speed: float, h: float,
        tau: float) -> tuple[float, float, float, float]:
    """The vehicle's kinematics over h seconds: the yaw rate omega follows the
    commanded omega_c through a first-order lag (time constant tau, integrated
    exactly), the vehicle flies `speed` along its mean heading. Returns the
    new (x, y, yaw, omega); the env and the simulated vehicle share it."""
    decay = math.exp(-h / tau)
    dyaw = omega_c * h + (omega - omega_c) * tau * (1.0 - decay)
    heading = yaw + dyaw / 2
    return (x + speed * h * math.cos(heading), y + speed * h * math.sin(heading), _wrap(yaw + dyaw),
            omega_c + (omega - omega_c) * decay)


def _wrap(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def _disk(img: np.ndarray, cx: float, cy: float, r: float, color: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    r0, r1 = max(0, int(cy - r)), min(h, int(cy + r) + 1)
    c0, c1 = max(0, int(cx - r)), min(w, int(cx + r) + 1)
    if r0 >= r1 or c0 >= c1:
        return
    yy, xx = np.mgrid[r0:r1, c0:c1]
    img[r0:r1, c0:c1][(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = color


def _ring(img: np.ndarray, cx: float, cy: float, r: float, color: tuple[int, int, int]) -> None:
    for t in np.linspace(0, 2 * math.pi, max(16, int(8 * r))):
        _disk(img, cx + r * math.cos(t), cy + r * math.sin(t), 1.0, color)
