"""The thread policy: decided from the cores a process really has and the
busy processes it starts, applied before OpenMP loads, printed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from navctl.common import threads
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


def test_a_learner_updating_its_master_beside_its_sub_policies_splits_the_cores_between_them():
    """A hierarchical run's learner runs torch on two threads at once: their
    two OpenMP teams together never outnumber the cores."""
    from navctl.common.algorithm.config import preset
    from navctl.experiment import PROTOCOLS, RunSpec, _learner_threads

    alone = decide("learner", others=0, cores=16, elsewhere=0, update_threads=2)
    assert alone.torch_threads == 8 and not alone.shared
    assert alone.line() == ("learner: 8 torch thread(s) for each of its 2 update threads (16 core(s) less 0 busy "
                            "process(es) beside it, shared by 2 update threads, at least 1); OpenMP wait active "
                            "(cores to itself)")
    main_job = decide("learner", others=3, cores=2, elsewhere=0, update_threads=2)
    assert main_job.torch_threads == 1 and main_job.shared
    asked = decide("learner", requested=3, cores=4, elsewhere=0, update_threads=2)
    assert asked.torch_threads == 3 and asked.shared and "3 torch thread(s) for each of its 2 update threads (--threads)" \
        in asked.line()
    assert threads.learner_update_threads(preset("cpu", "htaradrq").algo.hierarchical) == 2
    assert threads.learner_update_threads(preset("cpu", "drq").algo.hierarchical) == 1
    # `experiment run --jobs`: a learner's share of the cores, split where it has two update threads
    paper, hard = PROTOCOLS["paper"], PROTOCOLS["hard"]
    assert _learner_threads(6, RunSpec("h", "htaradrq", "A", 0, "main"), paper) == 3
    assert _learner_threads(1, RunSpec("h", "htaradrq", "A", 0, "main"), paper) == 1
    assert _learner_threads(6, RunSpec("d", "drq", "A", 0, "main"), paper) == 6
    assert _learner_threads(6, RunSpec("h", "htaradrq", "B-hard", 0, "main", protocol="hard"), hard) == 6  # serial


def test_a_machine_busy_with_other_work_leaves_fewer_threads_that_do_not_spin(monkeypatch):
    """Work this process did not start counts too: two spinning threads
    beside three other busy processes ran 25x slower."""
    busy = decide("serial", others=0, cores=2, elsewhere=3)
    assert busy.torch_threads == 1 and busy.shared
    assert busy.line() == ("serial: 1 torch thread(s) (2 core(s) less 0 busy process(es) beside it and 3 "
                           "busy elsewhere, at least 1); OpenMP wait passive (cores shared)")
    assert decide("serial", others=0, cores=16, elsewhere=3).torch_threads == 13
    monkeypatch.setattr(threads, "busy_elsewhere", lambda: 3)   # what the cores are busy with, by default
    assert decide("serial", cores=2).elsewhere == 3 and decide("serial", cores=8).torch_threads == 5


# Two readings of /proc/stat 1 s (100 ticks per cpu) apart: cpu0 fully busy
# (user + system), cpu1 idle but for 25 ticks of user, cpu2 all iowait.
_STAT_0 = """cpu  3000 0 600 9000 100 0 0 0 0 0
cpu0 1000 0 200 3000 0 0 0 0 0 0
cpu1 1000 0 200 3000 0 0 0 0 0 0
cpu2 1000 0 200 3000 100 0 0 0 0 0
intr 12345 0 0

ctxt 999
"""
_STAT_1 = """cpu  3125 0 650 9075 200 0 0 0 0 0
cpu0 1075 0 225 3000 0 0 0 0 0 0
cpu1 1025 0 200 3075 0 0 0 0 0 0
cpu2 1000 0 200 3000 200 0 0 0 0 0
intr 12400 0 0
ctxt 1200
"""


def test_the_busy_cores_are_read_per_cpu_from_proc_stat():
    assert threads.busy_cores(_STAT_0, _STAT_1) == pytest.approx(1.25)          # idle and iowait are idle
    assert threads.busy_cores(_STAT_0, _STAT_1, {1, 2}) == pytest.approx(0.25)  # only the cpus it may run on
    with pytest.raises(ValueError):
        threads.busy_cores("", "intr 1\n")


@pytest.mark.alone
@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="Linux's /proc/stat")
def test_work_elsewhere_counts_while_it_runs_and_not_once_it_stops():
    """The 1-minute load average, read before, still counted a run stopped a
    moment earlier (a resumed run took one thread on two idle cores) and
    not one started a moment before; the cores' busy time now does neither."""
    before = threads.busy_elsewhere()
    if before >= threads.available_cores():
        pytest.skip("every core is busy already: one more process cannot show")
    spin = subprocess.Popen([sys.executable, "-c", "import time\nend = time.time() + 30\nwhile time.time() < end: pass"])
    try:
        time.sleep(0.3)
        during = threads.busy_elsewhere()   # a core's worth of work, started 0.3 s ago
    finally:
        spin.kill()
        spin.wait()
    after = threads.busy_elsewhere()
    assert during >= before + 1 and after <= during - 1, (before, during, after)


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
