"""Opening Zenoh sessions the way navctl needs them.

- Explicit endpoints and multicast scouting off by default: a process joins
  exactly the bus it was told to (loopback on one machine, routers across
  hosts), never a stranger's that happens to share the LAN.
- No session is ever opened at import time: a Zenoh session does not survive
  fork (REFERENCES), so processes are started with the spawn method and open
  their own.
- A user's Zenoh config file (auth, TLS, access control) is the base; the
  endpoints given on the command line are laid over it.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Sequence

import zenoh


def session_config(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                   config_file: Path | None = None, multicast: bool = False) -> zenoh.Config:
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    return cfg


def open_session(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: Path | None = None, multicast: bool = False) -> zenoh.Session:
    return zenoh.open(session_config(mode, listen, connect, config_file, multicast))


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A `tcp/host:port` on a port the OS just reported free (for tests and
    one-machine runs; another process could take it in between, rarely)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"
