"""The throughput benchmarks run end to end (tiny sizes: the path, not the
figures, which these shared machines could not make meaningful anyway)."""

from __future__ import annotations

import json
import subprocess

from test_cli import NAVCTL
from test_distributed import TINY_SETS


def navctl(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([NAVCTL, *args], capture_output=True, text=True, timeout=timeout)


def test_time_to_success_stops_at_the_target_and_draws_the_curve(tmp_path):
    out, result, png = tmp_path / "run", tmp_path / "t.json", tmp_path / "t.png"
    # a target of 0 is met by the first evaluation: the run must stop there, cleanly
    proc = navctl("bench", "time-to-success", "--workdir", str(out), "--env", "open", "--target", "0",
                  "--minutes", "4", "--eval-every", "200", "--eval-episodes", "2", "--actors", "1",
                  "--seed", "3", "--set", "seed_steps=100", *TINY_SETS, "--label", "tiny", "--out", str(result), "--png", str(png))
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(result.read_text())
    assert len(doc["curve"]) >= 1 and all(p["seconds"] > 0 for p in doc["curve"])
    assert doc["time_to_target_s"] == doc["curve"][0]["seconds"] and doc["wall_s"] < 4 * 60
    assert "0% on open after" in proc.stdout
    assert doc["exit_code"] == 0 and (out / "run" / "checkpoints" / "latest").is_file()   # stopped cleanly
    assert json.loads((out / "run" / "run.json").read_text())["seed"] == 3 and "3" in doc["command"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    again = navctl("bench", "time-to-success", "--workdir", str(out), "--minutes", "1")
    assert again.returncode == 2 and "exists" in again.stderr


def test_the_gpu_script_runs_on_a_cpu_with_tiny_sizes(tmp_path):
    out = tmp_path / "gpu.json"
    proc = navctl("bench", "gpu", "--device", "cpu", "--tiny", "--actors", "1", "--minutes", "0.5",
                  "--workdir", str(tmp_path / "gpu"), "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    rows = {(r["preset"], r["variant"]): r for r in doc["learner"]}
    assert set(rows) == {(p, f"{v}+{d}") for p in ("paper", "cpu") for v in ("paper", "fast")
                         for d in ("float32", "bfloat16")}
    assert all(r["sub_updates_per_s"] > 0 and r["master_updates_per_s"] > 0 for r in rows.values())
    assert all(r["encoder_dtype"] == key[1].split("+")[1] for key, r in rows.items())
    assert rows[("cpu", "fast+float32")]["sub_gflop_per_update"] < \
        rows[("cpu", "paper+float32")]["sub_gflop_per_update"] / 2
    assert doc["training"]["exit_code"] == 0 and doc["training"]["env_steps_per_s"] > 0
    proc = navctl("bench", "gpu", "--device", "cuda:99", "--workdir", str(tmp_path / "x"), "--tiny")
    assert proc.returncode == 2 and "--device cuda:99" in proc.stderr and "Traceback" not in proc.stderr


def test_a_training_run_without_figures_is_named_never_a_measured_zero(tmp_path):
    from navctl.learner.gpu_bench import training_record
    from navctl.learner.time_bench import time_to_success

    # a real `navctl train` child that refuses its arguments at once
    run = time_to_success(tmp_path / "t", "A", None, 1.0, ("--set", "no_such_field=1"), lambda line: None)
    record = training_record(run, 1, tmp_path / "t" / "train.log")
    assert run["exit_code"] == 2 and record["env_steps_per_s"] is None
    assert "exited with code 2" in record["problem"] and "train.log" in record["problem"]
    # a run that stopped cleanly before the learner's first rates (start-up took the whole run)
    quiet = {**run, "exit_code": 0, "last_progress": {}}
    assert "no rates within 1 min" in training_record(quiet, 1, tmp_path / "log")["problem"]
    measured = {**quiet, "last_progress": {"env_steps_per_s": 41.5, "updates_per_s": 10.2, "actors": 1, "step": 900}}
    assert "problem" not in training_record(measured, 1, tmp_path / "log")


def test_the_system_bench_trains_a_learner_with_actors_and_times_an_idle_one(tmp_path):
    """A learner and an actor process on loopback, trained for a few seconds,
    then one actor beside an idle learner: every figure is measured, none a
    zero. (The learner used to refuse to start: it had no scene to record.)
    A learner whose training diverges ends the bench with one line."""
    out = tmp_path / "system.json"
    proc = navctl("bench", "system", "--actors", "1", "--seconds", "8", "--set", "seed_steps=50", *TINY_SETS,
                  "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    (row,) = doc["training"]
    assert row["actors"] == 1 and row["variant"] == "paper" and row["learner_threads"] == 1
    assert row["env_steps_per_s"] > 0 and row["updates_per_s"] > 0 and row["actor_reported_steps_per_s"] > 0
    assert doc["idle_learner_actor_steps_per_s"] > 0 and doc["bare_env_steps_per_s"] > 0
    assert "1 actor(s), learner on 1 thread(s), paper variant" in proc.stdout
    # a learner that cannot learn stops the bench, its actors with it (they used to keep it waiting forever)
    proc = navctl("bench", "system", "--actors", "1", "--seconds", "60", "--set", "seed_steps=50",
                  "--set", "lr_sub=1e30", *TINY_SETS, timeout=240)
    assert proc.returncode == 1 and "training stopped: 100 updates in a row skipped" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_the_transport_bench_ingests_every_batch_and_times_the_weights(tmp_path):
    out = tmp_path / "transport.json"
    proc = navctl("bench", "transport", "--actors", "1", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert [r["frames"] for r in doc["ingestion"]] == ["36x64", "144x256"]
    assert all(r["inserted"] == r["transitions"] > 0 and r["lost_batches"] == 0 and r["transitions_per_s"] > 0
               for r in doc["ingestion"])
    assert [(r["preset"], r["actors"]) for r in doc["broadcast"]] == [("cpu", 1), ("paper", 1)]
    assert all(0 < r["latency_ms_median"] <= r["latency_ms_max"] for r in doc["broadcast"])
