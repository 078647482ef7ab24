"""A scene in its own pybullet DIRECT client: collision queries and cameras.

Why the pieces look the way they do:
- Collision: the UAV is a sphere probe moved with `resetBasePositionAndOrientation`
  and tested with one `performCollisionDetection` + `getContactPoints` (about
  8 us). It is the only non-static body, so broadphase only pairs it with the
  scene. The env samples it along each step's path, closer than its radius, so
  no obstacle, however thin, is skipped between frames.
- Depth: TinyRenderer z-buffer, converted to metres with
  depth = far*near / (far - (far - near)*z). That is planar depth (distance
  along the optical axis), the convention of depth cameras and AirSim.
- Render cost: TinyRenderer pays ~120 ns per covered pixel, about half of it
  rasterising (also for pixels it then discards as occluded or beyond the far
  plane) and half shading. So the world (a) builds long boxes (walls) from
  pieces of at most 4 m, whose triangles' bounding boxes waste less, and (b)
  hides, per frame, every body whose bounding circle lies wholly beyond the
  far plane or outside the horizontal field of view (alpha 0 makes
  TinyRenderer skip a body; collision is unaffected): 5-35 % off the frame
  time by scene. Tests check culled and full renders are identical.
- Ground: the UAV flies level at a fixed altitude, so the ground plane's depth
  image is the same in every frame. It is computed once by ray-plane
  intersection and merged with `min` instead of being rasterised each frame,
  which would cost about 2.3 ms a frame at 144 x 256
  (tests/test_env.py checks it against a rendered ground plane).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

from navctl.common.sim.scenes import Box, Cylinder, Primitive, Scene

PARKED = (1.0e4, 1.0e4, -1.0e4)  # where idle probes wait, far from everything
MAX_PIECE = 4.0  # m, longest box side built as one body
# Collision groups, set explicitly on every body. Rays belong to group 1.
# Obstacles (group 4) accept rays and probes but not each other, so touching
# static parts (tower sections, pipe racks) cost nothing per query; probes
# (group 2) touch only obstacles, never each other; rays cast with mask 4 hit
# obstacles, never a probe.
RAY_GROUP, PROBE_GROUP, SCENE_GROUP = 1, 2, 4


@dataclass(frozen=True)
class Camera:
    """A forward-looking pinhole depth camera (horizontal field of view)."""

    height: int = 144
    width: int = 256
    hfov_deg: float = 90.0
    near: float = 0.1
    far: float = 10.0

    @property
    def vfov_deg(self) -> float:
        """pybullet takes the vertical field of view: about 58.7 deg at 90 deg x 256/144."""
        aspect = self.width / self.height
        return math.degrees(2 * math.atan(math.tan(math.radians(self.hfov_deg) / 2) / aspect))


def _orientation(prim: Primitive) -> tuple[float, float, float, float]:
    if isinstance(prim, Cylinder) and prim.horizontal:
        return p.getQuaternionFromEuler((0.0, math.pi / 2, prim.yaw))
    return p.getQuaternionFromEuler((0.0, 0.0, prim.yaw))


class World:
    """One scene in one pybullet client. Not thread-safe; one per env."""

    def __init__(self, scene: Scene, camera: Camera, altitude: float, uav_radius: float):
        self.scene = scene
        self.camera = camera
        self.altitude = altitude
        self.uav_radius = uav_radius
        self._cid = p.connect(p.DIRECT)
        self._probes: dict[float, int] = {}
        pieces = [piece for prim in scene.obstacles for piece in _pieces(prim)]
        self._bodies = [self._add(piece) for piece in pieces]
        self._colors = [piece.color for piece in pieces]
        self._circles = np.array([(*piece.center[:2], _footprint_radius(piece)) for piece in pieces])
        self._shown = np.ones(len(pieces), dtype=bool)
        self._uav = self._probe(uav_radius)
        self._proj = p.computeProjectionMatrixFOV(camera.vfov_deg, camera.width / camera.height,
                                                  camera.near, camera.far)
        self.ground_depth = self._ground_depth()

    # -- construction -------------------------------------------------------

    def _add(self, prim: Primitive) -> int:
        c = self._cid
        if isinstance(prim, Box):
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=prim.half, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=prim.half, rgbaColor=prim.color,
                                      physicsClientId=c)
        else:
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=prim.radius, height=prim.length,
                                         physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=prim.radius, length=prim.length,
                                      rgbaColor=prim.color, physicsClientId=c)
        body = p.createMultiBody(0, col, vis, prim.center, _orientation(prim), physicsClientId=c)
        p.setCollisionFilterGroupMask(body, -1, SCENE_GROUP, RAY_GROUP | PROBE_GROUP,
                                      physicsClientId=c)
        return body

    def _probe(self, radius: float) -> int:
        """A sphere used for collision queries: dynamic (so it is paired with the
        static scene), never simulated, invisible to the cameras."""
        if radius not in self._probes:
            col = p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=self._cid)
            body = p.createMultiBody(1.0, col, -1, PARKED, physicsClientId=self._cid)
            p.setCollisionFilterGroupMask(body, -1, PROBE_GROUP, SCENE_GROUP, physicsClientId=self._cid)
            self._probes[radius] = body
        return self._probes[radius]

    def _ground_depth(self) -> np.ndarray:
        """Planar depth (m) of the ground z=0 for every pixel of a level camera."""
        cam = self.camera
        # TinyRenderer samples each pixel at its integer raster corner and flips
        # rows, so image row i looks along 1 - 2(i + 1)/H (not the pixel centre).
        rows = (np.arange(cam.height) + 1.0) / cam.height
        v = math.tan(math.radians(cam.vfov_deg) / 2) * (1.0 - 2.0 * rows)  # up component, fwd = 1
        with np.errstate(divide="ignore"):
            d = np.where(v < 0, self.altitude / -np.minimum(v, -1e-12), np.inf)
        return np.repeat(d[:, None], cam.width, axis=1).astype(np.float32)

    def close(self) -> None:
        if self._cid >= 0:
            p.disconnect(physicsClientId=self._cid)
            self._cid = -1

    # -- queries ------------------------------------------------------------

    def collides(self, x: float, y: float, radius: float | None = None) -> bool:
        """True when a sphere (the UAV's by default) at (x, y, altitude) touches
        any obstacle."""
        c = self._cid
        body = self._uav if radius is None else self._probe(radius)
        p.resetBasePositionAndOrientation(body, (x, y, self.altitude), (0, 0, 0, 1), physicsClientId=c)
        p.performCollisionDetection(physicsClientId=c)
        hit = any(pt[8] < 0.0 for pt in p.getContactPoints(bodyA=body, physicsClientId=c))
        if body != self._uav:
            p.resetBasePositionAndOrientation(body, PARKED, (0, 0, 0, 1), physicsClientId=c)
        return hit

    def obstacle_bearing(self, x: float, y: float, yaw: float, within: float = 1.0) -> float | None:
        """Bearing (rad from the heading, + = left) of the obstacle point nearest
        a UAV at (x, y), None when nothing is `within` metres. At a crash it
        says what was touched: ahead, inside the camera's view, or beside it,
        where the camera could not see it."""
        c, body = self._cid, self._uav
        p.resetBasePositionAndOrientation(body, (x, y, self.altitude), (0, 0, 0, 1), physicsClientId=c)
        points = [q for b in self._bodies for q in p.getClosestPoints(body, b, within, physicsClientId=c)]
        if not points:
            return None
        bx, by = min(points, key=lambda q: q[8])[6][:2]
        return math.remainder(math.atan2(by - y, bx - x) - yaw, math.tau)

    def ray_free(self, x: float, y: float, yaw: float, length: float) -> bool:
        """True when three rays (centre and both flanks at the UAV's radius) run
        `length` metres ahead at flight altitude without a hit."""
        ux, uy = math.cos(yaw), math.sin(yaw)
        r = self.uav_radius
        starts, ends = [], []
        for off in (0.0, r, -r):
            sx, sy = x - uy * off, y + ux * off
            starts.append((sx, sy, self.altitude))
            ends.append((sx + ux * length, sy + uy * length, self.altitude))
        hits = p.rayTestBatch(starts, ends, collisionFilterMask=SCENE_GROUP, physicsClientId=self._cid)
        return all(h[0] < 0 for h in hits)

    def render_zbuffer(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The bare pybullet render: TinyRenderer's non-linear z-buffer (H, W)."""
        z = self.altitude
        view = p.computeViewMatrix((x, y, z), (x + math.cos(yaw), y + math.sin(yaw), z), (0, 0, 1),
                                   physicsClientId=self._cid)
        cam = self.camera
        img = p.getCameraImage(cam.width, cam.height, view, self._proj, shadow=0,
                               flags=p.ER_NO_SEGMENTATION_MASK, renderer=p.ER_TINY_RENDERER,
                               physicsClientId=self._cid)
        return np.asarray(img[3], dtype=np.float32).reshape(cam.height, cam.width)

    def cull(self, x: float, y: float, yaw: float) -> None:
        """Show only bodies that can appear in a frame taken from (x, y, yaw)."""
        cx, cy, r = self._circles.T
        dx, dy = cx - x, cy - y
        dist = np.hypot(dx, dy)
        ahead = dx * math.cos(yaw) + dy * math.sin(yaw)  # planar depth of the centre
        off_axis = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - yaw))))
        half_width = np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0.0, 1.0))
        shown = (ahead - r < self.camera.far) & (
            (dist <= r) | (off_axis - half_width < math.radians(self.camera.hfov_deg) / 2))
        for k in np.flatnonzero(shown != self._shown):
            rgba = (*self._colors[k][:3], 1.0 if shown[k] else 0.0)
            p.changeVisualShape(self._bodies[k], -1, rgbaColor=rgba, physicsClientId=self._cid)
        self._shown = shown

    def show_all(self) -> None:
        """Undo `cull` (for views other than the UAV's camera)."""
        for k in np.flatnonzero(~self._shown):
            p.changeVisualShape(self._bodies[k], -1, rgbaColor=self._colors[k], physicsClientId=self._cid)
        self._shown[:] = True

    def depth(self, x: float, y: float, yaw: float, cull: bool = True) -> np.ndarray:
        """Metric planar depth (H, W) in metres, at most the far plane."""
        if cull:
            self.cull(x, y, yaw)
        else:
            self.show_all()
        cam = self.camera
        d = zbuffer_to_depth(self.render_zbuffer(x, y, yaw), cam.near, cam.far)
        np.minimum(d, self.ground_depth, out=d)
        np.minimum(d, cam.far, out=d)
        return d

    # -- free space ---------------------------------------------------------

    def free_grid(self, resolution: float, probe_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cells of a grid over the site where a sphere of `probe_radius` is free,
        restricted to the largest 4-connected component.

        A probe wider than the UAV means the component only runs through
        passages wide enough to fly along with room to steer, not through
        gaps the sphere would merely squeeze past. Returns (mask[ny, nx], xs,
        ys) with cell-centre coordinates.
        """
        hx, hy = self.scene.half
        xs = np.arange(-hx + resolution / 2, hx, resolution)
        ys = np.arange(-hy + resolution / 2, hy, resolution)
        free = np.zeros((len(ys), len(xs)), dtype=bool)
        for j, y in enumerate(ys):
            for i, x in enumerate(xs):
                free[j, i] = not self.collides(float(x), float(y), probe_radius)
        return _largest_component(free), xs, ys

    # -- top view -----------------------------------------------------------

    def top_view(self, size: int = 512) -> tuple[np.ndarray, float]:
        """A near-orthographic RGB image of the site from 400 m up, north at the
        top. Returns (image[size, size, 3], metres per pixel)."""
        self.show_all()
        hx, hy = self.scene.half
        half = max(hx, hy) * 1.04
        h = 400.0
        fov = math.degrees(2 * math.atan(half / h))
        view = p.computeViewMatrix((0, 0, h), (0, 0, 0), (0, 1, 0), physicsClientId=self._cid)
        proj = p.computeProjectionMatrixFOV(fov, 1.0, h - 30.0, h + 1.0)
        img = p.getCameraImage(size, size, view, proj, shadow=0, flags=p.ER_NO_SEGMENTATION_MASK,
                               renderer=p.ER_TINY_RENDERER, physicsClientId=self._cid)
        rgb = np.asarray(img[2], dtype=np.uint8).reshape(size, size, 4)[:, :, :3].copy()
        zbuf = np.asarray(img[3]).reshape(size, size)
        rgb[zbuf >= 1.0] = (205, 195, 170)  # ground
        return rgb, 2 * half / size


def _pieces(prim: Primitive) -> list[Primitive]:
    """A box longer than MAX_PIECE along its x axis as equal pieces (same
    solid, same collisions); anything else as itself."""
    if not isinstance(prim, Box) or 2 * prim.half[0] <= MAX_PIECE:
        return [prim]
    n = math.ceil(2 * prim.half[0] / MAX_PIECE)
    ux, uy = math.cos(prim.yaw), math.sin(prim.yaw)
    length = 2 * prim.half[0] / n
    out: list[Primitive] = []
    for k in range(n):
        s = -prim.half[0] + (k + 0.5) * length
        centre = (prim.center[0] + ux * s, prim.center[1] + uy * s, prim.center[2])
        out.append(replace(prim, center=centre, half=(length / 2, *prim.half[1:])))
    return out


def _footprint_radius(prim: Primitive) -> float:
    """Radius of a circle about the centre that holds the primitive's footprint."""
    if isinstance(prim, Box):
        return math.hypot(prim.half[0], prim.half[1])
    return math.hypot(prim.length / 2, prim.radius) if prim.horizontal else prim.radius


def zbuffer_to_depth(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """TinyRenderer's non-linear z-buffer in [0, 1] -> planar depth in metres."""
    return far * near / (far - (far - near) * zbuf)


# the moves of a free-grid path: the 8 neighbours and the 8 knight's moves, so
# that a path's length is within 3 % of the straight line in every direction
# (8 neighbours alone: 8 %, which would bias a progress reward towards them)
_MOVES = tuple((dj, di) for dj in range(-2, 3) for di in range(-2, 3)
               if tuple(sorted((abs(dj), abs(di)))) in ((0, 1), (1, 1), (1, 2)))


def _crossed(dj: int, di: int) -> tuple[tuple[int, int], ...]:
    """The cells a move passes beside its ends: a diagonal's two neighbours,
    the two cells in the middle of a knight's move."""
    if abs(dj) == 2:
        return (dj // 2, 0), (dj // 2, di)
    if abs(di) == 2:
        return (0, di // 2), (dj, di // 2)
    return ((dj, 0), (0, di)) if dj and di else ()


def path_distances(free: np.ndarray, goal: tuple[int, int], resolution: float) -> np.ndarray:
    """Length (m) of the shortest path through the `free` cells from every
    cell to `goal` (row, column); inf where none. A move passes free cells
    only (`_crossed`). Relaxed to the exact shortest lengths: Bellman-Ford
    on the whole grid at once, as many sweeps as the longest path has moves
    (A and B: about 20 ms, C: about 80 ms)."""
    if not free[goal]:
        raise ValueError(f"goal cell {goal} is not free")
    ny, nx = free.shape
    padded = np.pad(free, 2)

    def shifted(a: np.ndarray, dj: int, di: int) -> np.ndarray:   # a[j + dj, i + di] (a padded by 2)
        return a[2 + dj:2 + dj + ny, 2 + di:2 + di + nx]

    moves = []   # (dj, di, cost): the move's length where it is open, inf where not
    for dj, di in _MOVES:
        ok = free & shifted(padded, dj, di)
        for cj, ci in _crossed(dj, di):
            ok &= shifted(padded, cj, ci)
        moves.append((dj, di, np.where(ok, resolution * math.hypot(dj, di), np.inf)))
    dist = np.full((ny + 4, nx + 4), np.inf)
    dist[2 + goal[0], 2 + goal[1]] = 0.0
    inner = dist[2:-2, 2:-2]
    new, via = inner.copy(), np.empty_like(inner)
    while True:   # the sweeps are many small array ops: each writes into `new` or `via`, allocating nothing
        for dj, di, cost in moves:   # through the neighbour at (j + dj, i + di)
            np.minimum(new, np.add(shifted(dist, dj, di), cost, out=via), out=new)
        if np.array_equal(new, inner):
            return new
        inner[...] = new


def _largest_component(free: np.ndarray) -> np.ndarray:
    labels = np.zeros(free.shape, dtype=np.int32)
    best, best_size, label = 0, 0, 0
    ny, nx = free.shape
    for j0, i0 in zip(*np.nonzero(free)):
        if labels[j0, i0]:
            continue
        label += 1
        labels[j0, i0] = label
        queue, count = deque([(j0, i0)]), 0
        while queue:
            j, i = queue.popleft()
            count += 1
            for dj, di in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                a, b = j + dj, i + di
                if 0 <= a < ny and 0 <= b < nx and free[a, b] and not labels[a, b]:
                    labels[a, b] = label
                    queue.append((a, b))
        if count > best_size:
            best, best_size = label, count
    return labels == best if best else np.zeros_like(free)
