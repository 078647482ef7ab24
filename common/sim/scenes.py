"""The three navigation scenes (paper Fig. 4: A, B, C) as seeded lists of primitives.

A scene is pure data: boxes and cylinders in a walled or fenced site. Nothing
here touches pybullet, so scenes can be listed, compared and tested cheaply;
`navctl.common.sim.world` turns one into bodies. Every generator is a function of
a layout seed alone, so a layout is reproducible and other seeds give unseen
layouts of the same kind (used to test generalisation).

Frame: x east, y north, z up (ENU), metres; the site is centred on the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, Callable, Union

import numpy as np

RGBA = tuple[float, float, float, float]

WHITE: RGBA = (0.92, 0.92, 0.90, 1.0)
CONCRETE: RGBA = (0.70, 0.70, 0.68, 1.0)
STEEL: RGBA = (0.55, 0.60, 0.66, 1.0)
RUST: RGBA = (0.72, 0.42, 0.25, 1.0)
BRICK: RGBA = (0.70, 0.33, 0.28, 1.0)
TEAL: RGBA = (0.25, 0.55, 0.60, 1.0)
OLIVE: RGBA = (0.52, 0.55, 0.30, 1.0)


@dataclass(frozen=True)
class Box:
    """An upright box: centre, half extents and a rotation about z (rad)."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0
    color: RGBA = CONCRETE


@dataclass(frozen=True)
class Cylinder:
    """A cylinder, upright or lying horizontally along direction `yaw` (pipes)."""

    center: tuple[float, float, float]
    radius: float
    length: float
    horizontal: bool = False
    yaw: float = 0.0
    color: RGBA = STEEL


Primitive = Union[Box, Cylinder]


@dataclass(frozen=True)
class Scene:
    """One layout: the site's extent (x, y), its obstacles and its episode limit."""

    key: str
    name: str
    size: tuple[float, float]
    obstacles: tuple[Primitive, ...]
    max_steps: int
    layout_seed: int = 0

    @property
    def half(self) -> tuple[float, float]:
        return self.size[0] / 2, self.size[1] / 2

    @property
    def diagonal(self) -> float:
        return math.hypot(*self.size)


@dataclass(frozen=True)
class SceneSpec:
    """A registered scene: its key, gymnasium id, description, generator and
    the sensor it is flown with (EnvConfig fields; an env's own keywords
    override them)."""

    key: str
    name: str
    env_id: str
    description: str
    build: Callable[[int], Scene] = field(repr=False)
    sensor: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------
# helpers


def wall(x0: float, y0: float, x1: float, y1: float, height: float, thickness: float,
         color: RGBA = WHITE) -> Box:
    """A wall from (x0, y0) to (x1, y1), extended by half its thickness at both
    ends so that walls meeting at a corner close it."""
    length = math.hypot(x1 - x0, y1 - y0) + thickness
    return Box(center=((x0 + x1) / 2, (y0 + y1) / 2, height / 2),
               half=(length / 2, thickness / 2, height / 2),
               yaw=math.atan2(y1 - y0, x1 - x0), color=color)


def perimeter(size: tuple[float, float], height: float, thickness: float,
              color: RGBA = WHITE) -> list[Box]:
    """Four walls closing the site, so the UAV can never leave it."""
    hx, hy = size[0] / 2, size[1] / 2
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return [wall(*corners[i], *corners[(i + 1) % 4], height, thickness, color) for i in range(4)]


def place(rng: np.random.Generator, radius: float, taken: list[tuple[float, float, float]],
          half: tuple[float, float], gap: float, tries: int = 200) -> tuple[float, float] | None:
    """Rejection-sample a centre whose bounding circle keeps `gap` metres from
    every circle in `taken` and from the site's edge; None when none is found.

    `gap` is the width of the narrowest passage the layout may create; it is
    chosen wider than the UAV's turning circle so every gap is flyable.
    """
    for _ in range(tries):
        x = rng.uniform(-half[0] + radius + gap, half[0] - radius - gap)
        y = rng.uniform(-half[1] + radius + gap, half[1] - radius - gap)
        if all(math.hypot(x - tx, y - ty) >= radius + tr + gap for tx, ty, tr in taken):
            taken.append((x, y, radius))
            return x, y
    return None


# ---------------------------------------------------------------------------
# A: obstacle course


@dataclass(frozen=True)
class CourseLevel:
    """How many of A's obstacles of each kind, how thin, how close together."""

    walls: int = 4
    boxes: int = 9
    low_boxes: int = 2
    cylinders: int = 6
    poles: int = 4
    wall_thickness: tuple[float, float] = (0.15, 0.3)
    pole_radius: tuple[float, float] = (0.05, 0.12)
    gap: float = 2.2                  # m, the narrowest passage between two obstacles


def obstacle_course(layout_seed: int = 0, level: CourseLevel = CourseLevel()) -> Scene:
    """Environment A: boxes, cylinders, poles and free-standing walls of several
    sizes in a 24 m x 24 m walled arena. A few low boxes lie below the flight
    altitude: they show in the depth image but can be flown over."""
    rng = np.random.default_rng([0xA, layout_seed])
    size = (24.0, 24.0)
    obstacles: list[Primitive] = list(perimeter(size, 3.0, 0.2))
    taken: list[tuple[float, float, float]] = []
    gap = level.gap
    # walls first, so the largest pieces always find room; the rest in random order
    rest = ["box"] * level.boxes + ["low_box"] * level.low_boxes + ["cylinder"] * level.cylinders + \
        ["pole"] * level.poles
    kinds = ["wall"] * level.walls + [rest[i] for i in rng.permutation(len(rest))]
    for kind in kinds:
        if kind == "wall":
            length = rng.uniform(3.0, 6.0)
            xy = place(rng, length / 2, taken, (12.0, 12.0), gap)
            if xy:
                yaw = rng.choice([0.0, math.pi / 2]) + rng.uniform(-0.3, 0.3)
                dx, dy = math.cos(yaw) * length / 2, math.sin(yaw) * length / 2
                obstacles.append(wall(xy[0] - dx, xy[1] - dy, xy[0] + dx, xy[1] + dy,
                                      rng.uniform(2.2, 3.0), rng.uniform(*level.wall_thickness), BRICK))
        elif kind in ("box", "low_box"):
            hx, hy = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2)
            height = rng.uniform(2.0, 4.0) if kind == "box" else rng.uniform(0.4, 0.9)
            xy = place(rng, math.hypot(hx, hy), taken, (12.0, 12.0), gap)
            if xy:
                obstacles.append(Box((xy[0], xy[1], height / 2), (hx, hy, height / 2),
                                     rng.uniform(0, math.pi), OLIVE if kind == "box" else TEAL))
        else:
            radius = rng.uniform(0.25, 0.9) if kind == "cylinder" else rng.uniform(*level.pole_radius)
            height = rng.uniform(2.0, 5.0)
            xy = place(rng, radius, taken, (12.0, 12.0), gap)
            if xy:
                obstacles.append(Cylinder((xy[0], xy[1], height / 2), radius, height,
                                          color=STEEL if kind == "cylinder" else RUST))
    return Scene("A", "ObstacleCourse", size, tuple(obstacles), max_steps=200, layout_seed=layout_seed)


# ---------------------------------------------------------------------------
# B: corridor floor plan


@dataclass(frozen=True)
class CorridorLevel:
    """How narrow B's doors are, how thin its walls, how cluttered its cells."""

    door_width: tuple[float, float] = (2.2, 2.8)
    wall_thickness: float = 0.2
    loop_doors: float = 0.3           # share of the walls off the spanning tree that get a door
    pillars: int = 0                  # thin columns standing in the cells, off their centre
    pillar_radius: tuple[float, float] = (0.1, 0.2)


def corridor(layout_seed: int = 0, level: CorridorLevel = CorridorLevel()) -> Scene:
    """Environment B: an indoor floor plan of white walls on a 6 x 5 grid of
    4 m cells. A random spanning tree of the cells forms corridors with turns;
    some tree edges are doors (2.2-2.8 m openings) instead of open corridor,
    doors in about a third of the other walls make loops, and two 2 x 2
    blocks are opened into rooms.
    """
    rng = np.random.default_rng([0xB, layout_seed])
    cols, rows, cell = 6, 5, 4.0
    size = (cols * cell, rows * cell)
    hx, hy = size[0] / 2, size[1] / 2
    height, thickness = 3.0, level.wall_thickness

    # edge state between neighbouring cells: "wall", "door" or "open"
    edges: dict[tuple[tuple[int, int], tuple[int, int]], str] = {}
    for i in range(cols):
        for j in range(rows):
            if i + 1 < cols:
                edges[((i, j), (i + 1, j))] = "wall"
            if j + 1 < rows:
                edges[((i, j), (i, j + 1))] = "wall"

    def key(a: tuple[int, int], b: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
        return (a, b) if a < b else (b, a)

    # randomised depth-first spanning tree: every cell reachable from every other
    start = (int(rng.integers(cols)), int(rng.integers(rows)))
    stack, seen = [start], {start}
    while stack:
        c = stack[-1]
        nbrs = [(c[0] + dx, c[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        nbrs = [n for n in nbrs if 0 <= n[0] < cols and 0 <= n[1] < rows and n not in seen]
        if not nbrs:
            stack.pop()
            continue
        n = nbrs[int(rng.integers(len(nbrs)))]
        edges[key(c, n)] = "door" if rng.random() < 0.3 else "open"
        seen.add(n)
        stack.append(n)
    for k, state in edges.items():
        if state == "wall" and rng.random() < level.loop_doors:
            edges[k] = "door"
    for _ in range(2):  # rooms: open every inner edge of a 2 x 2 block
        i, j = int(rng.integers(cols - 1)), int(rng.integers(rows - 1))
        block = [(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)]
        for a in block:
            for b in block:
                if key(a, b) in edges:
                    edges[key(a, b)] = "open"

    obstacles: list[Primitive] = list(perimeter(size, height, thickness))
    for (a, b), state in sorted(edges.items()):
        if state == "open":
            continue
        if a[0] != b[0]:  # neighbours along x: the wall is vertical at x = boundary
            x = -hx + (a[0] + 1) * cell
            p0, p1 = (x, -hy + a[1] * cell), (x, -hy + (a[1] + 1) * cell)
        else:
            y = -hy + (a[1] + 1) * cell
            p0, p1 = (-hx + a[0] * cell, y), (-hx + (a[0] + 1) * cell, y)
        if state == "wall":
            obstacles.append(wall(*p0, *p1, height, thickness))
            continue
        width = rng.uniform(*level.door_width)
        s0 = rng.uniform(0.4, cell - width - 0.4)  # door from s0 to s0 + width along the edge
        ux, uy = (p1[0] - p0[0]) / cell, (p1[1] - p0[1]) / cell
        obstacles.append(wall(*p0, p0[0] + ux * s0, p0[1] + uy * s0, height, thickness))
        obstacles.append(wall(p0[0] + ux * (s0 + width), p0[1] + uy * (s0 + width), *p1,
                              height, thickness))
    # pillars 0.5-1 m off a cell's centre along both axes: 2.2 m or more of corridor stays on the far side
    for i, j in rng.permutation([(i, j) for i in range(cols) for j in range(rows)])[:level.pillars]:
        dx, dy = rng.choice([-1.0, 1.0], 2) * rng.uniform(0.5, 1.0, 2)
        obstacles.append(Cylinder((-hx + (i + 0.5) * cell + dx, -hy + (j + 0.5) * cell + dy, height / 2),
                                  rng.uniform(*level.pillar_radius), height, color=CONCRETE))
    return Scene("B", "Corridor", size, tuple(obstacles), max_steps=300, layout_seed=layout_seed)


# ---------------------------------------------------------------------------
# C: power plant


def _cooling_tower(x: float, y: float, scale: float) -> list[Primitive]:
    """A hyperboloid tower approximated by stacked cylinders (waist at 70 %)."""
    height, base, waist, top = 14.0 * scale, 3.2 * scale, 2.3 * scale, 2.6 * scale
    parts: list[Primitive] = []
    n = 6
    for k in range(n):
        z0, z1 = height * k / n, height * (k + 1) / n
        t = (z0 + z1) / 2 / height
        r = base + (waist - base) * t / 0.7 if t < 0.7 else waist + (top - waist) * (t - 0.7) / 0.3
        parts.append(Cylinder((x, y, (z0 + z1) / 2), r, z1 - z0, color=CONCRETE))
    return parts


def _reactor(x: float, y: float, yaw: float, rng: np.random.Generator) -> list[Primitive]:
    """An auxiliary building with a cylindrical containment rising from it."""
    hx, hy = rng.uniform(2.6, 3.4), rng.uniform(2.6, 3.4)
    return [Box((x, y, 2.5), (hx, hy, 2.5), yaw, BRICK),
            Cylinder((x, y, 5.0), min(hx, hy) * 0.8, 10.0, color=WHITE)]


def _pipe_rack(x: float, y: float, yaw: float, length: float,
               rng: np.random.Generator) -> list[Primitive]:
    """Posts every ~3 m carrying 2-3 pipes at several heights: some below the
    flight altitude (fly over), some at it (block), some above (fly under)."""
    ux, uy = math.cos(yaw), math.sin(yaw)
    n_posts = max(2, int(round(length / 3.0)) + 1)
    parts: list[Primitive] = []
    for k in range(n_posts):
        s = -length / 2 + length * k / (n_posts - 1)
        parts.append(Cylinder((x + ux * s, y + uy * s, 1.7), 0.1, 3.4, color=RUST))
    for z in rng.choice([0.5, 1.5, 2.3, 3.0], size=int(rng.integers(2, 4)), replace=False):
        r = rng.uniform(0.12, 0.3)
        parts.append(Cylinder((x, y, float(z)), r, length, horizontal=True, yaw=yaw, color=STEEL))
    return parts


@dataclass(frozen=True)
class PlantLevel:
    """How many of C's tanks, pipe racks and inner fences, how close together."""

    tanks: int = 5
    racks: int = 4
    fences: int = 2
    posts: int = 0                    # thin lamp posts and pylons, placed last (the others keep their places)
    post_radius: tuple[float, float] = (0.04, 0.08)
    gap: float = 2.6                  # m, the narrowest passage between two structures


def power_plant(layout_seed: int = 0, level: PlantLevel = PlantLevel()) -> Scene:
    """Environment C: a 40 m x 40 m fenced plant site in the manner of a nuclear
    station: two cooling towers, two reactor buildings, tanks, pipe racks at
    several heights, inner fences and small service buildings."""
    rng = np.random.default_rng([0xC, layout_seed])
    size = (40.0, 40.0)
    half = (20.0, 20.0)
    obstacles: list[Primitive] = list(perimeter(size, 2.5, 0.05, CONCRETE))  # thin fence
    taken: list[tuple[float, float, float]] = []
    gap = level.gap
    for _ in range(2):
        scale = rng.uniform(0.85, 1.0)
        xy = place(rng, 3.2 * scale, taken, half, gap)
        if xy:
            obstacles += _cooling_tower(*xy, scale)
    for _ in range(2):
        xy = place(rng, 4.8, taken, half, gap)
        if xy:
            obstacles += _reactor(*xy, rng.uniform(0, math.pi / 2), rng)
    for _ in range(level.tanks):
        r, h = rng.uniform(0.8, 1.8), rng.uniform(3.0, 6.0)
        xy = place(rng, r, taken, half, gap)
        if xy:
            obstacles.append(Cylinder((xy[0], xy[1], h / 2), r, h, color=WHITE))
    for _ in range(level.racks):
        length = rng.uniform(6.0, 9.0)
        xy = place(rng, length / 2, taken, half, gap)
        if xy:
            obstacles += _pipe_rack(*xy, rng.choice([0.0, math.pi / 2]), length, rng)
    for _ in range(level.fences):  # inner fence segments
        length = rng.uniform(5.0, 8.0)
        xy = place(rng, length / 2, taken, half, gap)
        if xy:
            yaw = rng.choice([0.0, math.pi / 2])
            dx, dy = math.cos(yaw) * length / 2, math.sin(yaw) * length / 2
            obstacles.append(wall(xy[0] - dx, xy[1] - dy, xy[0] + dx, xy[1] + dy, 2.2, 0.05,
                                  CONCRETE))
    for _ in range(3):  # service buildings
        bx, by = rng.uniform(1.2, 2.2), rng.uniform(1.0, 1.8)
        xy = place(rng, math.hypot(bx, by), taken, half, gap)
        if xy:
            obstacles.append(Box((xy[0], xy[1], 1.6), (bx, by, 1.6), rng.uniform(0, math.pi), OLIVE))
    for _ in range(level.posts):
        r = rng.uniform(*level.post_radius)
        xy = place(rng, r, taken, half, gap)
        if xy:
            obstacles.append(Cylinder((xy[0], xy[1], 2.5), r, 5.0, color=STEEL))
    return Scene("C", "PowerPlant", size, tuple(obstacles), max_steps=300, layout_seed=layout_seed)


# ---------------------------------------------------------------------------
# open field: no obstacles inside the perimeter (learning tests, smoke runs)


def open_field(layout_seed: int = 0) -> Scene:
    """An empty 20 m x 20 m walled arena: navigation without obstacles, the
    sanity check that an algorithm learns at all."""
    size = (20.0, 20.0)
    return Scene("open", "OpenField", size, tuple(perimeter(size, 3.0, 0.2)), max_steps=120,
                 layout_seed=layout_seed)


# ---------------------------------------------------------------------------
# harder levels: the same kinds of layout, denser and thinner obstacles,
# narrower doors, and a sensor as a real depth camera's (a 6 m range, 2 %
# noise, 3 % of pixels without a return), so that obstacles passed out of
# view and seen late are the rule; today's levels stay as they are


COURSE_HARD = CourseLevel(walls=9, boxes=14, low_boxes=3, cylinders=10, poles=16, wall_thickness=(0.06, 0.12),
                          pole_radius=(0.025, 0.05), gap=1.6)
CORRIDOR_HARD = CorridorLevel(door_width=(1.8, 2.3), wall_thickness=0.1, pillars=6, pillar_radius=(0.08, 0.15))
PLANT_HARD = PlantLevel(tanks=6, racks=8, fences=8, posts=24, post_radius=(0.03, 0.06), gap=1.6)
REAL_SENSOR = {"max_range": 6.0, "depth_noise": 0.02, "depth_dropout": 0.03}


SCENES: dict[str, SceneSpec] = {
    spec.key: spec
    for spec in (
        SceneSpec("A", "ObstacleCourse", "navctl/ObstacleCourse-v0",
                  "boxes, cylinders, poles and walls of several sizes in a walled arena",
                  obstacle_course),
        SceneSpec("B", "Corridor", "navctl/Corridor-v0",
                  "indoor floor plan: corridors with turns, doors and rooms, white walls",
                  corridor),
        SceneSpec("C", "PowerPlant", "navctl/PowerPlant-v0",
                  "plant site: cooling towers, reactor buildings, tanks, pipe racks, fences",
                  power_plant),
        SceneSpec("open", "OpenField", "navctl/OpenField-v0",
                  "empty walled arena (sanity checks and learning tests)", open_field),
        SceneSpec("A-hard", "ObstacleCourseHard", "navctl/ObstacleCourseHard-v0",
                  "A, denser: more and thinner walls and poles, 1.8 m passages; real sensor",
                  partial(obstacle_course, level=COURSE_HARD), REAL_SENSOR),
        SceneSpec("B-hard", "CorridorHard", "navctl/CorridorHard-v0",
                  "B, narrower: 1.7-2.1 m doors, thinner walls, pillars in the cells; real sensor",
                  partial(corridor, level=CORRIDOR_HARD), REAL_SENSOR),
        SceneSpec("C-hard", "PowerPlantHard", "navctl/PowerPlantHard-v0",
                  "C, denser: more pipe racks and fences, 1.8 m passages; real sensor",
                  partial(power_plant, level=PLANT_HARD), REAL_SENSOR),
    )
}


def scene_spec(name: str) -> SceneSpec:
    """Look a scene up by letter, name or gymnasium id (case-insensitive)."""
    wanted = name.strip().lower()
    for spec in SCENES.values():
        if wanted in (spec.key.lower(), spec.name.lower(), spec.env_id.lower()):
            return spec
    known = ", ".join(f"{s.key} ({s.name})" for s in SCENES.values())
    raise ValueError(f"unknown scene {name!r}; known scenes: {known}")


MAX_LAYOUTS = 1024  # layouts one env flies in turn (UAVNavEnv's `layouts`): beyond it a typo


def build_scene(name: str, layout_seed: int = 0) -> Scene:
    """A registered scene's layout, named as its spec (a harder level's
    generator is its easier one's, with another level)."""
    spec = scene_spec(name)
    return replace(spec.build(layout_seed), key=spec.key, name=spec.name)


def sensor_of(key: str) -> dict[str, float]:
    """The sensor settings a registered scene is flown with ({} for a scene
    that is no registered one: a test's or a user's own)."""
    spec = SCENES.get(key)
    return dict(spec.sensor) if spec else {}


def depth_range(keys: list[str], config: Any = None) -> float:
    """The range (m) at which depth reads 1.0 in every scene of `keys` (the
    scene's sensor, else `config`'s EnvConfig, else the default): one policy
    sees one normalisation, so scenes that differ in it cannot be trained
    together (ValueError naming them)."""
    from navctl.common.sim.envconfig import EnvConfig

    c = config or EnvConfig()
    ranges = {k: float(sensor_of(k).get("max_range") or c.max_range or c.far) for k in keys}
    if len(set(ranges.values())) > 1:
        raise ValueError("one policy cannot train on scenes whose depth reads 1.0 at different ranges: "
                         + ", ".join(f"{k} {v:g} m" for k, v in ranges.items()))
    return next(iter(ranges.values()))


def scene_list(env: str, actors: int | None = None) -> list[str]:
    """The scenes of a comma list (`A,B,C`, or names and gymnasium ids), each
    checked, so a bad name fails before any work, and given by key (A for
    ObstacleCourse), so two processes compare what they fly; with `actors`,
    checked that they fly every scene (actor i flies scene i mod the number
    of scenes, so fewer actors leave scenes unflown). ValueError naming the
    problem."""
    envs = [scene_spec(e).key for e in env.split(",") if e.strip()]
    if not envs:
        raise ValueError("--env names no scene")
    depth_range(envs)
    scenes = len(dict.fromkeys(envs))
    if actors is not None and actors < scenes:
        raise ValueError(f"{actors} actor(s) cannot fly {scenes} scenes ({env}): actor i flies scene i mod "
                         f"{scenes}, so give at least {scenes} actors")
    return envs
