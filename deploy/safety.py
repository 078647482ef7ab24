"""The field deployment's hard limits: the ranges no flag or configuration
may leave, as (low, high, low open). The bridge and the pilot check their
configurations against them, and the command line refuses values outside
them as it parses (navctl.clikit.bounded), so a typo cannot switch the
deadman, the clamps or the fence off."""

from __future__ import annotations

Range = tuple[float, float, bool]

BRIDGE_LIMITS: dict[str, Range] = {
    "deadman_s": (0.0, 2.0, True),          # at most 2 m flown blind at the highest speed allowed
    "failsafe_after_s": (0.0, 30.0, True),
    "setpoint_hz": (10.0, 100.0, False),    # PX4 leaves offboard below 2 Hz; more than 100 is a flood
    "max_yaw_rate_deg": (0.0, 60.0, True),  # the policy's own limit
    "max_speed": (0.0, 3.0, False),         # the policy flew 1 m/s in training
    "max_command_age_s": (0.0, 2.0, True),
    "max_clock_skew_s": (0.0, 1.0, False),
    "max_control_age_s": (0.0, 10.0, True),
    "fence_radius": (0.0, 1000.0, True),
    "fence_max_alt": (0.0, 120.0, True),    # m above home: the usual ceiling for small UAVs
    "telemetry_hz": (0.1, 50.0, False),
}

PILOT_RATE_HZ: Range = (2.0, 50.0, True)     # the bridge's deadman (0.5 s by default) needs more than 2
