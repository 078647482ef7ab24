"""Shared helpers: small real pybullet scenes built from primitives, a
check that no process a test starts outlives it, and the lock that lets a
test marked `alone` run while no other does (`make test` runs the suite
in one pytest-xdist worker per core)."""

from __future__ import annotations

import fcntl
import os
import signal
import time
from pathlib import Path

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


def _live_children() -> dict[int, str]:
    """This process's running children (not zombies, not multiprocessing's
    resource tracker, which lives as long as the process that started it)."""
    found = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            pids = (task / "children").read_text().split()
        except FileNotFoundError:  # a thread that ended
            continue
        for pid in pids:
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except (FileNotFoundError, ProcessLookupError):
                continue
            if state != "Z" and "resource_tracker" not in cmd:
                found[int(pid)] = cmd.strip()
    return found


def signal_another_thread(pid: int, sig: int) -> int:
    """Send `sig` to process `pid` by way of one of its threads other than
    the main one (kill(2) on that thread's id: the process's signal, offered
    to that thread first), as the kernel may deliver any signal sent to a
    process. Returns the thread's id."""
    deadline = time.time() + 10
    while not (others := sorted(int(t.name) for t in Path(f"/proc/{pid}/task").iterdir() if int(t.name) != pid)):
        assert time.time() < deadline, f"process {pid} has no thread besides its main one"
        time.sleep(0.1)
    os.kill(others[-1], sig)
    return others[-1]


@pytest.fixture(autouse=True)
def alone_when_marked(request, tmp_path_factory):
    """Every test holds one lock file of the whole run (all workers') shared;
    one marked `alone` holds it exclusively, so it starts once the tests in
    flight have ended and none starts beside it."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base   # workers' folders lie in the run's
    with open(root / "alone.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX if request.node.get_closest_marker("alone") else fcntl.LOCK_SH)
        yield


@pytest.fixture(autouse=True)
def no_process_outlives_its_test():
    """A process a test started and forgot (a `finally` that does not stop
    it) flies on through the rest of the suite, taking its cores: the test
    that left it fails, and it is killed."""
    before = set(_live_children())
    yield
    deadline = time.time() + 10  # time for what is stopping to finish
    while (left := {p: c for p, c in _live_children().items() if p not in before}) and time.time() < deadline:
        time.sleep(0.2)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"still running after the test: {left}"
