"""Baselines on the real scenes: obstacles matter, and every goal is reachable."""

from __future__ import annotations

import numpy as np
import pytest

from navctl.common.evaluation import run_episodes, summary
from navctl.common.sim.baselines import GreedyPolicy, make_baseline


@pytest.mark.parametrize("key", ["A", "B", "C", "A-hard", "B-hard", "C-hard"])
def test_greedy_fails_often_and_planner_reaches_the_goal(make_env, key):
    """Straight at the goal crashes in many episodes of every scene; a planner
    that knows the map flies the same starts and goals with the real turn rate,
    so they are reachable."""
    env = make_env(key)
    greedy = run_episodes(env, make_baseline("greedy", env), 20, seed=100)
    assert greedy.collision_rate >= 0.3
    planner = run_episodes(env, make_baseline("planner", env), 20, seed=100)
    assert planner.success_rate >= 0.9


def test_greedy_succeeds_without_obstacles(make_env):
    env = make_env("open")
    result = run_episodes(env, GreedyPolicy(env), 10, seed=0)
    assert result.success_rate >= 0.9


def test_run_episodes_counts_outcomes_and_keeps_each_flight(make_env):
    env = make_env("A")
    flights = []
    result = run_episodes(env, make_baseline("random", env, seed=1), 8, seed=0, flights=flights)
    assert [f.outcome for f in flights] == result.outcomes
    for f in flights:   # the path from the start, a step's first point each, no master here
        assert f.starts[0] == 0 and f.starts == sorted(set(f.starts)) and f.starts[-1] < len(f.path) - 1
        assert f.sub_policies == [None] * len(f.starts) and f.path.shape[1] == 2
    assert np.array_equal(flights[-1].path, np.array(env.path))
    assert result.episodes == len(result.outcomes) == 8
    rates = result.success_rate + result.collision_rate + result.timeout_rate
    assert rates == pytest.approx(1.0)
    crashed = result.outcomes.count("crash")
    assert result.collision_rate == crashed / 8
    assert (result.mean_collision_steps is None) == (crashed == 0)
    assert len(result.crash_bearings_deg) == crashed    # where each crash touched, from the heading
    assert result.crashes_out_of_view == sum(abs(b) > env.cfg.hfov_deg / 2 for b in result.crash_bearings_deg)
    assert np.isfinite(result.mean_return)


class Circling:
    """Full yaw rate for ever: a circle of about a metre round the start."""

    def reset(self) -> None: ...

    def act(self, obs):
        return np.array([1.0], dtype=np.float32)


def test_each_timeout_records_how_far_from_the_goal_it_ended(make_env):
    """A circle that never reaches the goal times out every episode, and each
    timeout says how far from the goal the time limit caught it (at least the
    start's distance less the circle's width); arrivals record none."""
    env = make_env("open")
    flights = []
    circling = run_episodes(env, Circling(), 3, seed=0, flights=flights)
    assert circling.outcomes == ["timeout"] * 3 and len(circling.timeout_goal_distances) == 3
    assert circling.timeout_goal_distances[-1] == pytest.approx(
        float(np.hypot(*(np.array(env.goal) - flights[-1].path[-1]))), abs=0.01)
    assert min(circling.timeout_goal_distances) > env.cfg.min_separation - 3.0
    assert "timeouts end" in summary({**circling.to_dict(), "env": "open", "algo": "circling"})[0]
    greedy = run_episodes(env, GreedyPolicy(env), 3, seed=0)
    assert greedy.outcomes == ["arrival"] * 3 and greedy.timeout_goal_distances == []


def test_unknown_baseline_is_refused(make_env):
    with pytest.raises(ValueError, match="greedy, random, planner"):
        make_baseline("oracle", make_env("open"))


def test_success_intervals_are_wilsons_and_stay_within_zero_and_one():
    """Published values of the 95 % Wilson interval; at 0 and n the interval
    still has width (the normal approximation would claim none)."""
    from navctl.common.evaluation import wilson_interval

    lo, hi = wilson_interval(82, 100)
    assert (round(lo, 3), round(hi, 3)) == (0.733, 0.883)
    lo, hi = wilson_interval(0, 40)
    assert lo == 0.0 and round(hi, 3) == 0.088
    lo, hi = wilson_interval(40, 40)
    assert round(lo, 3) == 0.912 and hi == 1.0
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_difference_intervals_match_newcombes_published_examples():
    """Newcombe (1998), "Interval estimation for the difference between
    independent proportions", method 10 on his examples (a), (b), (d); Student's
    t against the tables; Welch's interval of a difference of means by hand."""
    from navctl.common.evaluation import difference_interval, mean_difference_interval, t_quantile

    for (s1, n1, s2, n2), published in (((56, 70, 48, 80), (0.0524, 0.3339)), ((9, 10, 3, 10), (0.1705, 0.8090)),
                                        ((5, 56, 0, 29), (-0.0381, 0.1926))):
        lo, hi = difference_interval(s1, n1, s2, n2)
        assert (round(lo, 4), round(hi, 4)) == published
    for df, table in ((3, 3.182), (5, 2.571), (10, 2.228), (30, 2.042), (120, 1.980)):
        assert abs(t_quantile(df) - table) < (0.004 if df == 3 else 0.001)
    with pytest.raises(ValueError):
        t_quantile(0.5)
    # means 12 and 10, variances 2 and 0.5 over 5 values each: se^2 = 0.4 + 0.1, df = 0.25 / (0.16/4 + 0.01/4)
    lo, hi = mean_difference_interval([10, 12, 12, 12, 14], [9, 10, 10, 10, 11])
    assert abs((lo + hi) / 2 - 2.0) < 1e-9 and abs((hi - lo) / 2 - t_quantile(0.25 / 0.0425) * 0.5 ** 0.5) < 1e-9
    assert mean_difference_interval([5], [3, 4]) is None and mean_difference_interval([2, 2], [2, 2]) is None
