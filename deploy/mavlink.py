"""What navctl needs of MAVLink, in one place: the pymavlink import (MAVLink 2),
the body-frame velocity + yaw-rate setpoint, frame conversions, and the
PX4 / ArduPilot differences (mode names and how a mode is requested).

Frames: navctl is ENU (x east, y north, z up, yaw counter-clockwise from
east); MAVLink's LOCAL_NED is x north, y east, z down with yaw clockwise from
north, and MAV_FRAME_BODY_NED is forward, right, down with a positive yaw
rate turning right (clockwise seen from above).
"""

from __future__ import annotations

import math
import os
import socket
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # must precede the pymavlink import
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink

BODY_NED = mav.MAV_FRAME_BODY_NED
# use vx, vy, vz and yaw_rate; ignore position, acceleration and yaw (0x05C7).
# ArduPilot's documented "use velocity" mask 3527 would ignore the yaw rate.
VELOCITY_YAW_RATE = 1479
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight (kill)


NETWORK_LINKS = ("udpin", "udpout", "udp", "tcp", "tcpin")
BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000, 3000000)


def check_url(url: str, baud: int = 57600) -> None:
    """ValueError for a link that would fail later or, worse, silently: an
    unknown kind, a bad port, a host that does not resolve (pymavlink's
    udpout to one runs on sending nothing), a serial device that is not there
    or no pyserial to open it, a baud rate no serial link uses."""
    kind, _, rest = url.partition(":")
    if kind in NETWORK_LINKS:
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"MAVLink link {url!r}: want {kind}:HOST:PORT with a port in 1-65535")
        try:
            socket.getaddrinfo(host, int(port))
        except OSError as e:
            raise ValueError(f"MAVLink link {url!r}: host {host!r} does not resolve ({e})") from None
        return
    device = url.split(",")[0]
    if not device.startswith("/dev/"):
        raise ValueError(f"MAVLink link {url!r}: want {', '.join(k + ':HOST:PORT' for k in NETWORK_LINKS)} "
                         "or a serial device /dev/...")
    try:
        import serial  # noqa: F401  (pymavlink opens serial links with pyserial)
    except ImportError:
        raise ValueError("serial links need pyserial (a navctl dependency: reinstall navctl)") from None
    if not os.path.exists(device):
        raise ValueError(f"MAVLink link {url!r}: no such serial device")
    if baud not in BAUDS:
        raise ValueError(f"baud {baud} is not a serial rate ({', '.join(map(str, BAUDS))})")


def connect(url: str, system: int, component: int, baud: int = 57600) -> mavutil.mavfile:
    """A pymavlink connection: `udpin:HOST:PORT` (listen), `udpout:HOST:PORT`
    (send to), `tcp:HOST:PORT` or a serial device such as /dev/ttyACM0,
    checked first (`check_url`)."""
    check_url(url, baud)
    return mavutil.mavlink_connection(url, source_system=system, source_component=component, baud=baud)


def wrap(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def ned_to_enu(v: tuple[float, float, float]) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]], np.float64)


def enu_to_ned(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[1]), float(v[0]), float(-v[2])


def yaw_ned_to_enu(yaw: float) -> float:
    return wrap(math.pi / 2 - yaw)


yaw_enu_to_ned = yaw_ned_to_enu  # the same reflection both ways


@dataclass(frozen=True)
class Dialect:
    """One autopilot family's conventions. navctl speaks of three modes:
    `offboard` (PX4 OFFBOARD, ArduPilot GUIDED: follow external setpoints),
    `loiter` and `land`."""

    name: str
    autopilot: int                   # MAV_AUTOPILOT_* in its heartbeat
    modes: dict[str, str]            # navctl mode -> the autopilot's mode name

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """param1-3 of MAV_CMD_DO_SET_MODE for a navctl mode."""
        name = self.modes[mode]
        if self.name == "px4":
            _, main, sub = mavutil.px4_map[name]
            return float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
        number = {v: k for k, v in mavutil.mode_mapping_acm.items()}[name]
        return float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0

    def custom_mode(self, name: str) -> int:
        """The heartbeat's custom_mode for an autopilot mode name."""
        if self.name == "px4":
            _, main, sub = mavutil.px4_map[name]
            return (main << 16) | (sub << 24)
        return {v: k for k, v in mavutil.mode_mapping_acm.items()}[name]

    def mode_from_params(self, p2: float, p3: float) -> str | None:
        """The autopilot mode name a DO_SET_MODE asks for, or None."""
        return next((name for mode, name in self.modes.items() if self.set_mode_params(mode)[1:] == (p2, p3)),
                    None)

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "px4":
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            for name, (_, m, s) in mavutil.px4_map.items():
                if (m, s) == (main, sub if main == 4 else 0):  # only AUTO (4) has sub-modes
                    return name
            return f"PX4({main},{sub})"
        return mavutil.mode_mapping_acm.get(custom_mode, f"MODE{custom_mode}")


DIALECTS = {
    "px4": Dialect("px4", mav.MAV_AUTOPILOT_PX4, {"offboard": "OFFBOARD", "loiter": "LOITER", "land": "LAND"}),
    "ardupilot": Dialect("ardupilot", mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                         {"offboard": "GUIDED", "loiter": "LOITER", "land": "LAND"}),
}


def dialect_of(autopilot: int) -> Dialect | None:
    """The dialect of a heartbeat's autopilot field (None: not an autopilot we know)."""
    return next((d for d in DIALECTS.values() if d.autopilot == autopilot), None)
