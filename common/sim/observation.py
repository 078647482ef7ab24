"""The observation contract: what a depth frame and a pose become for the
policy, in training (the env) and in flight (the pilot) alike, and the
record of it every model carries (Normalisation). Pure python and numpy:
the pilot on a companion computer imports it without pybullet or torch.

An observation is {"depth": (1, H, W) float32 in [0, 1] (metres / max
range, clipped), "state": (STATE_SIZE,) float32 [d / scale (or its square
root), yaw / pi, beta / pi]}; the policy's input is the window of the last T
of them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from navctl.common.sim.envconfig import EnvConfig

STATE_SIZE = 3
# the state's observation space
STATE_LOW = np.array([0.0, -1.0, -1.0], np.float32)
STATE_HIGH = np.array([1.0, 1.0, 1.0], np.float32)
# How the goal distance enters the state. "linear", the paper's d / scale, gives the last
# metres of a large scene almost nothing (on C, 1 and 2 m read 0.018 and 0.035), where
# policies circle the goal; "sqrt", sqrt(d / scale), gives them three times the room
# (0.133 and 0.188) and keeps 0 at the goal and 1 at the scene's diagonal.
DISTANCE_INPUTS = ("linear", "sqrt")


def check_distance_input(value: object) -> None:
    if value not in DISTANCE_INPUTS:
        raise ValueError(f"distance_input must be one of {', '.join(DISTANCE_INPUTS)}, got {value!r}")


def state_vector(distance: float, yaw: float, bearing: float, distance_scale: float,
                 distance_input: str = "linear") -> np.ndarray:
    """The state part of an observation: [d / scale clipped to 1 (its square
    root for `distance_input` "sqrt"), yaw / pi, beta / pi] (yaw and the goal
    bearing beta in radians, wrapped to [-pi, pi]). The env and the pilot
    both build it here, so the policy sees the same numbers in training and
    in flight."""
    d = min(1.0, distance / distance_scale)
    return np.array([math.sqrt(d) if distance_input == "sqrt" else d, yaw / math.pi, bearing / math.pi],
                    np.float32)


@dataclass(frozen=True)
class Normalisation:
    """What a model needs to see the world as it did in training, recorded
    with it (run.json, every checkpoint, the ONNX metadata): the goal
    distance that reads 1.0 for each scene it was trained on (the scene's
    site diagonal) and how the distance enters the state, the depth that
    reads 1.0, and the input's resolution and frame window. A pilot or replay flying the model reads it instead of
    trusting a `--env` flag to match."""

    distance_scale: dict[str, float]   # scene -> m (its diagonal)
    max_range: float                   # m
    height: int
    width: int
    frames: int
    distance_input: str = "linear"     # DISTANCE_INPUTS; records from before it was a choice are linear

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
        check_distance_input(self.distance_input)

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
        from navctl.common.sim.scenes import build_scene  # pure python, no pybullet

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
    def of(cls, env: str, height: int, width: int, frames: int, config: EnvConfig | None = None,
           distance_input: str = "linear") -> "Normalisation":
        """The normalisation of a run over the comma list of scenes `env`."""
        from navctl.common.sim.envconfig import EnvConfig
        from navctl.common.sim.scenes import build_scene, depth_range

        c = config or EnvConfig()
        names = list(dict.fromkeys(e.strip() for e in env.split(",") if e.strip()))
        scenes = {n: build_scene(n) for n in names}
        return cls({s.key: s.diagonal for s in scenes.values()}, depth_range([s.key for s in scenes.values()], c),
                   height, width, frames, distance_input)
