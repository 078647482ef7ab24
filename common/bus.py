"""Opening Zenoh sessions the way navctl needs them.

- Explicit endpoints and multicast scouting off by default: a process joins
  exactly the bus it was told to (loopback on one machine, routers across
  hosts), never a stranger's that happens to share the LAN.
- No session is ever opened at import time: a Zenoh session does not survive
  fork (REFERENCES), so processes are started with the spawn method and open
  their own.
- A user's Zenoh config file (auth, TLS, access control) is the base and
  decides the mode; the endpoints given on the command line are laid over it.
  `secure_config` writes such files for each role.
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
    if config_file:
        cfg = zenoh.Config.from_file(str(config_file))  # its mode wins: a secured bus makes clients
    else:
        cfg = zenoh.Config()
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


ROLES = ("router", "learner", "actor", "pilot", "ground", "vehicle")


def secure_config(role: str, auth: str, run: str = "*", endpoints: Sequence[str] = (), user: str = "",
                  password: str = "", dictionary_file: str = "", ca: str = "", cert: str = "",
                  key: str = "") -> dict:
    """A Zenoh config (as a dict, to write as JSON5) for one role of a secured
    bus: `auth` is "usrpwd" (user/password over any link) or "mtls" (TLS links,
    both sides with certificates from one CA; subjects are certificate common
    names). The router gets the access-control rules of navctl.common.protocol;
    learner, actors and vehicle-side processes connect to it as clients."""
    from navctl.common.protocol import access_control

    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if auth not in ("usrpwd", "mtls"):
        raise ValueError(f"auth must be usrpwd or mtls, got {auth!r}")
    router = role == "router"
    scheme = "tls" if auth == "mtls" else "tcp"
    eps = list(endpoints) or [f"{scheme}/{'0.0.0.0' if router else '127.0.0.1'}:7447"]
    if auth == "mtls" and not all(e.startswith("tls/") for e in eps):
        raise ValueError("mTLS needs tls/HOST:PORT endpoints")
    cfg: dict = {"mode": "router" if router else "client", "scouting": {"multicast": {"enabled": False}},
                 ("listen" if router else "connect"): {"endpoints": eps}}
    if auth == "usrpwd":
        usrpwd = {"dictionary_file": dictionary_file or "/etc/navctl/zenoh-users.txt"} if router else \
            {"user": user or role, "password": password or "CHANGE-ME"}
        cfg["transport"] = {"auth": {"usrpwd": usrpwd}}
    else:
        side = "listen" if router else "connect"
        cfg["transport"] = {"link": {"tls": {
            "root_ca_certificate": ca or "/etc/navctl/tls/ca.pem", "enable_mtls": True,
            f"{side}_private_key": key or f"/etc/navctl/tls/{role}-key.pem",
            f"{side}_certificate": cert or f"/etc/navctl/tls/{role}.pem"}}}
    if router:
        cfg["access_control"] = access_control(
            run, subject="usernames" if auth == "usrpwd" else "cert_common_names")
    return cfg
