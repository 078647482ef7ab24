"""The serial training loop, checkpoints and resume, on real envs and torch."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cli import NAVCTL
from test_learning import TINY_NET

from navctl.common import runfolder
from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.config import preset
from navctl.learner.core import HTARADrQ
from navctl.learner.serial import evaluate, train_serial


def quick(algo="htaradrq", **kw):
    base = dict(height=16, width=24, batch_size=8, net=TINY_NET, total_steps=240, seed_steps=80,
                eval_every=120, eval_episodes=2, checkpoint_every=100, sub_steps=3)
    return preset("cpu", algo, **{**base, **kw})


# `navctl train --set`s of a run small enough for a test
TINY_SETS = ["--set", "height=16", "--set", "width=24", "--set", "batch_size=8", "--set", "seed_steps=60",
             "--set", "eval_every=100", "--set", "eval_episodes=2", "--set", "checkpoint_every=100",
             "--set", "net.filters=8", "--set", "net.lstm_hidden=16", "--set", "net.hidden=32",
             "--set", "net.strides=[2,1,1,1]"]


def navctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([NAVCTL, *args], capture_output=True, text=True, timeout=600)


def quiet(_: str) -> None:
    pass


def folder_files(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` and its bytes: to show that a command changed nothing there."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("algo", ["sac", "drq", "adrq", "taradrq", "htaradrq"])
def test_smoke_run_of_every_algorithm(tmp_path, algo):
    algo_state = train_serial(quick(algo), "open", tmp_path / algo, seed=0, log=quiet)
    c = algo_state.counters
    assert c.env_steps >= 240 and c.episodes > 0
    assert sum(c.sub_updates) >= 240 - 80 - 10  # one update per step after the seed phase
    assert (c.master_updates > 0) == (algo == "htaradrq")
    lines = [json.loads(x) for x in (tmp_path / algo / "metrics.jsonl").read_text().splitlines()]
    assert {x["kind"] for x in lines} >= {"episode", "eval"}
    assert (tmp_path / algo / "checkpoints" / "latest").is_file()
    assert list((tmp_path / algo / "tb").iterdir())


def test_master_reward_is_the_sum_of_its_sub_rewards(tmp_path):
    algo = train_serial(quick("htaradrq"), "open", tmp_path / "h", seed=1, log=quiet)
    rep = algo.replay
    reward_at: dict[int, float] = {}
    for ring in rep.sub:
        for j in range(len(ring)):
            reward_at[int(ring.obs[j])] = float(ring.reward[j])
    m = rep.master
    assert len(m) > 10
    for j in range(len(m)):
        o, o2 = int(m.obs[j]), int(m.next_obs[j])
        assert int(m.steps[j]) == o2 - o and 1 <= o2 - o <= 3
        assert float(m.reward[j]) == pytest.approx(sum(reward_at[i] for i in range(o, o2)), abs=1e-5)
    assert (m.steps[: len(m)] < 3).any()  # episodes also end mid-segment


def test_checkpoint_resume_keeps_counters_and_outputs(tmp_path):
    cfg = quick("htaradrq")
    run = tmp_path / "run"
    trained = train_serial(cfg, "open", run, seed=0, log=quiet)
    restored = HTARADrQ(cfg, seed=123)
    restored.load(run)
    assert restored.counters == trained.counters
    # the replay comes back whole, and only the newest checkpoint carries it
    parts = [(trained.replay.store, restored.replay.store)] + list(zip(trained.replay.sub, restored.replay.sub)) \
        + [(trained.replay.master, restored.replay.master)]
    for a, b in parts:
        for key, value in a.arrays().items():
            np.testing.assert_array_equal(value, b.arrays()[key], err_msg=key)
    assert restored.replay.transitions == trained.replay.transitions > 100
    rng = np.random.default_rng(0)
    batch_a = trained.replay.sample(trained.replay.sub[0], 8, rng)
    batch_b = restored.replay.sample(restored.replay.sub[0], 8, np.random.default_rng(0))
    torch.testing.assert_close(batch_a.next_frames, batch_b.next_frames)
    with_replay = sorted(p.parent.name for p in (run / "checkpoints").glob("step_*/replay.npz"))
    assert with_replay == [checkpoint.resolve(run).name] and len(list((run / "checkpoints").glob("step_*"))) > 1
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (4, 4, 16, 24), dtype=torch.uint8, generator=g)
    state = torch.rand(4, 3, generator=g)
    for a, b in zip(trained.subs, restored.subs):
        fa, wa = a.policy.critic.features(frames, state)
        fb, wb = b.policy.critic.features(frames, state)
        torch.testing.assert_close(fa, fb)
        torch.testing.assert_close(wa, wb)
        torch.testing.assert_close(a.policy.actor(fa)[0], b.policy.actor(fb)[0])
        for sa, sb in zip(a.snapshots, b.snapshots):
            torch.testing.assert_close(sa.q(fa, state[:, :1])[0], sb.q(fb, state[:, :1])[0])
    torch.testing.assert_close(trained.master.net(frames, state), restored.master.net(frames, state))
    opt_a = trained.subs[0].critic_opt.state_dict()["state"]
    opt_b = restored.subs[0].critic_opt.state_dict()["state"]
    torch.testing.assert_close(opt_a[0]["exp_avg"], opt_b[0]["exp_avg"])
    # resume continues the same counters
    before = trained.counters
    cont = train_serial(quick("htaradrq", total_steps=400), "open", run, seed=0, resume=True, log=quiet)
    assert cont.counters.env_steps >= 400 and cont.counters.episodes > before.episodes
    assert cont.counters.version > before.version
    with pytest.raises(runfolder.RunError, match="already holds a run"):
        train_serial(cfg, "open", run, seed=0, log=quiet)


def test_bad_checkpoints_are_refused_with_a_reason(tmp_path):
    run = tmp_path / "drq"
    train_serial(quick("drq", total_steps=120), "open", run, seed=0, log=quiet)
    with pytest.raises(checkpoint.CheckpointError, match="holds a drq checkpoint, not htaradrq"):
        HTARADrQ(quick("htaradrq")).load(run)
    with pytest.raises(checkpoint.CheckpointError, match="does not fit"):
        HTARADrQ(quick("drq", net={**TINY_NET, "filters": 4})).load(run)
    bad = tmp_path / "corrupt"
    shutil.copytree(run, bad)
    ck = checkpoint.resolve(bad)
    data = (ck / "networks.safetensors").read_bytes()
    (ck / "networks.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        HTARADrQ(quick("drq")).load(bad)
    replay = (ck / "replay.npz").read_bytes()
    (ck / "networks.safetensors").write_bytes(data)
    (ck / "replay.npz").write_bytes(replay[: len(replay) // 2])
    with pytest.raises(checkpoint.CheckpointError, match="replay: .*unreadable.*delete .*replay.npz"):
        HTARADrQ(quick("drq")).load(bad)
    np.savez(ck / "replay.npz", **{k: v for k, v in np.load(run / "checkpoints" / ck.name / "replay.npz").items()
                                   if k != "sub0.reward"})
    with pytest.raises(checkpoint.CheckpointError, match="sub0 ring: no 'reward' array"):
        HTARADrQ(quick("drq")).load(bad)
    other = tmp_path / "other"   # a replay of 16x32 frames in a 16x24 run
    train_serial(quick("drq", total_steps=120, width=32), "open", other, seed=0, log=quiet)
    shutil.copy(checkpoint.resolve(other) / "replay.npz", ck / "replay.npz")
    with pytest.raises(checkpoint.CheckpointError, match="'frames' is uint8.*needs uint8"):
        HTARADrQ(quick("drq")).load(bad)
    (ck / "state.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="unreadable"):
        HTARADrQ(quick("drq")).load(bad)
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.resolve(tmp_path / "nothing")


SHIPPED_A = Path(__file__).resolve().parent.parent / "models" / "htaradrq-A-cpu"


@pytest.mark.parametrize("damage, match", [
    (lambda c: c["net"].update(bogus=1), "unknown config keys: net.bogus"),
    (lambda c: c["algo"].update(bogus=True), "unknown config keys: algo.bogus"),
    (lambda c: c.update(bogus=1), "unknown config keys: bogus"),
    (lambda c: c.update(net=[1]), "mappings under net and algo"),
    (lambda c: c.update(batch_size="many"), "batch_size must be an integer >= 1, got .many."),
    (lambda c: c.update(height=2), "too small for conv strides"),
    (lambda c: c.pop("net"), None),   # a missing part is its default: loads (and the net then does not fit)
])
def test_a_checkpoint_whose_config_does_not_fit_is_refused_by_name(tmp_path, damage, match):
    """The shipped A policy (whose state.json, written by an older navctl, holds
    the retired `log_every`: it loads) with its config damaged one way."""
    state = checkpoint.resolve(SHIPPED_A) / "state.json"
    assert "log_every" in json.loads(state.read_text())["config"]
    assert checkpoint.load_agent(SHIPPED_A).cfg.algo.name == "htaradrq"
    bad = tmp_path / "bad"
    shutil.copytree(SHIPPED_A, bad)
    doc = json.loads(state.read_text())
    damage(doc["config"])
    text = json.dumps(doc)
    (checkpoint.resolve(bad) / "state.json").write_text(text)
    if match is None:
        with pytest.raises(checkpoint.CheckpointError, match="does not fit"):
            checkpoint.load_agent(bad)
        return
    with pytest.raises(checkpoint.CheckpointError, match=f"state.json holds no config this navctl reads: .*{match}"):
        checkpoint.config_of(bad)
    proc = subprocess.run([NAVCTL, "eval", "-c", str(bad), "--env", "A", "--episodes", "1"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "holds no config" in proc.stderr and "Traceback" not in proc.stderr
    assert (checkpoint.resolve(bad) / "state.json").read_text() == text, "the file is left as it was"


def test_train_and_eval_from_the_command_line(tmp_path):
    run = tmp_path / "cli"
    proc = navctl("train", "--serial", "--algo", "htaradrq", "--env", "open", "--steps", "150", "--out", str(run),
                  "--variant", "fast", "--set", "master_ratio=1", *TINY_SETS)
    assert proc.returncode == 0, proc.stderr
    assert "eval @ 100" in proc.stdout and "replay:" in proc.stdout and "master ratio 1)" in proc.stdout
    # any run folder ships, its record naming the variant and the train arguments that rebuild its config
    model = tmp_path / "model"
    proc = navctl("experiment", "ship", "--root", str(tmp_path), "--run", "cli", "--out", str(model),
                  "--candidates", "2", "--episodes", "2")
    assert proc.returncode == 0, proc.stderr
    record = json.loads((model / "EVAL.json").read_text())
    assert (record["algo"], record["variant"], record["env"], record["episodes"]) == ("htaradrq", "fast", "open", 2)
    args = record["trained"].split(", ")[0].split()
    assert args[:6] == ["navctl", "train", "--serial", "--algo", "htaradrq", "--env"] and "master_ratio=1" in args
    assert navctl("experiment", "ship", "--root", str(tmp_path), "--run", "none", "--out",
                  str(tmp_path / "m2")).stderr.strip().endswith("holds no run")
    proc = navctl("eval", "--checkpoint", str(run), "--env", "open", "--episodes", "3", "--json",
                  "--out", str(tmp_path / "eval.json"))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert {"success_rate", "collision_rate", "timeout_rate", "mean_collision_steps", "episodes"} <= set(doc)
    assert doc["episodes"] == 3 and doc["algo"] == "htaradrq" and (doc["layout_seed"], doc["layouts"]) == (0, 1)
    proc = navctl("eval", "--checkpoint", str(run), "--env", "open", "--episodes", "2",
                  "--out", str(tmp_path / "u.json"), "--layout-seed", "1000", "--layouts", "2")   # one episode each
    assert proc.returncode == 0, proc.stderr
    assert "open layouts 1000-1001 htaradrq: 2 episodes" in proc.stdout
    unseen = json.loads((tmp_path / "u.json").read_text())
    assert (unseen["layout_seed"], unseen["layouts"]) == (1000, 2)
    proc = navctl("eval", "--checkpoint", str(run), "--env", "open", "--layouts", "2",
                  "--map", str(tmp_path / "m.png"))
    assert proc.returncode == 2 and "--map draws one layout" in proc.stderr
    proc = navctl("eval", "--checkpoint", str(tmp_path / "none"), "--env", "open")
    assert proc.returncode == 2 and "no checkpoint" in proc.stderr
    # the figures
    greedy = tmp_path / "greedy.json"
    assert navctl("env", "rollout", "--env", "open", "--episodes", "2", "--height", "16", "--width", "24",
                  "--out", str(greedy)).returncode == 0
    for args in (("curves", str(run), "--baseline", str(greedy)), ("bars", str(tmp_path / "eval.json"), str(greedy)),
                 ("attention", "--checkpoint", str(run), "--env", "open"), ("hierarchy", str(run), "--alone", "2")):
        png = tmp_path / f"{args[0]}.png"
        proc = navctl("plot", *args, "--out", str(png))
        assert proc.returncode == 0, proc.stderr
        assert png.read_bytes()[:4] == b"\x89PNG"
    assert "last evaluation (step 100): success" in proc.stdout and "hand-overs per episode" in proc.stdout
    assert re.search(r"transitions flown by each sub-policy at step 1\d\d: \[", proc.stdout), proc.stdout
    assert "master mean Q" in proc.stdout
    alone = re.findall(r"checkpoint (\d+): success \d+% with its master, sub-policy 0 alone \d+%, sub-policy 1 "
                       r"alone \d+%, sub-policy 2 alone \d+%", proc.stdout)
    assert len(alone) == len(runfolder.checkpoints(run)) >= 2, proc.stdout
    proc = navctl("plot", "curves", str(tmp_path), "--out", str(tmp_path / "x.png"))
    assert proc.returncode == 2 and "not a training run" in proc.stderr
    flat = tmp_path / "flat"   # a run without a master has no hierarchy to draw
    runfolder.create(flat, quick("drq"), "open", 0, "serial")
    (flat / runfolder.METRICS).touch()
    proc = navctl("plot", "hierarchy", str(flat), "--out", str(tmp_path / "y.png"))
    assert proc.returncode == 2 and "trained drq, which has no master" in proc.stderr


@pytest.mark.parametrize("algo,steps", [("sac", 1500), ("htaradrq", 2000)])
def test_learns_to_reach_the_goal_without_obstacles(tmp_path, algo, steps):
    """The learning test: on the open field each reaches the goal in >= 90 %
    of 20 evaluation episodes within a budget of minutes."""
    cfg = preset("cpu", algo, height=16, width=24, batch_size=32, total_steps=steps, seed_steps=500,
                 eval_every=10 ** 9, checkpoint_every=10 ** 9, lr_sub=1e-3, lr_master=1e-3,
                 eps_decay_steps=1000, net={**TINY_NET, "hidden": 64, "master_hidden": 64})
    algo_state = train_serial(cfg, "open", tmp_path / algo, seed=0, log=quiet)
    from navctl.common.sim.env import UAVNavEnv

    env = UAVNavEnv("open", height=16, width=24)
    result = evaluate(algo_state, env, 20)
    env.close()
    assert result.success_rate >= 0.9, result


def test_sigint_checkpoints_and_resume_continues(tmp_path):
    import signal
    import time

    run = tmp_path / "int"
    sets = ["--set", "height=16", "--set", "width=24", "--set", "seed_steps=100000",
            "--set", "net.filters=8", "--set", "net.strides=[2,1,1,1]", "--set", "eval_every=100000"]
    proc = subprocess.Popen([NAVCTL, "train", "--serial", "--algo", "sac", "--env", "open", "--steps", "100000",
                             "--out", str(run), *sets], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (run / "metrics.jsonl").exists() or (run / "metrics.jsonl").stat().st_size == 0:
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    state = checkpoint.read_state(run)
    steps = state["state"]["counters"]["env_steps"]
    assert 0 < steps < 100000
    proc = subprocess.run([NAVCTL, "train", "--serial", "--resume", "--out", str(run), "--steps", str(steps + 50)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert f"at step {steps}" in proc.stdout and "replay of 0 transitions" not in proc.stdout
    assert "train sac on open" in proc.stdout, "a resumed run flies its own scene, not the default"
    assert checkpoint.read_state(run)["state"]["counters"]["env_steps"] >= steps + 50
    for flag, value, says in (("--env", "A", "trains on open"), ("--seed", "3", "has seed 0"),
                              ("--set", "net.filters=99", "net.* cannot change"),
                              ("--set", "bogus=1", "unknown config keys: bogus"),
                              ("--set", "batch_size=x", "batch_size must be an integer")):
        refused = subprocess.run([NAVCTL, "train", "--serial", "--resume", "--out", str(run), flag, value],
                                 capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2 and says in refused.stderr, refused.stderr


def test_a_metrics_line_torn_by_a_kill_costs_that_record_not_the_curve(tmp_path):
    """A kill mid-write leaves a last line without its newline: the resumed
    run's records start a line of their own, and the curve keeps every
    evaluation but the torn one, with a warning that says so."""
    from navctl.learner.metrics import Metrics, eval_curve

    (tmp_path / "run.json").write_text(json.dumps({"algo": "drq", "env": "A", "seed": 0}))
    first = Metrics(tmp_path, total=100, log=quiet)
    first.write("eval", 5000, {"success_rate": 0.5})
    first.close()
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"kind": "eval", "step": 10000, "succ')          # torn
    resumed = Metrics(tmp_path, total=100, log=quiet)
    resumed.write("eval", 10000, {"success_rate": 0.75})
    resumed.close()
    with pytest.warns(UserWarning, match="skipped 1 line"):
        _, curve = eval_curve(tmp_path)
    assert curve == [(5000, 0.5), (10000, 0.75)]


def test_progress_rate_is_steady_over_its_window():
    """Batches of 64 steps every 10-20 s: the rate over one 10 s gap jumps
    between 0 and 6.4 steps/s; over the window it is the true 3.2."""
    from navctl.common.rate import RecentRate

    rate = RecentRate(window_s=300.0)
    assert rate.add(0.0, 3000) == 0.0  # one sample: no rate yet
    seen = [rate.add(10 * i, 3000 + 64 * (i // 2)) for i in range(1, 200)]
    late = seen[40:]
    assert all(abs(r - 3.2) < 0.15 for r in late), (min(late), max(late))
    assert len(rate.samples) <= 32  # old samples leave the window


def test_a_throttled_actors_rate_never_reads_zero_between_its_batches():
    """A learner-throttled actor flies a batch of 32 steps every 35 s and
    reports every 2 s: over a 30-s window alone, a report found no batch
    inside it and said 0.0 steps/s (as `status` did); reaching back over the
    last bursts it reads within a third of the true 0.91 steps/s, and an
    actor that stops reads 0 after four windows."""
    from navctl.common.rate import RecentRate

    rate = RecentRate(window_s=30.0)
    rate.add(0.0, 0)
    seen = [rate.add(2.0 * i, 32 * (int(2.0 * i) // 35)) for i in range(1, 400)]
    late = seen[100:]
    assert all(0.65 * 32 / 35 <= r <= 32 / 35 * 1.01 for r in late), (min(late), max(late))
    assert len(rate.samples) <= rate.bursts + 2
    stopped = [rate.add(800.0 + 10 * i, 32 * (800 // 35)) for i in range(1, 30)]
    assert stopped == sorted(stopped, reverse=True) and stopped[0] > 0.2 and stopped[-1] == 0.0


def test_progress_counts_its_rates_and_eta_from_the_end_of_the_seed_phase(tmp_path):
    """Random acting in the seed phase runs at 200 steps/s, learning at 3.2:
    no ETA is promised before learning starts, and the first ones after it
    are the learning rate's, not an average with the seed phase (which
    predicted 13.5 minutes for a run of 7-8 hours)."""
    from navctl.learner.metrics import Metrics

    t, lines = [0.0], []
    m = Metrics(tmp_path, total=100_000, seed_steps=2000, log=lines.append, every_s=10.0, clock=lambda: t[0])
    t[0] = 5.0
    m.progress(1000, 10, 0, 1.0)
    assert "eta after the seed phase (2000 steps)" in lines[-1] and "200.0 steps/s" in lines[-1]
    t[0] = 10.0
    m.progress(2000, 20, 0, 1.0)
    for k in range(1, 13):   # a minute of learning: 64 steps every 20 s
        t[0] = 10.0 + 10 * k
        m.episode(2000 + 32 * k, 20 + k, 1.0 if k % 2 else -1.0, "arrival" if k % 2 else "crash", 32)
        m.progress(2000 + 64 * (k // 2), 20 + k, 64 * (k // 2), 0.9)
    m.close()
    eta_min = float(lines[-1].split("eta")[1].split()[0])
    assert eta_min == pytest.approx((100_000 - 2384) / 3.2 / 60, rel=0.1), lines[-1]
    assert "3.2 steps/s" in lines[-1] and "3.2 upd/s" in lines[-1]
    assert "success  50%  crash  50%  return  +0.00" in lines[-1]
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records].count("episode") == 12
    last = records[-1]
    assert last["kind"] == "train" and last["crash_recent"] == 0.5 and last["eta_s"] == pytest.approx(60 * eta_min, rel=0.01)


@pytest.mark.parametrize("ratio", [0.25, 2.0])
def test_the_replay_ratio_sets_updates_per_env_step(tmp_path, ratio):
    """`replay_ratio` sub-policy updates per env step after the seed phase
    (the paper's 1 by default), carried through a resume."""
    run = tmp_path / "run"
    first = train_serial(quick("drq", replay_ratio=ratio, total_steps=200), "open", run, seed=0, log=quiet)
    c = first.counters
    assert sum(c.sub_updates) == int(ratio * (c.env_steps - 80))
    assert checkpoint.config_of(run).replay_ratio == ratio
    cont = train_serial(checkpoint.config_of(run).__class__.from_dict(
        {**checkpoint.config_of(run).to_dict(), "total_steps": 330}), "open", run, seed=0, resume=True, log=quiet)
    assert sum(cont.counters.sub_updates) == int(ratio * (cont.counters.env_steps - 80))


def test_replay_ratio_is_kept_on_resume_and_refused_out_of_range(tmp_path):
    run = tmp_path / "cli"
    sets = ["--set", "height=16", "--set", "width=24", "--set", "batch_size=8", "--set", "seed_steps=40",
            "--set", "eval_every=1000", "--set", "checkpoint_every=50", "--set", "net.filters=8",
            "--set", "net.lstm_hidden=16", "--set", "net.hidden=32", "--set", "net.strides=[2,1,1,1]"]
    proc = navctl("train", "--serial", "--algo", "drq", "--env", "open", "--steps", "80", "--out", str(run),
                  "--threads", "1", "--set", "replay_ratio=0.5", *sets)
    assert proc.returncode == 0, proc.stderr
    assert "replay ratio 0.5" in proc.stdout and "serial: 1 torch thread(s) (--threads)" in proc.stdout
    proc = navctl("train", "--serial", "--resume", "--steps", "120", "--out", str(run))
    assert proc.returncode == 0, proc.stderr
    assert "replay ratio 0.5" in proc.stdout          # kept, not the preset's 1
    assert checkpoint.config_of(run).replay_ratio == 0.5
    for bad in ("0", "-1", "nan", "inf", "1e9"):
        proc = navctl("train", "--serial", "--resume", "--out", str(run), "--set", f"replay_ratio={bad}")
        assert proc.returncode == 2 and "replay_ratio must be" in proc.stderr, (bad, proc.stderr)


def test_a_run_at_its_budget_resumes_to_nothing_and_trains_on_with_more_steps(tmp_path):
    """`make run` again after the run has finished: every resuming command
    says the run is at its budget and exits 0 before it starts anything,
    so no update runs without data and the final checkpoint and curve stay
    byte for byte what was tested. `--steps` beyond the budget trains on."""
    run = tmp_path / "done"
    train_serial(quick("drq", total_steps=120), "open", run, seed=0, log=quiet)

    before = folder_files(run)
    for args in (["train", "--resume", "--actors", "1"], ["train", "--serial", "--resume"],
                 ["learner", "up", "--run", "done", "--resume"], ["learner", "up", "--run", "done", "--resume-if-any"]):
        proc = navctl(*args, "--out", str(run))
        assert proc.returncode == 0, (args, proc.stderr)
        assert re.search(r"is at its budget: \d+ of 120 env steps trained, nothing to do", proc.stdout), \
            (args, proc.stdout)
        assert folder_files(run) == before, args
    proc = navctl("train", "--serial", "--resume", "--steps", "160", "--out", str(run))
    assert proc.returncode == 0, proc.stderr
    assert runfolder.trained_steps(run) >= 160


def test_a_resumed_run_keeps_its_algorithm_preset_variant_scenes_and_seed(tmp_path):
    """--algo, --preset, --variant, --env and --seed that differ from the
    run's own are refused on --resume, by `train` and `learner up` alike,
    before anything changes in the folder (they were ignored: the run went
    on as itself under a command line that said otherwise). The command
    line the run was started with resumes it, and without --env a resumed
    learner serves the run's own scenes, not the default A."""
    run = tmp_path / "r"
    start = ["--algo", "drq", "--variant", "fast", "--env", "open", "--seed", "2", *TINY_SETS]
    proc = navctl("train", "--serial", *start, "--steps", "90", "--out", str(run))
    assert proc.returncode == 0, proc.stderr

    before = folder_files(run)
    for flag, value, says in (("--algo", "sac", "trains drq: --resume keeps its algorithm (--algo sac refused)"),
                              ("--variant", "paper", "trains with the fast variant: --resume keeps it (--variant "
                                                     "paper refused, it would change aug_queries, aug_targets"),
                              ("--preset", "cpu", "trains with a preset of its own: --resume keeps it (--preset cpu "
                                                  "refused, it would change batch_size, height"),
                              ("--env", "A", "trains on open"), ("--seed", "0", "has seed 2")):
        for command in (["train", "--serial"], *([["learner", "up", "--run", "r"]] if flag in ("--variant", "--env")
                                                 else [])):   # both read the same refusals: two of them suffice
            refused = navctl(*command, "--resume", "--steps", "200", "--out", str(run), flag, value)
            assert refused.returncode == 2 and says in refused.stderr, (command, flag, refused.stderr)
            assert folder_files(run) == before, (command, flag)
    proc = navctl("train", "--serial", "--resume", *start, "--steps", "120", "--out", str(run))
    assert proc.returncode == 0, proc.stderr
    assert "train drq on open (custom preset, fast variant" in proc.stdout, proc.stdout
    assert runfolder.trained_steps(run) >= 120
    from navctl.common.wire.bus import free_tcp_endpoint

    learner = subprocess.Popen([NAVCTL, "learner", "up", "--run", "r", "--resume", "--steps", "200", "--out", str(run),
                                "--listen", free_tcp_endpoint()], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    said = []
    for line in learner.stdout:
        said.append(line)
        if " up, listening on " in line:
            break
    learner.terminate()
    said.append(learner.communicate(timeout=60)[0])
    assert learner.returncode == 0 and "learner of run 'r' (drq on open) up" in "".join(said), "".join(said)


def test_one_process_trains_a_run_folder_at_a_time(tmp_path):
    """A second `train` or `learner up` on a folder that a running process
    trains is refused before it writes anything there (two of them, `make
    run` in two terminals, each overwrote the other's checkpoints and
    interleaved their metrics); the lock goes with its holder, even one
    killed by SIGKILL, and the folder can be trained again."""
    import signal
    import time

    run = tmp_path / "busy"
    first = subprocess.Popen([NAVCTL, "train", "--serial", "--algo", "sac", "--env", "open", "--steps", "100000",
                              "--out", str(run), *TINY_SETS, "--set", "seed_steps=100000"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not runfolder.holds_run(run):   # its first checkpoint, at 100 steps
            assert time.time() < deadline and first.poll() is None, first.stderr.read() if first.poll() else ""
            time.sleep(0.2)
        said = f"{run} is being trained by another process (pid {first.pid}): stop it first"
        for args in (["train", "--serial", "--resume"], ["train", "--resume", "--actors", "1"],
                     ["learner", "up", "--run", "busy", "--resume-if-any"], ["train", "--serial", "--env", "open"]):
            config = (run / "config.json").read_bytes()
            proc = navctl(*args, *TINY_SETS, "--out", str(run))
            assert proc.returncode == 2 and said in proc.stderr, (args, proc.stderr)
            assert (run / "config.json").read_bytes() == config and first.poll() is None
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(60)
    steps = runfolder.trained_steps(run) + 50   # its checkpoints every 100 steps
    proc = navctl("train", "--serial", "--resume", "--steps", str(steps), "--out", str(run))
    assert proc.returncode == 0, proc.stderr
    assert runfolder.trained_steps(run) >= steps


def test_train_records_show_who_flew_and_a_shared_replay_balances_the_updates(tmp_path):
    """Every train record of a hierarchical run counts the transitions each
    sub-policy flew; with `shared_sub_replay` the sub-policies' updates stay
    within one of each other, whoever flew."""
    algo = train_serial(quick("htaradrq", shared_sub_replay=True), "open", tmp_path / "h", seed=0, log=quiet)
    updates = algo.counters.sub_updates
    assert max(updates) - min(updates) <= 1 and sum(updates) == algo.counters.env_steps - 80
    flown = [ring.added for ring in algo.replay.sub]
    assert sum(flown) == algo.counters.env_steps and len(set(flown)) > 1   # the master did not share evenly
    records = [json.loads(x) for x in (tmp_path / "h" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if r["kind"] == "train"]
    assert train[-1]["sub_transitions"] == flown


@pytest.mark.parametrize("sets, per_episode", [({}, lambda segments: 30),
                                               ({"master_ratio": 0.5}, lambda segments: 0.5 * segments)])
def test_the_master_is_updated_per_episode_end_or_per_segment(tmp_path, sets, per_episode):
    """Table I's 30 master updates at each episode end after the seed phase,
    or `master_ratio` per N-step segment those episodes added (fractions
    carried over, also through a resume)."""
    run = tmp_path / "run"
    cfg = quick("htaradrq", total_steps=200, **sets)
    train_serial(cfg, "open", run, seed=0, log=quiet)
    cont = train_serial(type(cfg).from_dict({**cfg.to_dict(), "total_steps": 330}), "open", run, seed=0,
                        resume=True, log=quiet)
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    learning = [r for r in records if r["kind"] == "episode" and r["step"] >= 80]
    owed = sum(per_episode(-(-r["length"] // cfg.sub_steps)) for r in learning)
    assert len(learning) > 5 and cont.counters.master_updates == int(owed)
    assert checkpoint.config_of(run).master_ratio == sets.get("master_ratio", 0.0)


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "1e9"])
def test_a_master_ratio_no_one_would_mean_is_refused(bad):
    with pytest.raises(ValueError, match="master_ratio must be"):
        preset("cpu", "htaradrq", master_ratio=float(bad))


def test_training_flies_its_layouts_in_turn_and_evaluates_on_the_first(tmp_path, monkeypatch):
    """`layouts=3`: the serial loop's training episodes fly layouts 0-2 (each
    episode seed's own), its evaluations layout 0 only; the count is kept
    in the run's config and refused where no one would mean it."""
    from navctl.common.sim.env import UAVNavEnv
    from navctl.learner import serial

    flown: dict[int, list[int]] = {}

    class Recording(UAVNavEnv):   # the real env, telling which layout each episode flew
        def reset(self, *, seed=None, options=None):
            obs, info = super().reset(seed=seed, options=options)
            flown.setdefault(id(self), []).append(info["layout_seed"])
            return obs, info

    monkeypatch.setattr(serial, "UAVNavEnv", Recording)
    train_serial(quick("drq", layouts=3), "open", tmp_path / "run", seed=0, log=quiet)
    trained, evaluated = flown.values()   # the loop builds its training env first
    assert set(trained) == {0, 1, 2} and len(trained) > 6 and set(evaluated) == {0}
    assert checkpoint.config_of(tmp_path / "run").layouts == 3
    for bad in (0, 1025):
        with pytest.raises(ValueError, match="layouts must be"):
            preset("cpu", "drq", layouts=bad)


def test_a_run_trained_on_many_layouts_ships_chosen_and_tested_on_layouts_it_never_flew(tmp_path, monkeypatch):
    """`experiment ship` of a `layouts=N` run: chosen on validation layouts
    2000-2014, tested on layout 0 and on the unseen layouts 1000-1019 (what
    `navctl eval` measures there, and what `navctl models` lists); a run whose
    layouts reach those is refused, and its folder left alone."""
    proc = navctl("train", "--serial", "--algo", "sac", "--env", "open", "--steps", "200",
                  "--out", str(tmp_path / "runs" / "many"), *TINY_SETS, "--set", "layouts=3")
    assert proc.returncode == 0, proc.stderr
    model = tmp_path / "models" / "sac-open-layouts"
    proc = navctl("experiment", "ship", "--root", str(tmp_path / "runs"), "--run", "many", "--out", str(model),
                  "--candidates", "2", "--episodes", "3", "--layout-episodes", "1")
    assert proc.returncode == 0, proc.stderr
    assert "on 15 validation episodes (layouts 2000-2014)" in proc.stdout, proc.stdout
    record = json.loads((model / "EVAL.json").read_text())
    assert record["episodes"] == 3 and record["layout_seed"] == 0 and "layouts=3" in record["trained"]
    assert record["selected"]["validation_layouts"] == [2000, 15] and len(record["selected"]["validation_success"]) == 2
    far = record["unseen_layouts"]
    assert (far["layout_seed"], far["layouts"], far["episodes"]) == (1000, 20, 20)
    measured = json.loads(navctl(*far["command"].split()[1:], "--json").stdout)
    assert (measured["layout_seed"], measured["layouts"]) == (1000, 20)
    assert measured["success_rate"] == far["success_rate"], "the record is what navctl eval measures there"
    monkeypatch.setenv("NAVCTL_MODELS", str(tmp_path / "models"))
    listed = {m["name"]: m for m in json.loads(navctl("models", "--json").stdout)["models"]}
    assert listed[model.name]["unseen_layouts"]["success_rate"] == far["success_rate"]
    assert "unseen_layouts" not in listed["htaradrq-A-cpu"]
    table = {line.split()[0]: line.split() for line in navctl("models").stdout.splitlines()[1:]}
    assert table[model.name][6] == f"{far['success_rate']:.0%}" and table["htaradrq-A-cpu"][6] == "-"
    # trained on layouts 0-1000: layout 1000, which it would be tested on, among them
    wide = tmp_path / "runs" / "wide"
    shutil.copytree(tmp_path / "runs" / "many", wide)
    for state in wide.rglob("state.json"):
        doc = json.loads(state.read_text())
        doc["config"]["layouts"] = 1001
        state.write_text(json.dumps(doc))
    proc = navctl("experiment", "ship", "--root", str(tmp_path / "runs"), "--run", "wide", "--out",
                  str(tmp_path / "models" / "wide"))
    assert proc.returncode == 2 and "trained on layouts 0-1000, which hold the layouts" in proc.stderr, proc.stderr
    assert not (tmp_path / "models" / "wide").exists()


def test_training_with_the_square_root_distance_flies_and_records_it(tmp_path, monkeypatch):
    """`distance_input=sqrt`: the serial loop's training and evaluation envs
    both give the policy sqrt(d / scale), and the run, its checkpoints and
    `navctl eval` of them keep it; a name no one would mean is refused."""
    from navctl.common.sim.env import UAVNavEnv
    from navctl.learner import serial

    seen: list[float] = []

    class Recording(UAVNavEnv):   # the real env, telling what distance each episode starts at
        def reset(self, *, seed=None, options=None):
            obs, info = super().reset(seed=seed, options=options)
            seen.append(float(obs["state"][0]) - (info["distance"] / self.scene.diagonal) ** 0.5)
            return obs, info

    monkeypatch.setattr(serial, "UAVNavEnv", Recording)
    train_serial(quick("drq", distance_input="sqrt"), "C", tmp_path / "run", seed=0, log=quiet)
    assert len(seen) > 3 and max(map(abs, seen)) < 1e-6
    assert checkpoint.config_of(tmp_path / "run").distance_input == "sqrt"
    assert runfolder.read(tmp_path / "run").observation.distance_input == "sqrt"
    assert checkpoint.normalisation(tmp_path / "run").distance_input == "sqrt"
    proc = subprocess.run([NAVCTL, "eval", "-c", str(tmp_path / "run"), "--env", "C", "--episodes", "2",
                           "--seed", "0", "--out", str(tmp_path / "t.json")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for bad in ("log", "", None):
        with pytest.raises(ValueError, match="distance_input must be"):
            preset("cpu", "drq", distance_input=bad)


@pytest.mark.parametrize("share,greedy", [(0.5, lambda k: k % 2 == 1), (0.0, lambda k: False)])
def test_a_share_of_training_episodes_flies_as_the_tests_do(tmp_path, monkeypatch, share, greedy):
    """`greedy_episodes=0.5`: every other training episode after the seed phase
    flies with the greedy master and mean actions (the tests' acting), the
    others explore; 0 (Algorithm 1) explores in every one. A share no one
    would mean is refused."""
    from navctl.common.algorithm.acting import Acting
    from navctl.learner import serial

    episodes: list[tuple[int, list[str]]] = []   # (training agent, the modes it acted in)
    act, run = Acting.act, serial.run_episode

    def recording_act(self, mode, epsilon=0.0):
        if episodes and id(self) == episodes[-1][0]:   # not the evaluations' agents
            episodes[-1][1].append(mode)
        return act(self, mode, epsilon)

    def recording_run(env, agent, *args, **kw):
        episodes.append((id(agent), []))
        return run(env, agent, *args, **kw)

    monkeypatch.setattr(Acting, "act", recording_act)
    monkeypatch.setattr(serial, "run_episode", recording_run)
    train_serial(quick("htaradrq", greedy_episodes=share, total_steps=400), "open", tmp_path / "run", seed=0,
                 log=quiet)
    after = [(k, set(modes)) for k, (_, modes) in enumerate(episodes) if "random" not in modes]
    assert len(after) >= 4
    for k, modes in after:
        assert modes == ({"eval"} if greedy(k) else {"explore"}), (k, modes)
    assert checkpoint.config_of(tmp_path / "run").greedy_episodes == share
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="greedy_episodes must be"):
            preset("cpu", "htaradrq", greedy_episodes=bad)


def test_the_progress_reward_is_a_training_choice_the_envs_receive(tmp_path):
    """`--set progress_reward=path` reaches the training and evaluation envs
    the config builds (`env_options`), is kept with the run, and a value no
    one would mean is refused before anything starts."""
    from navctl.common.sim.env import UAVNavEnv

    cfg = quick("htaradrq", progress_reward="path", total_steps=300)
    env = UAVNavEnv("open", **cfg.env_options())
    assert env.cfg.progress == "path" and UAVNavEnv("open", **quick("drq").env_options()).cfg.progress == "straight"
    env.close()
    train_serial(cfg, "open", tmp_path / "run", seed=0, log=quiet)
    assert checkpoint.config_of(tmp_path / "run").progress_reward == "path"
    with pytest.raises(ValueError, match="progress_reward must be one of straight, path"):
        preset("cpu", "htaradrq", progress_reward="geodesic")
