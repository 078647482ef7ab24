"""Opening Zenoh sessions the way navctl needs them.

- Explicit endpoints and multicast scouting off by default: a process joins
  exactly the bus it was told to (loopback on one machine, routers across
  hosts), never a stranger's that happens to share the LAN.
- No session is ever opened at import time: a Zenoh session does not survive
  fork (docs/references.md, "Sessions and fork"), so processes are started with the spawn method and open
  their own.
- A user's Zenoh config file (auth, TLS, access control) is the base and
  decides the mode; the endpoints given on the command line are laid over it.
  `secure_config` writes such files for each role.
- Secure by default: a session that would listen on or connect to anything
  but loopback without authentication (user/password or mTLS) is refused
  (`Exposed`, naming what anyone on the network could then do) unless the
  caller says `insecure`. A peer given nothing to listen on listens on
  loopback only (Zenoh's own default is every interface, on a random port).
"""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path
from typing import Any, Sequence

import zenoh

NETWORK = re.compile(r"^(tcp|udp|tls|quic|ws)/")  # links that reach other machines (unixsock-* do not)
LOOPBACK = re.compile(r"^[a-z]+/(127\.\d{1,3}\.\d{1,3}\.\d{1,3}|\[::1\]|localhost):\d+$")
OPEN_BUS = "publish and read everything on this bus"


class Exposed(ValueError):
    """A session that would reach beyond this machine without authentication."""


def session_config(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                   config_file: Path | None = None, multicast: bool = False, insecure: bool = False,
                   exposes: str = OPEN_BUS) -> zenoh.Config:
    """The config of a navctl session; `Exposed` if it would leave loopback
    unauthenticated and `insecure` is not given (`exposes` says what anyone
    on the network could then do, for the refusal)."""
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
    mode = json.loads(cfg.get_json("mode"))
    if not insecure and mode == "peer" and not listen and not _endpoints(cfg, "listen", mode, explicit=True):
        cfg.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if not insecure and not _authenticated(cfg):
        beyond = [e for side in ("listen", "connect") for e in _endpoints(cfg, side, mode)
                  if NETWORK.match(e) and not LOOPBACK.match(e)]
        if beyond or multicast:
            what = ", ".join(beyond) or "multicast scouting"
            raise Exposed(f"refusing {what} without authentication: anyone who reaches it could {exposes}; "
                          "use a --zenoh-config from `navctl zenoh-config --deployment`, or --insecure")
    return cfg


def _endpoints(cfg: zenoh.Config, side: str, mode: str, explicit: bool = False) -> list[str]:
    """The endpoints a session of `mode` will listen on or connect to (Zenoh
    keeps defaults per mode: {"router": [...], "peer": [...]}); with
    `explicit`, none where only Zenoh's defaults apply."""
    value: Any = json.loads(cfg.get_json(f"{side}/endpoints") or "[]")
    if isinstance(value, dict):
        if explicit and set(value) == {"router", "peer"} and value.get("peer") == ["tcp/[::]:0"]:
            return []  # Zenoh's built-in default, not the user's choice
        value = value.get(mode, [])
    return [str(e) for e in value]


def _authenticated(cfg: zenoh.Config) -> bool:
    """User/password (a user, or a router's dictionary) or mutual TLS."""
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd") or "{}") or {}
    tls = json.loads(cfg.get_json("transport/link/tls") or "{}") or {}
    return bool(usrpwd.get("user") or usrpwd.get("dictionary_file") or tls.get("enable_mtls"))


def open_session(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: Path | None = None, multicast: bool = False, insecure: bool = False,
                 exposes: str = OPEN_BUS) -> zenoh.Session:
    return zenoh.open(session_config(mode, listen, connect, config_file, multicast, insecure, exposes))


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
    names). The router gets the access-control rules of navctl.common.wire.protocol;
    learner, actors and vehicle-side processes connect to it as clients."""
    from navctl.common.wire.protocol import access_control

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


def write_deployment(folder: Path, router_host: str, port: int = 7447, run: str = "*",
                     listen_host: str = "0.0.0.0") -> dict[str, Path]:
    """The whole user/password bus of a deployment in one folder: a fresh
    random password per role, the router's user file and config (listening
    on `listen_host`, navctl's access rules), and one client config per role
    connecting to `router_host`; every file readable by its owner only.
    Returns role -> config file (plus "users" -> the user file)."""
    import os
    import secrets

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES if role != "router"}

    def private(path: Path, text: str) -> Path:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(path, 0o600)  # also when the file was there before
        return path

    users = private(folder / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    files = {"users": users, "router": private(folder / "router.json5", json.dumps(secure_config(
        "router", "usrpwd", run, [f"tcp/{listen_host}:{port}"], dictionary_file=str(users.resolve())), indent=2))}
    for role, password in passwords.items():
        cfg = secure_config(role, "usrpwd", run, [f"tcp/{router_host}:{port}"], user=role, password=password)
        files[role] = private(folder / f"{role}.json5", json.dumps(cfg, indent=2))
    return files
