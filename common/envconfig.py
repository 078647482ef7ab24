"""The vehicle, sensor and episode parameters of the env, and the
observation contract (what turns a depth frame and a pose into the policy's
input), apart from the env itself so the pilot on a companion computer
reads them without pybullet."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

# the state [d / diagonal, yaw / pi, beta / pi]: its observation space
STATE_LOW = np.array([0.0, -1.0, -1.0], np.float32)
STATE_HIGH = np.array([1.0, 1.0, 1.0], np.float32)


@dataclass(frozen=True)
class EnvConfig:
    """Everything about the vehicle, sensor and episode that is not the scene."""

    height: int = 144
    width: int = 256
    altitude: float = 1.5          # m, fixed
    speed: float = 1.0             # m/s forward (paper IV-A)
    dt: float = 0.5                # s per env step
    substeps: int = 4              # kinematic / collision samples per step (0.125 m apart)
    yaw_rate_max_deg: float = 60.0
    yaw_lag_tau: float = 0.2       # s, first-order lag of the yaw rate
    uav_radius: float = 0.25       # m, collision sphere
    arrival_radius: float = 1.0    # m
    min_separation: float = 8.0    # m between start and goal
    start_view: float = 3.0        # m of free flight straight ahead at the start
    hfov_deg: float = 90.0
    near: float = 0.1
    far: float = 10.0              # m, camera far plane and default max range
    max_steps: int | None = None   # None: the scene's own limit
    grid_resolution: float = 0.25  # m, free-space grid for start/goal sampling
    passage_radius: float = 0.8    # m, probe that defines flyable free space
    # sensor realism, all off by default
    max_range: float | None = None  # m; beyond reads as max range (1.0)
    depth_noise: float = 0.0        # std of multiplicative Gaussian noise
    depth_dropout: float = 0.0      # probability a pixel reads 0 (no return)

    @property
    def max_step_reward(self) -> float:
        """The largest |reward| one step can give (Eq. 7): +-1 at an episode's
        end, else the progress d_pre - d_cur, at most the distance flown."""
        return max(1.0, self.speed * self.dt)

    def validate(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"depth image must be at least 8x8, got {self.height}x{self.width}")
        if self.substeps < 1 or self.dt <= 0 or self.speed <= 0:
            raise ValueError("dt, speed and substeps must be positive")
        if self.speed * self.dt / self.substeps > self.uav_radius:
            raise ValueError("collision samples would be further apart than the UAV radius: "
                             "raise substeps")
        if self.max_range is not None and not 0 < self.max_range <= self.far:
            raise ValueError(f"max_range must lie in (0, far={self.far}], got {self.max_range}")
        if not 0 <= self.depth_dropout < 1 or self.depth_noise < 0:
            raise ValueError("depth_dropout must lie in [0, 1) and depth_noise be >= 0")


def state_vector(distance: float, yaw: float, bearing: float, distance_scale: float) -> np.ndarray:
    """The state part of an observation: [d / scale clipped to 1, yaw / pi,
    beta / pi] (yaw and the goal bearing beta in radians, wrapped to
    [-pi, pi]). The env and the pilot both build it here, so the policy sees
    the same numbers in training and in flight."""
    return np.array([min(1.0, distance / distance_scale), yaw / math.pi, bearing / math.pi], np.float32)


@dataclass(frozen=True)
class Normalisation:
    """What a model needs to see the world as it did in training, recorded
    with it (run.json, every checkpoint, the ONNX metadata): the goal
    distance that reads 1.0 for each scene it was trained on (the scene's
    site diagonal), the depth that reads 1.0, and the input's resolution and
    frame window. A pilot or replay flying the model reads it instead of
    trusting a `--env` flag to match."""

    distance_scale: dict[str, float]   # scene -> m (its diagonal)
    max_range: float                   # m
    height: int
    width: int
    frames: int

    def __post_init__(self) -> None:
        scales = self.distance_scale
        if not isinstance(scales, dict) or not scales or not all(
                isinstance(k, str) and isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 1e4
                for k, v in scales.items()):
            raise ValueError(f"distance_scale must map scene names to lengths in (0, 10 km], got {scales!r}")
        if not (isinstance(self.max_range, (int, float)) and math.isfinite(self.max_range) and self.max_range > 0):
            raise ValueError(f"max_range must be a positive length, got {self.max_range!r}")
        if not all(isinstance(v, int) and v > 0 for v in (self.height, self.width, self.frames)):
            raise ValueError("height, width and frames must be positive integers")

    @property
    def scenes(self) -> str:
        return ",".join(self.distance_scale)

    def scale_for(self, scene: str | None) -> tuple[str, float]:
        """(scene, distance scale) to fly with: the model's one scene when
        `scene` is None, else that scene's own diagonal (a model flown in
        another scene sees it as `navctl eval --env` shows it). A model of
        several scenes needs the scene named."""
        if scene is None:
            if len(self.distance_scale) > 1:
                raise ValueError(f"the model was trained on {self.scenes}: name the scene it flies "
                                 "(--env), whose size normalises the goal distance")
            return next(iter(self.distance_scale.items()))
        from navctl.common.scenes import build_scene   # pure python, no pybullet

        built = build_scene(scene)
        return built.key, self.distance_scale.get(built.key, built.diagonal)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, doc: Any) -> "Normalisation":
        """ValueError for anything but a complete, plausible record."""
        if not isinstance(doc, dict):
            raise ValueError(f"an observation normalisation is a map, got {type(doc).__name__}")
        try:
            return cls(**doc)
        except TypeError as e:
            raise ValueError(f"not an observation normalisation: {e}") from None

    @classmethod
    def of(cls, env: str, height: int, width: int, frames: int, config: EnvConfig | None = None) -> "Normalisation":
        """The normalisation of a run over the comma list of scenes `env`."""
        from navctl.common.scenes import build_scene

        c = config or EnvConfig()
        names = list(dict.fromkeys(e.strip() for e in env.split(",") if e.strip()))
        scenes = {n: build_scene(n) for n in names}
        return cls({s.key: s.diagonal for s in scenes.values()}, float(c.max_range or c.far), height, width, frames)
