"""The thread policy: decided from the cores a process really has and the
busy processes it starts, applied before OpenMP loads, printed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from navctl.common.threads import decide, keep_freed_memory


def test_threads_are_the_cores_left_after_the_busy_processes():
    assert decide("learner", others=3, cores=2, elsewhere=0).torch_threads == 1   # the main job on 2 cores
    assert decide("learner", others=9, cores=16, elsewhere=0).torch_threads == 7  # 8 actors + 1 evaluator
    alone = decide("serial", others=0, cores=2, elsewhere=0)
    assert alone.torch_threads == 2 and not alone.shared
    asked = decide("serial", others=0, requested=4, cores=2, elsewhere=0)
    assert asked.torch_threads == 4 and asked.shared and "--threads" in asked.line()   # more threads than cores
    line = decide("learner", others=3, cores=2, elsewhere=0).line()
    assert line.startswith("learner: 1 torch thread(s)") and "passive" in line


def test_a_machine_busy_with_other_work_leaves_fewer_threads_that_do_not_spin(monkeypatch):
    """Processes this one did not start count too (the load average): two
    spinning threads beside three other busy processes ran 25x slower."""
    busy = decide("serial", others=0, cores=2, elsewhere=3)
    assert busy.torch_threads == 1 and busy.shared
    assert busy.line() == ("serial: 1 torch thread(s) (2 core(s) less 0 busy process(es) beside it and 3 "
                           "elsewhere (load average), at least 1); OpenMP wait passive (cores shared)")
    assert decide("serial", others=0, cores=16, elsewhere=3).torch_threads == 13
    monkeypatch.setattr(os, "getloadavg", lambda: (3.7, 2.0, 1.0))   # what the machine's load says, by default
    assert decide("serial", cores=2).elsewhere == 3 and decide("serial", cores=8).torch_threads == 5


def _run(code: str, env: dict[str, str], prefix: list[str] = ()) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


@pytest.mark.skipif(not shutil.which("taskset"), reason="needs taskset (util-linux)")
def test_the_cores_are_the_affinity_not_the_hosts_count():
    proc = _run("from navctl.common.threads import available_cores; print(available_cores())", {},
                ["taskset", "-c", "0"])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "1"


def test_shared_cores_make_openmp_wait_passively_from_its_start():
    """OMP_WAIT_POLICY only counts if set before OpenMP loads: libgomp's own
    report of its settings (OMP_DISPLAY_ENV) says how long a waiting thread
    spins: 0 iterations when passive, 300,000 by default."""
    code = ("from navctl.common.threads import apply, decide\n"
            "apply(decide('learner', others=3, cores=2, elsewhere=0))\n"
            "import torch; torch.ones(1000, 1000).sum()\n"
            "print(torch.get_num_threads())")
    env = {"OMP_DISPLAY_ENV": "VERBOSE", "OMP_WAIT_POLICY": "", "OMP_NUM_THREADS": ""}
    shared, alone = _run(code, env), _run(code.replace("others=3", "others=0"), env)
    assert shared.returncode == 0 and alone.returncode == 0, shared.stderr + alone.stderr
    assert shared.stdout.split()[-1] == "1" and alone.stdout.split()[-1] == "2"
    if "GOMP_SPINCOUNT" not in shared.stderr:
        pytest.skip("this torch's OpenMP is not libgomp, which reports its spin count")
    assert "GOMP_SPINCOUNT = '0'" in shared.stderr
    assert "GOMP_SPINCOUNT = '0'" not in alone.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_kept_on_glibc():
    assert keep_freed_memory() is True
