"""The policies that ship in models/: each loads as a checkpoint, its
EVAL.json states what it achieved, and on fresh episodes it flies better
than the greedy baseline beyond doubt and as well as its record says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import AgentPolicy
from navctl.common.evaluation import difference_interval, run_episodes
from navctl.common.sim.baselines import make_baseline

MODELS = Path(__file__).resolve().parent.parent / "models"
SHIPPED = sorted(p.name for p in MODELS.iterdir() if p.is_dir())
# episodes no training (random seeds), evaluation (10,000,000..), validation
# (5,000,000..) or test (0..) flies
FRESH_SEED, FRESH_EPISODES = 20_000_000, 20


def test_the_shipped_models_are_the_expected_ones():
    assert {"htaradrq-A-cpu", "htaradrq-B-cpu", "htaradrq-C-cpu"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_model_beats_greedy_on_fresh_episodes_as_its_record_says(name, make_env):
    folder = MODELS / name
    record = json.loads((folder / "EVAL.json").read_text())
    assert record["episodes"] >= 100 and 0.0 <= record["success_rate"] <= 1.0
    agent = checkpoint.load_agent(folder)
    assert agent.cfg.algo.name == name.split("-")[0] == record["algo"]
    size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    assert size < 8 * 2 ** 20, "shipped policies are policy-only checkpoints"
    env = make_env(record["env"], **agent.cfg.env_options())
    n = FRESH_EPISODES
    learned = round(n * run_episodes(env, AgentPolicy(agent), n, seed=FRESH_SEED).success_rate)
    greedy = round(n * run_episodes(env, make_baseline("greedy", env), n, seed=FRESH_SEED).success_rate)
    assert difference_interval(learned, n, greedy, n)[0] > 0, f"{learned} against greedy's {greedy} of {n}"
    recorded = round(record["success_rate"] * record["episodes"])
    low, high = difference_interval(learned, n, recorded, record["episodes"])
    assert low < 0 < high, f"{learned} of {n} fresh episodes against {recorded} of {record['episodes']} on record"


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_models_record_is_what_eval_measures(name, make_env):
    """EVAL.json's figure is what `navctl eval` gives on its test episodes,
    and on the unseen layouts where a model trained on many records them.
    Within two episodes of 100: another convolution kernel (the channels-last
    encoder, or another CPU's) sums in another order and can flip a near miss,
    as it flipped one episode each on A and B."""
    folder = MODELS / name
    record = json.loads((folder / "EVAL.json").read_text())
    agent = checkpoint.load_agent(folder)
    env = make_env(record["env"], **agent.cfg.env_options())
    measured = run_episodes(env, AgentPolicy(agent), record["episodes"], seed=record["seed"])
    assert abs(measured.success_rate - record["success_rate"]) <= 0.02, (measured.success_rate, record)
    if far := record.get("unseen_layouts"):
        env = make_env(record["env"], layout_seed=far["layout_seed"], layouts=far["layouts"],
                       **agent.cfg.env_options())
        measured = run_episodes(env, AgentPolicy(agent), far["episodes"], seed=0)
        assert abs(measured.success_rate - far["success_rate"]) <= 0.02, (measured.success_rate, far)


def test_loading_a_policy_leaves_the_process_on_one_torch_thread():
    """Acting beside other busy processes with several torch threads was ~50x
    slower (see `checkpoint.load_agent`); a fresh process (not this one, whose
    conftest already chose one thread) set to two beforehand."""
    import subprocess
    import sys

    code = ("import torch; torch.set_num_threads(2); from navctl.common.algorithm import checkpoint; "
            f"checkpoint.load_agent({str(MODELS / 'htaradrq-A-cpu')!r}); print(torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "1"


def test_eval_shows_how_the_master_shares_the_flying_and_can_be_overruled(tmp_path):
    """`navctl eval` of a hierarchical policy: each sub-policy's share of
    the steps and how often it hands over; `--sub-policy K` flies K alone
    (the master overruled, no hand-overs), which changes the flight;
    `--by-detour` splits the same episodes by the shortest path's detour,
    `--map` draws them; a policy without a master refuses the overrule."""
    from test_cli import navctl

    model = str(MODELS / "htaradrq-B-cpu")
    base = json.loads(navctl("eval", "-c", model, "--env", "B", "--episodes", "4", "--by-detour", "--json",
                             "--map", str(tmp_path / "map.png")).stdout)
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    shares = base["sub_policy_share"]
    assert len(shares) == 3 and abs(sum(shares) - 1) < 0.01 and sum(s > 0 for s in shares) >= 2, shares
    assert sum(r["episodes"] for r in base["success_by_detour"]) == 4
    assert base["sub_policy_switches"] > 0   # two sub-policies or more flew: the master handed over
    assert all(r["detour"][0] >= 1.0 for r in base["success_by_detour"])
    alone = [json.loads(navctl("eval", "-c", model, "--env", "B", "--episodes", "4", "--sub-policy", str(k),
                               "--json").stdout) for k in range(3)]
    for k, doc in enumerate(alone):
        assert doc["sub_policy_share"] == [1.0 if j == k else 0.0 for j in range(3)] and doc["sub_policy_alone"] == k
        assert doc["sub_policy_switches"] == 0
    assert any(doc["mean_return"] != base["mean_return"] for doc in alone)
    kept = json.loads(navctl("eval", "-c", model, "--env", "B", "--episodes", "4", "--keep-margin", "1e6",
                             "--json").stdout)   # the master's first pick flies each whole episode
    assert kept["sub_policy_switches"] == 0 and kept["keep_margin"] == 1e6 and base["keep_margin"] == 0.0
    bad = navctl("eval", "-c", model, "--env", "B", "--episodes", "1", "--sub-policy", "3", check=False)
    assert bad.returncode == 2 and "sub-policies 0-2" in bad.stderr


def test_flight_map_marks_crashes_arrivals_and_timeouts_without_warnings(tmp_path):
    """The `--map` figure: each ending drawn (a crash's x, an arrival's dot, a
    timeout's square), and nothing printed on the user's terminal beside it."""
    import warnings

    import numpy as np

    from navctl.common.evaluation import Flight
    from navctl.common.figures import flights_figure

    path = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 1.5]])
    flights = [Flight(path + k, [0, 1], [k % 3, (k + 1) % 3], outcome)
               for k, outcome in enumerate(("crash", "arrival", "timeout"))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flights_figure(np.full((64, 64, 3), 200, np.uint8), 0.25, flights, tmp_path / "map.png", "three endings")
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_measures_what_a_soft_target_pays_and_flies_sampled_actions():
    """`--entropy`: the flying sub-policy's entropy per step and alpha times
    it, per step and over the 1 / (1 - gamma) horizon, beside the same
    flights (the probe's samples do not move the deterministic actions);
    `--sampled` flies sampled actions as training does, the same ones for
    the same seed."""
    from test_cli import navctl

    model = str(MODELS / "htaradrq-C-cpu")
    args = ("eval", "-c", model, "--env", "C", "--episodes", "2", "--seed", "0")
    plain = json.loads(navctl(*args, "--json").stdout)
    probed = json.loads(navctl(*args, "--entropy", "--json").stdout)
    assert "soft_value" not in plain and probed["outcomes"] == plain["outcomes"]
    assert probed["mean_return"] == plain["mean_return"]
    soft = probed["soft_value"]
    assert soft["alpha"] == 0.1 and soft["in_critic_target"] is True and -5 < soft["entropy_per_step"] < 0.7
    assert soft["bonus_per_step"] == pytest.approx(0.1 * soft["entropy_per_step"], abs=1e-4)
    assert soft["bonus_over_horizon"] == pytest.approx(soft["bonus_per_step"] / (1 - 0.99), abs=0.01)
    assert "a soft target pays alpha * H" in navctl(*args, "--entropy").stdout
    sampled = [json.loads(navctl(*args, "--sampled", "--json").stdout) for _ in range(2)]
    assert sampled[0]["actions"] == "sampled" and plain["actions"] == "mean"
    assert sampled[0]["mean_return"] == sampled[1]["mean_return"] != plain["mean_return"]   # seeded, not the mean
    both = json.loads(navctl(*args, "--sampled", "--entropy", "--json").stdout)   # the probe draws its own samples
    assert both["mean_return"] == sampled[0]["mean_return"] and both["outcomes"] == sampled[0]["outcomes"]


def test_an_installed_package_finds_its_models_without_a_path(tmp_path):
    """`pip install .` (not editable) carries the shipped models as package
    data: from a folder far from the checkout, `navctl models` lists them
    and `navctl deploy fly --env A` flies scene A's with no --checkpoint."""
    import os
    import shutil
    import subprocess
    import sys

    repo = MODELS.parent
    src, site = tmp_path / "src", tmp_path / "site"
    shutil.copytree(repo, src, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info",
                                                              "__pycache__", "tests", "docs"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(src)], check=True, capture_output=True, timeout=300)
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("NAVCTL_MODELS", None)

    def navctl(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "navctl.cli", *args], capture_output=True, text=True,
                              cwd=tmp_path, env=env, timeout=300)

    listed = json.loads(navctl("models", "--json").stdout)
    table = navctl("models").stdout.splitlines()   # the long variant names keep their own column
    assert len(table) == len(listed["models"]) + 1 and \
        all(line.split()[1] == m["algo"] for line, m in zip(table[1:], listed["models"])), table
    assert {m["name"] for m in listed["models"]} >= {"htaradrq-A-cpu", "htaradrq-B-cpu", "htaradrq-C-cpu"}
    assert all(m["path"].startswith(str(site)) for m in listed["models"]), listed
    b = next(m for m in listed["models"] if m["name"] == "htaradrq-B-cpu")
    assert b["env"] == "B" and b["success_rate"] == json.loads((MODELS / "htaradrq-B-cpu" / "EVAL.json").read_text())[
        "success_rate"]
    # a real-time flight: whether it arrives depends on the machine's load beside the test (it arrives on an
    # idle one); what this test asks is that the installed model flies it, to an outcome, and lands
    fly = navctl("deploy", "fly", "--env", "A", "--seed", "0", "--json")
    assert fly.returncode in (0, 1), fly.stdout[-2000:] + fly.stderr[-2000:]
    report = json.loads(fly.stdout)
    assert report["checkpoint"].startswith(str(site)) and report["checkpoint"].endswith("htaradrq-A-cpu")
    assert report["outcome"] in ("arrival", "crash", "timeout") and report["landed"], report
    assert fly.returncode == (report["outcome"] != "arrival") and report["exit_codes"]["pilot"] == 0


def test_a_scene_flies_its_best_shipped_model_and_one_without_flies_scene_as(tmp_path, monkeypatch):
    """`deploy fly` without --checkpoint takes the scene's best-tested model,
    whatever its variant; a scene with none, scene A's best."""
    from navctl.deploy.models import ENV_VAR, for_scene

    for name, env, success in (("htaradrq-B-cpu", "B", 0.82), ("htaradrq-fast-x-B-cpu", "B", 0.99),
                               ("drq-B-cpu", "B", 0.85), ("htaradrq-A-cpu", "A", 0.98), ("broken-A-cpu", "A", None)):
        (tmp_path / name / "checkpoints").mkdir(parents=True)
        (tmp_path / name / "checkpoints" / "latest").write_text("step_000000001")
        (tmp_path / name / "EVAL.json").write_text("{" if success is None else
                                                   json.dumps({"algo": name.split("-")[0], "env": env,
                                                               "success_rate": success}))
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    assert for_scene("B") == tmp_path / "htaradrq-fast-x-B-cpu"
    assert for_scene("open") == tmp_path / "htaradrq-A-cpu"   # the broken record is passed over
    records = {m: json.loads((MODELS / m / "EVAL.json").read_text()) for m in SHIPPED}
    best_c = max((m for m in SHIPPED if records[m]["env"] == "C"), key=lambda m: records[m]["success_rate"])
    assert for_scene("C") == MODELS / best_c                  # the package's own, where the folder has none
