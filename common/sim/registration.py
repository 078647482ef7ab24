"""Gymnasium ids for the scenes; run when `navctl` is imported."""

import gymnasium as gym

from navctl.common.sim.scenes import SCENES


def register_envs() -> None:
    """Register every scene once (re-imports and reloads are harmless)."""
    for spec in SCENES.values():
        if spec.env_id not in gym.registry:
            gym.register(id=spec.env_id, entry_point="navctl.common.sim.env:UAVNavEnv",
                         kwargs={"scene": spec.key})
