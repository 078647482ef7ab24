"""navctl: HTARADrQ UAV navigation, trained by distributed deep RL over Zenoh
and flown on the same bus.

Importing navctl registers the gymnasium ids of its scenes:
navctl/ObstacleCourse-v0 (A), navctl/Corridor-v0 (B), navctl/PowerPlant-v0 (C)
and navctl/OpenField-v0.
"""

from navctl.common.sim.registration import register_envs

__version__ = "0.1.0"

register_envs()
