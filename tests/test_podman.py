"""The image built and the compose file run by a real container engine
(podman and podman-compose): a router, a learner and two actors train on a
container network, `navctl status` from the host sees the learner's version
rise, and `down` then `up` resumes the run from its volume.

Minutes of building and a container engine: not part of `make test`. Run it
with `make test-containers` (which sets NAVCTL_PODMAN=1); extra `podman
build` arguments (a local torch wheel, a proxy's CA) in
NAVCTL_PODMAN_BUILD_ARGS, the base image in NAVCTL_PODMAN_BASE (default: one
made here with debootstrap from Debian's packages, as docs/distributed.md
describes)."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from test_cli import NAVCTL

from navctl.common.wire.bus import free_tcp_endpoint

ROOT = Path(__file__).resolve().parent.parent
BASE = "localhost/navctl-base"

pytestmark = pytest.mark.skipif(os.environ.get("NAVCTL_PODMAN") != "1",
                                reason="builds an image and runs compose with podman: `make test-containers`")


def sh(*argv: str, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)
    assert proc.returncode == 0, f"{shlex.join(argv)}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def base_image(tmp: Path) -> str:
    """NAVCTL_PODMAN_BASE, or a Debian bookworm base made with debootstrap (once)."""
    if os.environ.get("NAVCTL_PODMAN_BASE"):
        return os.environ["NAVCTL_PODMAN_BASE"]
    if subprocess.run(["podman", "image", "exists", BASE]).returncode != 0:
        rootfs = tmp / "rootfs"
        sh("debootstrap", "--variant=minbase", "--include=python3,python3-venv,python3-pip", "bookworm", str(rootfs))
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        sh("podman", "import", "-", BASE, stdin=tar.stdout)
        assert tar.wait() == 0
    return BASE


def status(config: Path, run: str) -> dict:
    proc = subprocess.run([NAVCTL, "status", "--run", run, "--zenoh-config", str(config), "--wait", "3", "--json"],
                          capture_output=True, text=True, timeout=60)
    return json.loads(proc.stdout) if proc.returncode == 0 else {"learner": None, "actors": []}


def wait_for(config: Path, run: str, ok, seconds: float) -> dict:
    deadline, doc = time.time() + seconds, {}
    while time.time() < deadline:
        doc = status(config, run)
        if ok(doc):
            return doc
        time.sleep(2)
    raise AssertionError(f"not seen in {seconds:.0f} s: last status {doc}")


@pytest.mark.timeout(3600)   # an image build with an empty cache takes many minutes
def test_podman_builds_the_image_and_compose_trains_and_resumes(tmp_path):
    for tool in ("podman", "podman-compose"):
        assert shutil.which(tool), f"{tool} is not installed (apt-get install podman podman-compose runc)"
    extra = shlex.split(os.environ.get("NAVCTL_PODMAN_BUILD_ARGS", ""))
    t0 = time.time()
    sh("podman", "build", *extra, "--build-arg", f"BASE={base_image(tmp_path)}", "-f", "docker/Dockerfile",
       "-t", "navctl", ".", cwd=ROOT, timeout=1800)
    print(f"image built in {time.time() - t0:.0f} s")
    assert "htaradrq-A-cpu" in sh("podman", "run", "--rm", "navctl", "models").stdout   # the models came along

    port = free_tcp_endpoint().rsplit(":", 1)[1]
    project = f"navctl-test-{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "NAVCTL_ROUTER_PORT": port}
    compose = ["podman-compose", "-p", project, "-f", str(ROOT / "docker" / "compose.yaml")]
    # the learner's credentials, through the port compose publishes on the host's loopback
    config = tmp_path / "host.json5"
    config.write_text((ROOT / "docker" / "zenoh" / "learner-usrpwd.json5").read_text()
                      .replace("tcp/router:7447", f"tcp/127.0.0.1:{port}"))
    try:
        sh(*compose, "up", "-d", "--no-build", env=env, timeout=300)
        first = wait_for(config, "compose", lambda d: d["learner"] and d["learner"]["version"] > 0
                         and len(d["actors"]) >= 2, 300)
        later = wait_for(config, "compose", lambda d: d["learner"] and d["learner"]["version"] > first["learner"]["version"]
                         and d["learner"]["env_steps"] > first["learner"]["env_steps"], 300)
        print("status from the host:", {k: later["learner"][k] for k in ("version", "updates", "env_steps")},
              [(a["id"], a.get("steps_per_s")) for a in later["actors"]])
        assert all(a.get("env", "A") == "A" for a in later["actors"])
        sh(*compose, "down", env=env, timeout=300)   # SIGINT to the learner: it checkpoints

        sh(*compose, "up", "-d", "--no-build", env=env, timeout=300)
        again = wait_for(config, "compose", lambda d: d["learner"] is not None, 300)
        learner_log = sh("podman", "logs", f"{project}_learner_1").stdout
        print(learner_log[-1500:])
        assert "resumed " in learner_log, learner_log[-3000:]
        # the learner leaves the actors beside it their cores (one host, no CPU quotas)
        assert "less 3 busy process(es) beside it" in learner_log and "OpenMP wait passive" in learner_log
        assert again["learner"]["env_steps"] >= later["learner"]["env_steps"], (again["learner"], later["learner"])
    finally:
        subprocess.run([*compose, "down", "-v"], env=env, capture_output=True, timeout=300)
