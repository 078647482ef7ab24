"""The environment against hand computations, on real pybullet scenes."""

from __future__ import annotations

import hashlib
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from conftest import custom_scene
from gymnasium.utils.env_checker import check_env

from navctl.common.sim.env import UAVNavEnv
from navctl.common.sim.scenes import SCENES, Box, Cylinder, build_scene, scene_list, sensor_of, wall
from navctl.common.sim.world import Camera, World, path_distances, zbuffer_to_depth

IDS = ["navctl/ObstacleCourse-v0", "navctl/Corridor-v0", "navctl/PowerPlant-v0"]
SUBSTEP = 0.125  # m between collision samples at the default speed, dt and substeps


def fly(env: UAVNavEnv, action: float, max_steps: int = 200):
    """Step with a constant action until the episode ends; return the last step."""
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(np.array([action], np.float32))
        if terminated or truncated:
            return obs, reward, terminated, truncated, info
    raise AssertionError("episode did not end")


def first_sample_past(distance: float) -> int:
    """Env step (1-based) whose collision samples first pass `distance` metres
    of straight flight from the start."""
    k = math.floor(distance / SUBSTEP) + 1
    return math.ceil(k / 4)


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_is_clean(env_id):
    env = gym.make(env_id, height=36, width=64, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


def test_registered_ids_build_their_scene():
    for spec in SCENES.values():
        env = gym.make(spec.env_id, height=36, width=64)
        assert env.unwrapped.scene.key == spec.key
        obs, _ = env.reset(seed=0)
        assert obs["depth"].shape == (1, 36, 64) and obs["depth"].dtype == np.float32
        env.close()


def test_default_resolution_is_the_papers(make_env):
    env = make_env("A", height=144, width=256)
    obs, _ = env.reset(seed=0)
    assert obs["depth"].shape == (1, 144, 256)
    assert env.observation_space["depth"].shape == (1, 144, 256)


def test_same_seed_same_episode(make_env):
    a, b = make_env("C"), make_env("C")
    actions = np.random.default_rng(3).uniform(-1, 1, (40, 1)).astype(np.float32)
    runs = []
    for env in (a, b):
        obs, info = env.reset(seed=11)
        trace = [(obs["depth"].copy(), obs["state"].copy(), info["position"])]
        for act in actions:
            obs, r, te, tr, info = env.step(act)
            trace.append((obs["depth"].copy(), obs["state"].copy(), info["position"], r))
            if te or tr:
                break
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for x, y in zip(*runs):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    a.reset(seed=12)
    assert a.start != b.start  # another seed, another start


def test_layout_seeds_are_reproducible_and_vary():
    for key in ("A", "B", "C"):
        assert build_scene(key, 0) == build_scene(key, 0)
        assert build_scene(key, 0).obstacles != build_scene(key, 1).obstacles


def test_an_env_of_many_layouts_flies_each_seed_as_that_layouts_env_would(make_env):
    """`layouts=3` flies episode seed s on layout s % 3 (of a harder level
    too), and the episode is the one an env of that layout alone flies from
    the same seed, also when it comes back to a layout it flew before."""
    many = make_env("B-hard", layouts=3, layout_seed=4)
    alone = {k: make_env("B-hard", layout_seed=4 + k) for k in range(3)}
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 1)).astype(np.float32)
    for seed in (6, 7, 8, 3):   # layouts 4, 5, 6, then 4 again
        traces = []
        for env in (many, alone[seed % 3]):
            obs, info = env.reset(seed=seed)
            trace = [obs["depth"].copy(), obs["state"].copy(), info["position"], info["layout_seed"]]
            for a in actions:
                obs, r, te, tr, info = env.step(a)
                trace += [obs["depth"].copy(), r, info["position"]]
                if te or tr:
                    break
            traces.append(trace)
        assert traces[0][3] == 4 + seed % 3 and many.scene == alone[seed % 3].scene
        assert len(traces[0]) == len(traces[1])
        for u, v in zip(*traces):
            np.testing.assert_array_equal(u, v)
    assert many.scene.key == "B-hard" and many.max_steps == alone[0].max_steps


@pytest.mark.parametrize("bad", [0, -1, 1025, 2.0, True])
def test_a_layout_count_no_one_would_mean_is_refused(bad):
    with pytest.raises(ValueError, match="layouts must be an integer in \\[1, 1024\\]"):
        UAVNavEnv("A", height=36, width=64, layouts=bad)


@pytest.mark.parametrize("thickness", [0.2, 0.01])
def test_flying_into_a_wall_crashes_at_the_right_step(make_env, thickness):
    face = 4.94  # m ahead of the start; the sphere (r 0.25) touches it past 4.69 m
    x = face + thickness / 2
    env = make_env(custom_scene(wall(x, -3, x, 3, 3.0, thickness)))
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (-15, 0)})
    _, reward, terminated, truncated, info = fly(env, 0.0)
    assert info["outcome"] == "crash" and reward == -1.0 and terminated and not truncated
    assert info["step"] == first_sample_past(face - env.cfg.uav_radius) == 10
    assert info["position"][0] < face  # stopped at the wall, not behind it


@pytest.mark.parametrize("offset,crashes", [(0.0, True), (0.2, True), (0.35, False)])
def test_thin_pole_is_never_skipped(make_env, offset, crashes):
    """A 2 cm pole on the path, or within the UAV's radius of it, is hit;
    one just outside is passed."""
    pole = Cylinder((3.0, offset, 1.5), 0.02, 3.0)
    env = make_env(custom_scene(pole), max_steps=12)
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (-15, 0)})
    *_, info = fly(env, 0.0)
    assert (info["outcome"] == "crash") == crashes
    if crashes:
        assert info["step"] == first_sample_past(3.0 - math.sqrt((0.25 + 0.02) ** 2 - offset ** 2))


@pytest.mark.parametrize("offset,bearing", [(0.0, 0.0), (0.26, 90.0), (-0.26, -90.0)])
def test_a_crash_says_where_the_touched_obstacle_was(make_env, offset, bearing):
    """A pole on the path is touched ahead; one 0.26 m to the side (inside
    the UAV's 0.25 m radius plus its own 2 cm) is touched abeam, beside the
    camera's 90-degree view: left is +, right is -."""
    env = make_env(custom_scene(Cylinder((2.0, offset, 1.5), 0.02, 3.0)), max_steps=12)
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (-15, 0)})
    *_, info = fly(env, 0.0)
    assert info["outcome"] == "crash"
    assert math.degrees(info["obstacle_bearing"]) == pytest.approx(bearing, abs=15)
    assert env.world.obstacle_bearing(-5.0, 0.0, 0.0) is None  # nothing within a metre


def _turning_path(t: np.ndarray, rate: float, tau: float, speed: float) -> np.ndarray:
    """Positions at times t of a vehicle starting at the origin heading +x
    whose yaw rate steps to `rate` through a first-order lag (fine Euler)."""
    h = 1e-4
    ts = np.arange(0, t.max() + h, h)
    yaw = rate * (ts - tau * (1 - np.exp(-ts / tau)))
    x = np.concatenate([[0], np.cumsum(speed * h * np.cos(yaw[:-1]))])
    y = np.concatenate([[0], np.cumsum(speed * h * np.sin(yaw[:-1]))])
    return np.stack([np.interp(t, ts, x), np.interp(t, ts, y)], axis=1)


def test_crash_while_turning_at_full_rate(make_env):
    rate, tau, dt = math.radians(60), 0.2, 0.5
    pole_xy = _turning_path(np.array([2.2]), rate, tau, 1.0)[0]  # on the circle flown
    env = make_env(custom_scene(Cylinder((*pole_xy, 1.5), 0.03, 3.0)))
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (-15, 0)})
    _, reward, terminated, _, info = fly(env, 1.0)
    samples = _turning_path(np.arange(1, 40) * dt / 4, rate, tau, 1.0)
    gap = np.hypot(*(samples - pole_xy).T) - (0.25 + 0.03)
    k = int(np.argmax(gap < 0)) + 1
    assert abs(gap[k - 1]) > 0.005 and abs(gap[k - 2]) > 0.005  # the expectation is unambiguous
    assert info["outcome"] == "crash" and reward == -1.0 and terminated
    assert info["step"] == math.ceil(k / 4)


def test_turn_rate_and_lag(make_env):
    env = make_env(custom_scene())
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (15, 15)})
    env.step(np.array([1.0], np.float32))
    tau, dt, rate = 0.2, 0.5, math.radians(60)
    assert env.yaw == pytest.approx(rate * (dt - tau * (1 - math.exp(-dt / tau))), rel=1e-9)
    for _ in range(6):
        env.step(np.array([1.0], np.float32))
    assert env.omega == pytest.approx(rate, rel=1e-6)  # the lag has settled
    assert env.y > 0  # positive action turns left (counter-clockwise)


def test_arrival_gives_plus_one(make_env):
    env = make_env(custom_scene())
    env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (5.06, 0)})
    _, r, te, tr, info = env.step(np.array([0.0], np.float32))
    assert r == pytest.approx(0.5) and info["outcome"] == "running"  # d_pre - d_cur
    _, r, te, tr, info = fly(env, 0.0)
    assert info["outcome"] == "arrival" and r == 1.0 and te and not tr
    assert info["step"] == 9  # first sample within 1 m of the goal: x = 4.125 m
    assert info["distance"] <= env.cfg.arrival_radius


def test_timeout_gives_minus_one_and_truncation(make_env):
    env = make_env(custom_scene(), max_steps=5)
    env.reset(seed=0, options={"start": (0, 0), "yaw": math.pi / 2, "goal": (15, 0)})
    _, r, te, tr, info = fly(env, 0.0)
    assert info["outcome"] == "timeout" and r == -1.0 and tr and not te and info["step"] == 5
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0], np.float32))


@pytest.mark.parametrize("distance", [1.5, 4.0, 8.0])
def test_depth_of_a_wall_is_metric(distance):
    scene = custom_scene(wall(distance + 0.1, -10, distance + 0.1, 10, 3.0, 0.2))
    world = World(scene, Camera(144, 256), altitude=1.5, uav_radius=0.25)
    d = world.depth(0.0, 0.0, 0.0)
    centre = d[62:82, 118:138]  # around the optical axis, above the ground line
    assert np.all(np.abs(centre - distance) <= 0.02 * distance)
    world.close()


@pytest.mark.parametrize("key", ["A", "B", "C"])
def test_culling_never_changes_the_image(make_env, key):
    """Hiding bodies outside the view is an optimisation only: the frame is
    identical to one rendered with every body shown."""
    env = make_env(key, height=72, width=128)
    rng = np.random.default_rng(0)
    hidden = 0
    for seed in range(12):
        env.reset(seed=seed)
        for _ in range(int(rng.integers(0, 8))):
            if any(env.step(rng.uniform(-1, 1, 1).astype(np.float32))[2:4]):
                break
        culled = env.world.depth(env.x, env.y, env.yaw)
        hidden += int((~env.world._shown).sum())
        np.testing.assert_array_equal(culled, env.world.depth(env.x, env.y, env.yaw, cull=False))
    assert hidden > 0  # culling did hide something


def test_analytic_ground_matches_a_rendered_ground_plane():
    ground = Box((0, 0, -0.05), (30, 30, 0.05))
    world = World(custom_scene(ground), Camera(72, 128), altitude=1.5, uav_radius=0.25)
    cam = world.camera
    rendered = zbuffer_to_depth(world.render_zbuffer(0.0, 0.0, 0.3), cam.near, cam.far)
    rows = world.ground_depth[:, 0] < 0.9 * cam.far
    assert rows.sum() > 20
    np.testing.assert_allclose(rendered[rows], world.ground_depth[rows], rtol=0.02)
    world.close()


def test_signs_of_yaw_and_beta(make_env):
    env = make_env(custom_scene())
    obs, _ = env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (0, 10)})
    assert obs["state"][1] == pytest.approx(0.0)
    assert obs["state"][2] == pytest.approx(0.5)  # goal on the left: beta = +90 deg
    obs, _ = env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (0, -10)})
    assert obs["state"][2] == pytest.approx(-0.5)
    obs, _ = env.reset(seed=0, options={"start": (0, 0), "yaw": math.pi / 2, "goal": (10, 0)})
    assert obs["state"][1] == pytest.approx(0.5) and obs["state"][2] == pytest.approx(-0.5)
    assert obs["state"][0] == pytest.approx(10 / math.hypot(40, 40), rel=1e-6)
    # a positive action brings a goal on the left towards dead ahead
    obs, _ = env.reset(seed=0, options={"start": (0, 0), "yaw": 0.0, "goal": (2, 10)})
    before = obs["state"][2]
    obs, *_ = env.step(np.array([1.0], np.float32))
    assert 0 < obs["state"][2] < before


@pytest.mark.parametrize("key", ["A", "B", "C"])
def test_sampled_starts_and_goals_are_in_free_space(make_env, key):
    env = make_env(key)
    hx, hy = env.scene.half
    for seed in range(30):
        env.reset(seed=seed)
        for x, y in (env.start, env.goal):
            assert abs(x) < hx and abs(y) < hy
            assert not env.world.collides(x, y, 0.6)  # clear by more than the UAV's radius
        assert math.dist(env.start, env.goal) >= env.cfg.min_separation
        assert env.world.ray_free(*env.start, env.yaw, env.cfg.start_view)
        assert env.turn_free(*env.start, env.yaw, 1) or env.turn_free(*env.start, env.yaw, -1)


def test_ray_and_probe_queries_see_obstacles(make_env):
    env = make_env(custom_scene(wall(2.0, -3, 2.0, 3, 3.0, 0.2)))
    assert not env.world.ray_free(0, 0, 0.0, 3.0)
    assert env.world.ray_free(0, 0, math.pi, 3.0)
    assert env.world.collides(1.8, 0.0) and not env.world.collides(1.0, 0.0)
    assert env.world.collides(0.0, 0.0, 2.0)  # a probe of 2 m radius reaches the wall


def test_render_shows_obstacles_path_start_and_goal(make_env):
    env = make_env("A", render_mode="rgb_array")
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.array([0.2], np.float32))
    img = env.render()
    assert img.shape == (512, 512, 3) and img.dtype == np.uint8
    colours = {tuple(c) for c in img.reshape(-1, 3)[::7]}
    assert (30, 160, 60) in colours and (200, 30, 30) in colours and (40, 90, 220) in colours
    assert len(colours) > 20  # obstacles are shaded, not one flat colour
    assert make_env("A").render() is None  # no render_mode: nothing drawn


@pytest.mark.parametrize("bad,match", [
    (np.array([np.nan], np.float32), "finite"),
    (np.array([np.inf], np.float32), "finite"),
    (np.array([0.1, 0.2], np.float32), "shape"),
    (np.zeros((1, 1), np.float32), "shape"),
])
def test_bad_actions_raise_clear_errors(make_env, bad, match):
    env = make_env("open")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    env.step(np.array([0.0], np.float32))  # the episode is intact


def test_out_of_range_actions_are_clipped(make_env):
    a, b = make_env("open"), make_env("open")
    for env, act in ((a, 5.0), (b, 1.0)):
        env.reset(seed=4)
        for _ in range(4):
            env.step(np.array([act], np.float32))
    assert (a.x, a.y, a.yaw) == (b.x, b.y, b.yaw)


def test_bad_scene_and_options_raise(make_env):
    with pytest.raises(ValueError, match="unknown scene 'Z'.*A \\(ObstacleCourse\\)"):
        UAVNavEnv("Z")
    with pytest.raises(TypeError, match="unknown env option"):
        UAVNavEnv("A", heigth=36)
    with pytest.raises(ValueError, match="max_range"):
        UAVNavEnv("A", max_range=50.0)
    env = make_env(custom_scene(Box((5, 5, 1.5), (1, 1, 1.5))))
    with pytest.raises(ValueError, match="inside an obstacle"):
        env.reset(options={"start": (5, 5)})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"goal": (float("nan"), 0)})
    with pytest.raises(RuntimeError, match="reset"):
        make_env("open").step(np.array([0.0], np.float32))


def test_the_goal_distance_enters_the_state_as_chosen(make_env):
    """The paper's d / scale by default; sqrt(d / scale) with
    distance_input="sqrt", on the same episode, and nothing else changed."""
    linear, rooted = make_env("C", height=36, width=64), make_env("C", height=36, width=64, distance_input="sqrt")
    (a, info), (b, _) = linear.reset(seed=5), rooted.reset(seed=5)
    for _ in range(6):
        assert b["state"][0] == pytest.approx(math.sqrt(a["state"][0]), abs=1e-6)
        assert a["state"][0] == pytest.approx(min(1.0, info["distance"] / linear.scene.diagonal), abs=1e-6)
        assert np.array_equal(a["state"][1:], b["state"][1:]) and np.array_equal(a["depth"], b["depth"])
        (a, _, _, _, info), (b, *_) = (e.step(np.array([0.3], np.float32)) for e in (linear, rooted))
    with pytest.raises(ValueError, match="distance_input must be one of linear, sqrt, got 'log'"):
        make_env("C", distance_input="log")


def test_sensor_realism_options(make_env):
    scene = custom_scene(wall(6.1, -10, 6.1, 10, 3.0, 0.2))
    opts = {"start": (0, 0), "yaw": 0.0, "goal": (-10, 0)}
    clean = make_env(scene).reset(seed=0, options=opts)[0]["depth"]
    assert np.allclose(clean[0, 16:20, 28:36], 0.6, atol=0.012)  # 6 m of 10
    ranged = make_env(scene, max_range=5.0).reset(seed=0, options=opts)[0]["depth"]
    assert np.all(ranged[0, 16:20, 28:36] == 1.0)  # beyond range reads as max
    dropped = make_env(scene, depth_dropout=0.3).reset(seed=0, options=opts)[0]["depth"]
    assert 0.2 < np.mean(dropped == 0.0) < 0.4
    noisy_a = make_env(scene, depth_noise=0.05).reset(seed=0, options=opts)[0]["depth"]
    noisy_b = make_env(scene, depth_noise=0.05).reset(seed=0, options=opts)[0]["depth"]
    assert not np.array_equal(noisy_a, clean) and np.array_equal(noisy_a, noisy_b)
    assert 0.0 <= noisy_a.min() and noisy_a.max() <= 1.0


# sha256 of (obstacles, size, max_steps) of today's layouts 0, 1 and 7: the published results refer to them
TODAYS_LAYOUTS = {"A": ("be6bd70d74e55785", "2e0da51ba9f46c32", "0f630ee3c906d3cd"),
                  "B": ("1e7e57ef727e853f", "88d7db933b72a77e", "2dc0955663aee649"),
                  "C": ("ac1b6bb4a31f1d70", "d04a809a89a200ca", "8865d59a4c05bf36")}


def _fingerprint(scene) -> str:
    return hashlib.sha256(repr((scene.obstacles, scene.size, scene.max_steps)).encode()).hexdigest()[:16]


def test_todays_levels_are_the_layouts_the_results_were_made_on():
    for key, prints in TODAYS_LAYOUTS.items():
        assert tuple(_fingerprint(build_scene(key, s)) for s in (0, 1, 7)) == prints, key
        assert sensor_of(key) == {}


def test_a_harder_level_is_denser_thinner_and_flown_with_a_real_sensor(make_env):
    for key in "ABC":
        for seed in range(4):
            easy, hard = build_scene(key, seed), build_scene(f"{key}-hard", seed)
            assert hard.key == f"{key}-hard" and hard.size == easy.size
            assert len(hard.obstacles) > len(easy.obstacles)

    def thinnest(scene, kind) -> float:
        return min(min(o.half[:2]) if kind is Box else o.radius for o in scene.obstacles if isinstance(o, kind))
    assert thinnest(build_scene("A-hard"), Cylinder) < 0.5 * thinnest(build_scene("A"), Cylinder)
    assert thinnest(build_scene("B-hard"), Box) == pytest.approx(0.5 * thinnest(build_scene("B"), Box))
    env = make_env("B-hard", height=36, width=64)
    assert (env.cfg.max_range, env.cfg.depth_noise, env.cfg.depth_dropout) == (6.0, 0.02, 0.03)
    depth = env.reset(seed=0)[0]["depth"]
    assert 0.005 < float((depth == 0).mean()) < 0.08          # pixels without a return
    assert float(depth.max()) == 1.0                          # 6 m and beyond read 1.0
    assert make_env("B-hard", depth_noise=0.0).cfg.depth_noise == 0.0   # keywords still win
    assert make_env("B").cfg.max_range is None


def test_scenes_of_different_depth_ranges_cannot_train_one_policy():
    from navctl.common.sim.observation import Normalisation

    assert Normalisation.of("A-hard,B-hard", 36, 64, 4).max_range == 6.0
    assert Normalisation.of("A,B", 36, 64, 4).max_range == 10.0
    with pytest.raises(ValueError, match="different ranges: A 10 m, A-hard 6 m"):
        scene_list("A,A-hard")


def test_free_path_lengths_go_round_walls_and_stay_near_the_straight_line():
    """`path_distances`: within 3 % of the straight line in the open (the
    knight's moves), the way round a wall where one stands between, inf
    where no free path leads, and a goal that is not free is refused."""
    free = np.ones((41, 41), bool)
    d = path_distances(free, (20, 20), 0.25)
    jj, ii = np.mgrid[0:41, 0:41]
    straight = 0.25 * np.hypot(jj - 20, ii - 20)
    assert d[20, 20] == 0 and np.all(d >= straight - 1e-9) and np.all(d <= 1.03 * straight + 1e-9)
    free[10, :35] = False        # a wall across the grid, open at the right
    free[30:, 30] = False        # and a pocket sealed off below it
    free[30, 30:] = False
    d = path_distances(free, (0, 0), 0.25)
    assert d[20, 0] > 0.25 * 2 * math.hypot(35, 10)   # round the wall's end at column 35, there and back
    assert np.isinf(d[35, 35]) and np.isinf(d[10, 0])
    with pytest.raises(ValueError, match="not free"):
        path_distances(free, (10, 0), 0.25)


def test_progress_along_the_free_path_rewards_the_way_round_a_wall(make_env):
    """`progress="path"`: Eq. 7's d_pre - d_cur measured along the shortest
    free path. With a wall between start and goal, flying along the wall
    towards its end earns progress where the straight line's distance grows;
    in the open the two agree; a step never earns more than it flew."""
    scene = custom_scene(wall(5, -6, 5, 6, 3.0, 0.2))
    straight, path = make_env(scene), make_env(scene, progress="path")
    totals = []
    for env in (straight, path):
        env.reset(seed=0, options={"start": (0, 0), "yaw": math.pi / 2, "goal": (10, 0)})
        rewards = [env.step(np.array([0.0], np.float32))[1] for _ in range(6)]   # along the wall, to +y
        assert all(abs(r) <= env.cfg.speed * env.cfg.dt + 1e-9 for r in rewards)
        totals.append(sum(rewards))
    assert totals[0] == pytest.approx(10 - math.hypot(10, 3), abs=0.01)   # the straight line: farther away
    assert totals[1] > 1.5                                                 # the path: 3 m nearer its end
    for env in (straight, path):   # in the open, nothing between
        env.reset(seed=0, options={"start": (-15, -15), "yaw": 0.3, "goal": (-5, -12)})
    for _ in range(5):
        (_, a, *_), (_, b, *_) = (env.step(np.array([0.1], np.float32)) for env in (straight, path))
        assert b == pytest.approx(a, abs=0.06)
    with pytest.raises(ValueError, match="progress must be one of straight, path, got 'maze'"):
        make_env(scene, progress="maze")
