"""Procedural scene families for the synthetic generator: "space", "ground" and "object".

Each builder draws everything from the numpy Generator it is given, so a scene is a pure function
of the generator state. World frame: z up (for "space" it is just the structure's frame). Units:
metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zipmvs_ros.data.render import Box, Cylinder, HeightField, Material, Primitive, Quad, Scene, Sphere
from zipmvs_ros.data.textures import (
    Cells, Checker, PhotoLibrary, Photo, Stripes, Uniform, random_color, random_noise, random_texture,
)


def rotation(axis: np.ndarray | list[float], angle: float) -> np.ndarray:
    """Rodrigues rotation (3, 3) about ``axis`` by ``angle`` radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def pose(R: np.ndarray, t: np.ndarray | list[float]) -> np.ndarray:
    """4x4 rigid transform from rotation (3, 3) and translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def frame_from_axes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Rotation whose columns are unit x, the part of y orthogonal to x, and x cross y."""
    x = np.asarray(x, dtype=np.float64)
    x = x / np.linalg.norm(x)
    y = np.asarray(y, dtype=np.float64) - x * np.dot(x, y)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def random_unit(rng: np.random.Generator) -> np.ndarray:
    """Uniform random unit vector (3,)."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Placement:
    """Where the cameras go for a scene: the look-at centre and the structure's size."""

    center: np.ndarray
    radius: float


def scene_radius(prims: list[Primitive], center: np.ndarray) -> float:
    """Radius about ``center`` of a sphere containing every bounded primitive."""
    return max(float(np.linalg.norm(p.center - center)) + p.local_radius() for p in prims)


# ------------------------------------------------------------------------------------------------
# space
# ------------------------------------------------------------------------------------------------

def build_space(rng: np.random.Generator, photos: PhotoLibrary) -> tuple[Scene, Placement]:
    """An ISS-like station at the origin: truss, modules, solar arrays, radiators; black sky."""
    s = rng.uniform(0.6, 1.2)  # overall scale
    prims: list[Primitive] = []
    grey = rng.uniform(0.55, 0.75)
    metal = Material(random_noise(rng, 0.6 / s, np.full(3, grey * 0.7), np.full(3, grey), 1.0), 0.35, 30.0)
    truss_tex = Cells(cell=(2.5 * s, 2.5 * s), line=0.35 * s, cell_color=(0.25, 0.25, 0.27),
                      line_color=(grey, grey, grey * 0.95),
                      detail=random_noise(rng, 0.8 / s, np.full(3, 0.6), np.full(3, 1.0), 1.0))
    half_truss = 45.0 * s
    core = 0.3 * half_truss  # half length of the solid central segment
    tw = 2.4 * s
    # Central solid truss segment.
    prims.append(Box(pose(np.eye(3), [0, 0, 0]), Material(truss_tex, 0.2, 20.0), half=(core, tw, tw)))
    # Outer lattice segments: 4 longerons + diagonals on two faces.
    rod = 0.16 * s
    seg = half_truss - core
    for side in (-1.0, 1.0):
        xc = side * (core + seg / 2)
        for yy in (-tw, tw):
            for zz in (-tw, tw):
                prims.append(Cylinder(pose(rotation([0, 1, 0], np.pi / 2), [xc, yy, zz]), metal,
                                      radius=rod, half_length=seg / 2))
        n_bays = max(2, int(seg / (5.0 * s)))
        bay = seg / n_bays
        for b in range(n_bays):
            x0 = side * (core + b * bay)
            x1 = side * (core + (b + 1) * bay)
            for zz in (-tw, tw):  # diagonals on the top and bottom faces
                p0 = np.array([x0, -tw, zz])
                p1 = np.array([x1, tw, zz])
                axis = p1 - p0
                R = frame_from_axes(axis, [0, 0, 1])[:, [1, 2, 0]]  # local z along the rod
                prims.append(Cylinder(pose(R, (p0 + p1) / 2), metal, radius=rod * 0.8,
                                      half_length=float(np.linalg.norm(axis) / 2)))
    # Solar arrays at both truss ends: mast along z, two wings up and down, rotated about the mast.
    cell_blue = np.array([0.12, 0.16, 0.35]) * rng.uniform(0.8, 1.2)
    wing_len = rng.uniform(26.0, 34.0) * s
    wing_w = rng.uniform(10.0, 12.0) * s
    for side in (-1.0, 1.0):
        x_end = side * (half_truss + 1.0 * s)
        prims.append(Cylinder(pose(np.eye(3), [x_end, 0, 0]), metal, radius=0.4 * s,
                              half_length=wing_len + 2.0 * s))
        beta = rng.uniform(-0.6, 0.6)
        for updown in (-1.0, 1.0):
            # Panel local x across the wing (in world xy), local y along the mast (world z).
            ex = rotation([0, 0, 1], beta) @ np.array([1.0, 0.0, 0.0])
            R = frame_from_axes(ex, [0, 0, 1])
            c = np.array([x_end, 0.0, updown * (2.0 * s + wing_len / 2)]) + ex * side * (wing_w / 2 + 0.5 * s)
            cells = Cells(cell=(1.3 * s, 1.3 * s), line=0.22 * s, cell_color=tuple(cell_blue),
                          line_color=(0.75, 0.7, 0.55),
                          detail=random_noise(rng, 0.7 / s, np.full(3, 0.5), np.full(3, 1.0), 1.2))
            prims.append(Quad(pose(R, c), Material(cells, 0.6, 60.0), half=(wing_w / 2, wing_len / 2)))
    # Pressurised modules: a chain of cylinders along -y and +y below the truss, plus nodes.
    mli = [np.array([0.85, 0.84, 0.8]), np.array([0.72, 0.72, 0.7]), np.array([0.8, 0.75, 0.6])]
    z_mod = -tw - 2.6 * s
    for direction in (-1.0, 1.0):
        y = tw * 0.5
        for _ in range(int(rng.integers(2, 4))):
            length = rng.uniform(7.0, 13.0) * s
            r = rng.uniform(1.8, 2.2) * s
            a = mli[int(rng.integers(0, 3))] * rng.uniform(0.9, 1.05)
            tex = Checker(size=rng.uniform(1.0, 2.0) * s, color_a=tuple(a), color_b=tuple(a * 0.82),
                          detail=random_noise(rng, 1.0 / s, a * 0.7, a, 1.0))
            yc = direction * (y + length / 2)
            prims.append(Cylinder(pose(rotation([1, 0, 0], np.pi / 2), [0, yc, z_mod]),
                                  Material(tex, 0.2, 15.0), radius=r, half_length=length / 2))
            y += length + 0.2 * s
        prims.append(Sphere(pose(np.eye(3), [0, direction * (y + 1.2 * s), z_mod]),
                            Material(random_noise(rng, 1.0 / s, mli[0] * 0.6, mli[0], 1.0), 0.2, 15.0),
                            radius=1.6 * s))
    # Radiators: white striped panels hanging off the truss along +-y.
    for _ in range(int(rng.integers(2, 5))):
        xr = rng.uniform(0.2, 0.9) * core * rng.choice([-1.0, 1.0])
        ydir = rng.choice([-1.0, 1.0])
        length = rng.uniform(9.0, 14.0) * s
        width = rng.uniform(2.5, 3.5) * s
        tilt = rng.uniform(-1.0, 1.0)
        R = frame_from_axes(rotation([0, 1, 0], tilt) @ np.array([1.0, 0, 0]), [0, 1, 0])
        c = np.array([xr, ydir * (tw + 0.5 * s + length / 2), tw * 0.5])
        tex = Stripes(period=0.9 * s, angle=0.0, color_a=(0.92, 0.92, 0.9), color_b=(0.75, 0.76, 0.78),
                      detail=random_noise(rng, 0.8 / s, np.full(3, 0.6), np.full(3, 1.0), 1.0))
        prims.append(Quad(pose(R, c), Material(tex, 0.3, 25.0), half=(width / 2, length / 2)))
    # A few equipment boxes on the truss.
    for _ in range(int(rng.integers(2, 6))):
        half = rng.uniform(0.5, 1.5, size=3) * s
        c = [rng.uniform(-core, core), rng.choice([-1.0, 1.0]) * (tw + half[1]), rng.uniform(-tw, tw)]
        prims.append(Box(pose(np.eye(3), c), Material(random_texture(rng, photos, 2.0 * s, 0.3), 0.2, 20),
                         half=tuple(half)))
    # Random attitude of the whole station.
    R_w = rotation(random_unit(rng), rng.uniform(0, np.pi))
    for p in prims:
        p.world_T_local = pose(R_w, [0, 0, 0]) @ p.world_T_local
    center = np.zeros(3)
    scene = Scene(primitives=prims, sun=random_unit(rng), ambient=0.04,
                  light_color=np.full(3, rng.uniform(0.95, 1.15)), background="black")
    return scene, Placement(center=center, radius=scene_radius(prims, center))


# ------------------------------------------------------------------------------------------------
# ground
# ------------------------------------------------------------------------------------------------

def _clear_of(cams: np.ndarray, xy: np.ndarray, radius: float, margin: float) -> bool:
    """True when horizontal point ``xy`` is farther than radius + margin from every camera."""
    return bool(np.min(np.linalg.norm(cams[:, :2] - xy[None, :], axis=1)) > radius + margin)


def build_ground(rng: np.random.Generator, photos: PhotoLibrary, cam_centers: np.ndarray,
                 cam_forward: np.ndarray) -> tuple[Scene, Placement]:
    """A walled yard with crates, walls, poles, rods, spheres and a mound around a robot's path.

    Args:
        rng: generator.
        photos: photo texture cache.
        cam_centers: (N, 3) camera positions (objects are kept clear of them).
        cam_forward: (N, 3) optical axes (objects are placed where the cameras look).
    """
    cams = np.asarray(cam_centers, dtype=np.float64)
    fwd = np.asarray(cam_forward, dtype=np.float64)
    mid = cams[:, :2].mean(axis=0)
    span = float(np.max(np.linalg.norm(cams[:, :2] - mid, axis=1)))
    area = max(7.0, span + rng.uniform(5.0, 8.0))
    prims: list[Primitive] = []
    ground_tex: object
    if rng.random() < 0.6:
        ground_tex = Photo(image=photos.get(str(rng.choice(["grass", "gravel", "brick", "coins", "moon"]))),
                           metres=rng.uniform(1.0, 3.0))
    else:
        ground_tex = random_texture(rng, photos, 2.0, low_texture_prob=0.0)
    prims.append(Quad(pose(np.eye(3), [mid[0], mid[1], 0.0]), Material(ground_tex, 0.05, 10.0),
                      half=(area, area)))
    # Enclosing walls bound the depth range; the sky shows above them.
    wall_h = rng.uniform(2.0, 4.0)
    for k in range(4):
        ang = k * np.pi / 2
        R = rotation([0, 0, 1], ang)
        c = np.array([mid[0], mid[1], wall_h / 2]) + R @ np.array([area, 0.0, 0.0])
        tex = random_texture(rng, photos, 3.0, low_texture_prob=0.15)
        # Quad local x along the wall, local y up, normal facing the yard's centre line.
        Rq = R @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        prims.append(Quad(pose(Rq, c), Material(tex, 0.1, 15.0), half=(area, wall_h / 2)))

    def spot(dist_lo: float, dist_hi: float) -> np.ndarray:
        """A ground point where some camera looks, dist ahead, with a lateral offset."""
        i = int(rng.integers(0, cams.shape[0]))
        f = fwd[i, :2]
        f = f / max(np.linalg.norm(f), 1e-9)
        side = np.array([-f[1], f[0]])
        return cams[i, :2] + f * rng.uniform(dist_lo, dist_hi) + side * rng.uniform(-2.5, 2.5)

    def inside(xy: np.ndarray, r: float) -> bool:
        return bool(np.all(np.abs(xy - mid) < area - r - 0.3))

    def place(r: float, lo: float = 1.2, hi: float = 7.0) -> np.ndarray | None:
        for _ in range(20):
            xy = spot(lo, hi)
            if inside(xy, r) and _clear_of(cams, xy, r, 0.5):
                return xy
        return None

    for _ in range(int(rng.integers(4, 11))):  # crates, some stacked
        half = rng.uniform(0.15, 0.6, size=3)
        xy = place(float(np.hypot(half[0], half[1])))
        if xy is None:
            continue
        R = rotation([0, 0, 1], rng.uniform(0, np.pi))
        tex = random_texture(rng, photos, 1.0, low_texture_prob=0.15)
        prims.append(Box(pose(R, [xy[0], xy[1], half[2]]), Material(tex, rng.uniform(0.0, 0.4), 25.0),
                         half=tuple(half)))
        if rng.random() < 0.3:
            h2 = half * rng.uniform(0.5, 0.9, size=3)
            prims.append(Box(pose(R, [xy[0], xy[1], 2 * half[2] + h2[2]]),
                             Material(random_texture(rng, photos, 1.0), 0.2, 25.0), half=tuple(h2)))
    for _ in range(int(rng.integers(0, 3))):  # interior walls
        length = rng.uniform(1.5, 4.0)
        xy = place(length / 2, 2.5, 8.0)
        if xy is None:
            continue
        R = rotation([0, 0, 1], rng.uniform(0, np.pi))
        hgt = rng.uniform(1.0, 2.5)
        prims.append(Box(pose(R, [xy[0], xy[1], hgt / 2]),
                         Material(random_texture(rng, photos, 2.0, 0.25), 0.1, 15.0), half=(length / 2, 0.1, hgt / 2)))
    for _ in range(int(rng.integers(1, 4))):  # spheres on the ground
        r = rng.uniform(0.15, 0.5)
        xy = place(r)
        if xy is not None:
            prims.append(Sphere(pose(np.eye(3), [xy[0], xy[1], r]),
                                Material(random_texture(rng, photos, 2 * r), rng.uniform(0.1, 0.6), 40.0), radius=r))
    for _ in range(int(rng.integers(2, 7))):  # poles (thin structures)
        r = rng.uniform(0.02, 0.08)
        hgt = rng.uniform(1.0, 3.0)
        xy = place(r)
        if xy is not None:
            prims.append(Cylinder(pose(np.eye(3), [xy[0], xy[1], hgt / 2]),
                                  Material(random_texture(rng, photos, 0.5, 0.3), 0.3, 30.0),
                                  radius=r, half_length=hgt / 2))
    for _ in range(int(rng.integers(0, 3))):  # railings: a thin rod on two posts
        length = rng.uniform(1.0, 3.0)
        xy = place(length / 2)
        if xy is None:
            continue
        yaw = rng.uniform(0, np.pi)
        R = rotation([0, 0, 1], yaw)
        hgt = rng.uniform(0.5, 1.1)
        mat = Material(Uniform(tuple(random_color(rng, 0.2, 0.8))), 0.4, 40.0)
        prims.append(Box(pose(R, [xy[0], xy[1], hgt]), mat, half=(length / 2, 0.025, 0.025)))
        for end in (-1.0, 1.0):
            p = np.array([xy[0], xy[1], hgt / 2]) + R @ np.array([end * length / 2, 0, 0])
            prims.append(Cylinder(pose(np.eye(3), p), mat, radius=0.03, half_length=hgt / 2))
    if rng.random() < 0.6:  # a smooth mound (height field)
        half = rng.uniform(1.0, 2.5)
        xy = place(half * 1.2, 2.0, 7.0)
        if xy is not None:
            k = int(rng.integers(2, 5))
            bumps = np.stack([rng.uniform(-0.4, 0.4, k) * half, rng.uniform(-0.4, 0.4, k) * half,
                              rng.uniform(0.25, 0.4, k) * half, rng.uniform(0.05, 0.35, k)], axis=1)
            tex = random_texture(rng, photos, 1.5, 0.0)
            prims.append(HeightField(pose(np.eye(3), [xy[0], xy[1], 0.0]), Material(tex, 0.05, 10.0),
                                     half=(half, half), bumps=bumps))
    sun = np.array([*rng.normal(0, 0.6, 2), 1.0])
    scene = Scene(primitives=prims, sun=sun / np.linalg.norm(sun), ambient=rng.uniform(0.2, 0.35),
                  light_color=np.full(3, rng.uniform(0.7, 0.9)), background="sky")
    center = np.array([mid[0], mid[1], 0.0])
    return scene, Placement(center=center, radius=area)


# ------------------------------------------------------------------------------------------------
# object
# ------------------------------------------------------------------------------------------------

def build_object(rng: np.random.Generator, photos: PhotoLibrary) -> tuple[Scene, Placement]:
    """A DTU-like tabletop: a textured table top with a cluster of objects, dark background."""
    prims: list[Primitive] = []
    table_tex = random_texture(rng, photos, 0.4, low_texture_prob=0.1)
    prims.append(Box(pose(np.eye(3), [0, 0, -0.02]), Material(table_tex, 0.1, 20.0), half=(0.6, 0.6, 0.02)))
    for _ in range(int(rng.integers(3, 8))):
        kind = rng.choice(["sphere", "box", "cylinder", "relief"], p=[0.3, 0.3, 0.3, 0.1])
        xy = rng.uniform(-0.2, 0.2, size=2)
        tex = random_texture(rng, photos, 0.15, low_texture_prob=0.15)
        mat = Material(tex, rng.uniform(0.0, 0.6), rng.uniform(10.0, 60.0))
        if kind == "sphere":
            r = rng.uniform(0.03, 0.1)
            prims.append(Sphere(pose(np.eye(3), [xy[0], xy[1], r * rng.uniform(0.6, 1.0)]), mat, radius=r))
        elif kind == "box":
            half = rng.uniform(0.02, 0.1, size=3)
            R = rotation([0, 0, 1], rng.uniform(0, np.pi))
            prims.append(Box(pose(R, [xy[0], xy[1], half[2]]), mat, half=tuple(half)))
        elif kind == "cylinder":
            r = rng.uniform(0.015, 0.07)
            hl = rng.uniform(0.03, 0.14)
            upright = rng.random() < 0.7
            R = np.eye(3) if upright else rotation([1, 0, 0], np.pi / 2)  # standing or lying on its side
            R = rotation([0, 0, 1], rng.uniform(0, np.pi)) @ R
            prims.append(Cylinder(pose(R, [xy[0], xy[1], hl if upright else r]), mat, radius=r, half_length=hl))
        else:
            half = rng.uniform(0.06, 0.15)
            k = int(rng.integers(1, 4))
            bumps = np.stack([rng.uniform(-0.4, 0.4, k) * half, rng.uniform(-0.4, 0.4, k) * half,
                              rng.uniform(0.25, 0.4, k) * half, rng.uniform(0.01, 0.08, k)], axis=1)
            prims.append(HeightField(pose(np.eye(3), [xy[0], xy[1], 0.0]), mat, half=(half, half), bumps=bumps))
    sun = np.array([*rng.normal(0, 0.5, 2), 1.0])
    scene = Scene(primitives=prims, sun=sun / np.linalg.norm(sun), ambient=rng.uniform(0.25, 0.4),
                  light_color=np.full(3, rng.uniform(0.7, 0.9)), background="dark")
    return scene, Placement(center=np.array([0.0, 0.0, 0.05]), radius=0.35)
