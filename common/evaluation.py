"""Evaluation: the episode loop every evaluation uses (`navctl eval`, the
baselines, the evaluation actors, the serial loop, the experiment's tests)
and its result, the outcome rates of Fig. 6 and Table II."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.env import OUTCOMES, UAVNavEnv


LAST_STEPS = 5   # the steps before a crash whose sub-policies are counted apart


class Policy(Protocol):
    """What the episode loop drives: `reset` at each episode start (policies
    with a frame window clear it), `act` once per step. A hierarchical one
    also says how many sub-policies it has (`sub_policies`) and which one
    chose the last action (`sub_policy`), so the result shows how the master
    shares the flying."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass
class EvalResult:
    """Outcome rates of a set of episodes (paper Fig. 6 and Table II)."""

    episodes: int
    success_rate: float
    collision_rate: float
    timeout_rate: float
    mean_collision_steps: float | None  # average flight steps of episodes that crashed
    mean_return: float
    mean_steps: float
    outcomes: list[str] = field(repr=False)
    crash_steps: list[int] = field(default_factory=list, repr=False)  # flight steps of each crash, in order
    # per crash, degrees from the heading to the obstacle touched (+ = left), and how many of
    # those lay outside the camera's horizontal view: a crash the policy could not see coming
    crash_bearings_deg: list[float] = field(default_factory=list, repr=False)
    crashes_out_of_view: int = 0
    # per timeout, metres from the goal at the time limit: a policy that orbits the goal just
    # outside the arrival radius (Eq. 7 has paid it the whole approach) reads as values a little over it
    timeout_goal_distances: list[float] = field(default_factory=list, repr=False)
    # a hierarchical policy's share of the steps flown by each sub-policy, over all
    # episodes and over the last LAST_STEPS steps of the crashed ones (None without one)
    sub_policy_share: list[float] | None = None
    sub_policy_share_before_crash: list[float] | None = None
    # how often per episode the master hands the flying to another sub-policy (None without one)
    sub_policy_switches: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


EVAL_SEED = 10_000_000  # evaluation episodes never share seeds with training episodes


@dataclass
class Flight:
    """One episode's path (the env's positions, every physics substep) and
    which sub-policy flew each step: step i starts at `path[starts[i]]`."""

    path: np.ndarray                 # (n, 2) x, y in m
    starts: list[int]
    sub_policies: list[int | None]
    outcome: str


def run_episodes(env: UAVNavEnv, policy: Policy, episodes: int, seed: int = 0,
                 flights: list[Flight] | None = None) -> EvalResult:
    """Run `episodes` episodes; episode k is reset with seed `seed + k`, so two
    policies evaluated with the same seed meet the same starts and goals.
    Each episode's `Flight` is appended to `flights` where given."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    outcomes, returns, steps, bearings, timeout_distances = [], [], [], [], []
    flown: dict[int, int] = {}
    before_crash: dict[int, int] = {}
    switches = 0
    n_sub = getattr(policy, "sub_policies", 0)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        policy.reset()
        total, done, info, subs, starts, flown_by = 0.0, False, {}, [], [], []
        while not done:
            starts.append(len(env.path) - 1)
            obs, reward, terminated, truncated, info = env.step(policy.act(obs))
            flown_by.append(sub := getattr(policy, "sub_policy", None))
            if sub is not None:
                subs.append(sub)
            total += reward
            done = terminated or truncated
        for sub in subs:
            flown[sub] = flown.get(sub, 0) + 1
        switches += sum(a != b for a, b in zip(subs, subs[1:]))
        if info["outcome"] == "crash":
            for sub in subs[-LAST_STEPS:]:
                before_crash[sub] = before_crash.get(sub, 0) + 1
        outcomes.append(info["outcome"])
        if flights is not None:
            flights.append(Flight(np.array(env.path), starts, flown_by, info["outcome"]))
        if info["outcome"] == "timeout":
            timeout_distances.append(round(info["distance"], 2))
        if info.get("obstacle_bearing") is not None:
            bearings.append(round(math.degrees(info["obstacle_bearing"]), 1))
        returns.append(total)
        steps.append(info["step"])
    crash_steps = [s for o, s in zip(outcomes, steps) if o == "crash"]
    rate = {o: outcomes.count(o) / episodes for o in OUTCOMES}
    return EvalResult(episodes=episodes, success_rate=rate["arrival"], collision_rate=rate["crash"],
                      timeout_rate=rate["timeout"],
                      mean_collision_steps=float(np.mean(crash_steps)) if crash_steps else None,
                      mean_return=float(np.mean(returns)), mean_steps=float(np.mean(steps)),
                      outcomes=outcomes, crash_steps=crash_steps, crash_bearings_deg=bearings,
                      crashes_out_of_view=sum(abs(b) > env.cfg.hfov_deg / 2 for b in bearings),
                      timeout_goal_distances=timeout_distances,
                      sub_policy_share=_shares(flown, n_sub), sub_policy_share_before_crash=_shares(before_crash, n_sub),
                      sub_policy_switches=switches / episodes if flown else None)


def _shares(counts: dict[int, int], n: int) -> list[float] | None:
    if not counts:
        return None
    total = sum(counts.values())
    return [round(counts.get(k, 0) / total, 3) for k in range(max(n, max(counts) + 1))]


DETOUR_BINS = ((1.0, 1.1), (1.1, 1.3), (1.3, 1.6), (1.6, math.inf))


def success_by_detour(env: UAVNavEnv, outcomes: list[str], seed: int = 0) -> list[dict[str, Any]]:
    """Success split by how far each episode's shortest free path (the
    planner's) detours from the straight line (path length / distance), for
    the `outcomes` of episodes seeded `seed`, `seed + 1`, ...: does a policy
    fail where the way to the goal bends?"""
    from navctl.common.sim.baselines import PlannerPolicy

    planner, detours = PlannerPolicy(env), []
    for k in range(len(outcomes)):
        env.reset(seed=seed + k)
        path = planner.plan((env.x, env.y), env.goal)
        detours.append(float(np.sum(np.hypot(*np.diff(path, axis=0).T))) / math.dist((env.x, env.y), env.goal))
    rows = []
    for lo, hi in DETOUR_BINS:
        idx = [k for k, d in enumerate(detours) if lo <= d < hi]
        if idx:
            rows.append({"detour": [lo, hi if math.isfinite(hi) else None], "episodes": len(idx),
                         "success_rate": sum(outcomes[k] == "arrival" for k in idx) / len(idx)})
    return rows


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate of `successes` in `n`
    episodes (z = 1.96), which stays inside [0, 1] and is honest at 0 and n,
    where the normal approximation claims no uncertainty at all."""
    if n < 1:
        raise ValueError("an interval needs at least one episode")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def difference_interval(s1: int, n1: int, s2: int, n2: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % interval of the difference of two success rates, s1/n1 - s2/n2,
    by Newcombe's hybrid score method (his method 10, from each rate's Wilson
    interval): it keeps its coverage near 0 and 1 and with few episodes,
    where the difference of two normal approximations does not."""
    p1, p2 = s1 / n1, s2 / n2
    l1, u1 = wilson_interval(s1, n1, z)
    l2, u2 = wilson_interval(s2, n2, z)
    d = p1 - p2
    return (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
            d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def t_quantile(df: float, z: float = 1.959964) -> float:
    """Student's t quantile with `df` degrees of freedom at the normal
    quantile `z` (97.5 % by default), by the Cornish-Fisher expansion (no
    scipy here): within 0.004 of the tables at 3 degrees of freedom, 0.001
    from 5 on."""
    if df < 1:
        raise ValueError("a t quantile needs at least one degree of freedom")
    g1 = (z ** 3 + z) / 4
    g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96
    g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384
    g4 = (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160
    return z + g1 / df + g2 / df ** 2 + g3 / df ** 3 + g4 / df ** 4


def mean_difference_interval(a: list[float], b: list[float]) -> tuple[float, float] | None:
    """The 95 % Welch interval of mean(a) - mean(b) (unequal variances); None
    where either sample has fewer than two values or neither varies."""
    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = float(np.var(a, ddof=1)) / len(a), float(np.var(b, ddof=1)) / len(b)
    if va + vb == 0:
        return None
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    d, half = float(np.mean(a) - np.mean(b)), t_quantile(df) * math.sqrt(va + vb)
    return d - half, d + half


def soft_value(entropies: list[float], cfg: TrainConfig) -> dict[str, Any]:
    """The flights' mean entropy per step and, at a fixed temperature, the
    bonus alpha * H a soft target adds to every step's reward, and that over
    the 1 / (1 - gamma) steps of the discount's horizon: an episode that goes
    on (a time limit bootstraps) is worth this much beside Eq. 7's +1 for
    arriving."""
    h = float(np.mean(entropies))
    bonus = None if cfg.auto_alpha else cfg.alpha * h
    return {"entropy_per_step": round(h, 4), "alpha": None if cfg.auto_alpha else cfg.alpha,
            "bonus_per_step": None if bonus is None else round(bonus, 4),
            "bonus_over_horizon": None if bonus is None else round(bonus / (1 - cfg.gamma), 2),
            "in_critic_target": cfg.backup_entropy}


def summary(doc: dict[str, Any]) -> list[str]:
    """The lines a person reads of one evaluation result (a `navctl eval` or
    `env rollout` document)."""
    crash = doc["mean_collision_steps"]
    name = (doc.get("algo") or doc.get("policy")) + (" (sampled actions)" if doc.get("actions") == "sampled" else "")
    lo, hi = wilson_interval(round(doc["success_rate"] * doc["episodes"]), doc["episodes"])
    first, n = doc.get("layout_seed", 0), doc.get("layouts", 1)
    where = "" if (first, n) == (0, 1) else f" layout {first}" if n == 1 else f" layouts {first}-{first + n - 1}"
    lines = [f"{doc['env']}{where} {name}: {doc['episodes']} episodes  success {doc['success_rate']:.0%} "
             f"(95 % interval {lo:.0%}-{hi:.0%})  "
             f"collision {doc['collision_rate']:.0%}  timeout {doc['timeout_rate']:.0%}  "
             f"mean return {doc['mean_return']:+.2f}  mean steps {doc['mean_steps']:.1f}  "
             f"steps to crash {'-' if crash is None else f'{crash:.1f}'}"
             + (f"  crashes out of the camera's view {doc['crashes_out_of_view']}"
                if doc.get("crash_bearings_deg") else "")
             + (f"  timeouts end {float(np.median(doc['timeout_goal_distances'])):.1f} m from the goal (median)"
                if doc.get("timeout_goal_distances") else "")]
    if doc.get("sub_policy_share"):
        lines.append(f"  steps flown by sub-policy {doc['sub_policy_share']}; in the last {LAST_STEPS} steps of "
                     f"crashes {doc['sub_policy_share_before_crash'] or '-'}; "
                     f"{doc.get('sub_policy_switches') or 0:.1f} hand-overs per episode"
                     + (f" (master overruled: sub-policy {doc['sub_policy_alone']} alone)"
                        if doc.get("sub_policy_alone") is not None else ""))
    if soft := doc.get("soft_value"):
        lines.append(f"  entropy of the flying policy {soft['entropy_per_step']:.2f} per step"
                     + ("" if soft["bonus_per_step"] is None else
                        f": a soft target pays alpha * H = {soft['bonus_per_step']:.3f} a step, "
                        f"{soft['bonus_over_horizon']:.1f} over the discount's horizon, against the arrival's +1")
                     + ("" if soft["in_critic_target"] else " (this critic's target leaves it out: backup_entropy off)"))
    for row in doc.get("success_by_detour", []):
        hi = row["detour"][1]
        lines.append(f"  detour {row['detour'][0]:g}-{'' if hi is None else f'{hi:g}'}: {row['episodes']} "
                     f"episodes, success {row['success_rate']:.0%}")
    return lines
