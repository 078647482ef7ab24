"""Shared helpers: small real pybullet scenes built from primitives."""

from __future__ import annotations

import os

import pytest
import torch

import navctl  # noqa: F401  (registers the gymnasium ids)
from navctl.common.sim.env import UAVNavEnv
from navctl.common.sim.scenes import Primitive, Scene, perimeter

SMALL = {"height": 36, "width": 64}

# Tiny networks run fastest on one thread, and the suite's processes (and CI's
# neighbours) would otherwise fight over the two cores with spinning OpenMP
# threads: one thread here and in every subprocess the tests start.
os.environ["OMP_NUM_THREADS"] = "1"
torch.set_num_threads(1)


def custom_scene(*obstacles: Primitive, size: tuple[float, float] = (40.0, 40.0),
                 max_steps: int = 100) -> Scene:
    """A walled site holding exactly `obstacles` (plus its perimeter)."""
    return Scene("test", "Test", size, tuple(perimeter(size, 3.0, 0.2)) + obstacles, max_steps)


@pytest.fixture
def make_env():
    """Build envs that are closed after the test, small images by default."""
    made: list[UAVNavEnv] = []

    def make(scene="A", **kw) -> UAVNavEnv:
        env = UAVNavEnv(scene, **{**SMALL, **kw})
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()
