"""The vehicle, sensor and episode parameters of the env, apart from the env
itself so the pilot on a companion computer reads them without pybullet."""

from __future__ import annotations

from dataclasses import dataclass

from navctl.common.sim.observation import check_distance_input

PROGRESS = ("straight", "path")   # EnvConfig.progress


def check_progress(value: object, name: str = "progress") -> None:
    """ValueError unless `value` names one of the PROGRESS measures."""
    if value not in PROGRESS:
        raise ValueError(f"{name} must be one of {', '.join(PROGRESS)}, got {value!r}")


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
    # how the goal distance enters the state (navctl.common.sim.observation.DISTANCE_INPUTS)
    distance_input: str = "linear"
    # what Eq. 7's progress d_pre - d_cur measures: the straight line to the goal (the paper), or
    # the shortest free path to it ("path"), which rewards the way round a wall rather than into it
    # (a training signal from the simulator's map; the policy never sees it)
    progress: str = "straight"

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
        check_distance_input(self.distance_input)
        check_progress(self.progress)

