"""How many torch threads a process takes, decided once at its start.

Why this exists (docs/performance.md, "Learner speed"): torch starts one OpenMP thread per
core, and OpenMP threads spin while they wait. Beside any other busy process
(actors, evaluators, a second `--jobs` run) a team of two spinning threads on
two cores runs at a few percent of its speed, and one preempted member stalls
the whole team at every barrier. So every command that runs torch asks
`decide` with the cores it really has (affinity and cgroup quota, not the
host's count) and the busy processes it starts beside itself, then `apply`s
the answer before torch is imported and prints `ThreadPlan.line()`.

- torch threads = the cores left after the other busy processes, at least 1
  (`--threads` overrides it, and is honoured in every mode); the others are
  those it starts beside itself plus the work already running elsewhere
  on its cores (their busy time over a quarter of a second, in cores, rounded): a
  serial run started beside a training run took two spinning threads and
  ran 25x slower than on one. Not the load average, which lags by a
  minute: a run stopped and resumed at once read the stopped run's load
  and took one thread on two idle cores for hours;
- a process with several threads that run torch at once (the distributed
  learner of a hierarchical run updates its master beside its sub-policies)
  splits those cores between them, so its OpenMP teams together never
  outnumber the cores;
- where the process shares cores (others, or more threads than cores asked
  for), OpenMP waits passively (OMP_WAIT_POLICY=PASSIVE): a waiting thread
  sleeps instead of burning the core an actor needs;
- glibc's allocator keeps freed memory instead of returning it to the kernel
  after each update (each update allocates and frees the same ~100 MB; given
  back, every reuse page-faults it in again: ~5,000 minor faults per update).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_KEEP_BYTES = 1 << 30   # free memory below this stays with the process
_MMAP_BYTES = 1 << 25   # allocations below this come from the heap (32 MiB, glibc's ceiling on 64-bit)


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup v2
    (or v1) CPU quota such as a container's `--cpus`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = _cgroup_quota()
    return max(1, min(cores, math.ceil(quota))) if quota else max(1, cores)


def _cgroup_quota() -> float | None:
    try:
        text = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        if text and text[0] != "max":
            return int(text[0]) / int(text[1])
    except (OSError, ValueError, IndexError):
        pass
    try:
        q = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        p = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return q / p if q > 0 and p > 0 else None
    except (OSError, ValueError):
        return None


def busy_elsewhere(window_s: float = 0.25) -> int:
    """Cores' worth of work already running on this process's cores, measured
    over the next `window_s` from /proc/stat and rounded (this process sleeps
    meanwhile, so it is not counted); where there is no /proc/stat, the
    1-minute load average rounded down, or 0."""
    try:
        before = Path("/proc/stat").read_text()
        time.sleep(window_s)
        after = Path("/proc/stat").read_text()
        return math.floor(busy_cores(before, after, _affinity()) + 0.5)
    except (OSError, ValueError):
        pass
    try:
        return int(os.getloadavg()[0])
    except (OSError, AttributeError):
        return 0


def busy_cores(before: str, after: str, cpus: set[int] | None = None) -> float:
    """Cores busy between two readings of /proc/stat: the non-idle share of
    each `cpuN` line's time (idle and iowait are idle; guest time is already in
    user), summed over `cpus` (every one listed where None)."""
    def times(text: str) -> dict[int, tuple[int, int]]:
        out = {}
        for line in text.splitlines():
            name, *fields = line.split() or [""]
            if name.startswith("cpu") and name[3:].isdigit():
                v = [int(f) for f in fields[:8]]
                out[int(name[3:])] = (sum(v), v[3] + v[4])   # (all, idle + iowait)
        return out

    t0, t1 = times(before), times(after)
    if not t1:
        raise ValueError("no cpuN lines in /proc/stat")
    busy = 0.0
    for cpu in t1.keys() & t0.keys() & (cpus if cpus is not None else t1.keys()):
        total, idle = t1[cpu][0] - t0[cpu][0], t1[cpu][1] - t0[cpu][1]
        busy += (total - idle) / total if total > 0 else 0.0
    return busy


def _affinity() -> set[int] | None:
    return os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None


@dataclass(frozen=True)
class ThreadPlan:
    role: str          # who decides: "learner", "serial", "bench", ...
    cores: int         # cores the process has
    others: int        # busy processes it starts beside itself
    torch_threads: int
    requested: bool    # --threads gave the count
    elsewhere: int = 0  # cores' worth of work already running on its cores
    update_threads: int = 1  # its threads that run torch at once, each with torch_threads

    @property
    def shared(self) -> bool:
        """Whether the cores are shared, so OpenMP must not spin."""
        return self.others + self.elsewhere > 0 or self.torch_threads * self.update_threads > self.cores

    def line(self) -> str:
        load = f" and {self.elsewhere} busy elsewhere" if self.elsewhere else ""
        split = f", shared by {self.update_threads} update threads" if self.update_threads > 1 else ""
        why = "--threads" if self.requested else \
            f"{self.cores} core(s) less {self.others} busy process(es) beside it{load}{split}, at least 1"
        each = f" for each of its {self.update_threads} update threads" if self.update_threads > 1 else ""
        wait = "passive (cores shared)" if self.shared else "active (cores to itself)"
        return f"{self.role}: {self.torch_threads} torch thread(s){each} ({why}); OpenMP wait {wait}"


def decide(role: str, others: int = 0, requested: int | None = None, cores: int | None = None,
           elsewhere: int | None = None, update_threads: int = 1) -> ThreadPlan:
    """`elsewhere` defaults to what the cores are busy with now (`busy_elsewhere`)."""
    cores = available_cores() if cores is None else cores
    elsewhere = busy_elsewhere() if elsewhere is None else elsewhere
    threads = requested if requested is not None else max(1, (cores - others - elsewhere) // update_threads)
    return ThreadPlan(role, cores, others, threads, requested is not None, elsewhere, update_threads)


def apply(plan: ThreadPlan) -> ThreadPlan:
    """Set up this process as `plan` says. OMP_WAIT_POLICY is read when
    OpenMP loads (with torch), so where torch is already imported it cannot
    change any more; the environment still carries it to spawned children."""
    if plan.shared:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    keep_freed_memory()
    import torch

    torch.set_num_threads(plan.torch_threads)
    return plan


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory (see the module docstring);
    False where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return all(mallopt(param, value) == 1 for param, value in
               ((_M_MMAP_THRESHOLD, _MMAP_BYTES), (_M_TRIM_THRESHOLD, _KEEP_BYTES), (_M_TOP_PAD, 64 << 20)))


def start(role: str, others: int, requested: int | None, say=print, update_threads: int = 1) -> ThreadPlan:
    """Decide and apply this process's torch threads before torch is
    imported, and say so: the first line every torch command prints."""
    plan = apply(decide(role, others, requested, update_threads=update_threads))
    say(plan.line())
    return plan


def busy_beside_learner(actors: int, scenes: int) -> int:
    """The busy processes `navctl train` starts beside its learner: the
    actors and one evaluation actor per scene (what its threads leave room for)."""
    return actors + scenes


def learner_update_threads(hierarchical: bool) -> int:
    """The distributed learner's threads that run torch at once: the
    sub-policies' trainer, and in a hierarchical run the master's beside it
    (navctl.learner.service)."""
    return 2 if hierarchical else 1
