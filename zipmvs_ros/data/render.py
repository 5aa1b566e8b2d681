"""Vectorised numpy ray casting of textured analytic primitives.

Rays are cast through pixel centres (integer pixel coordinates, see :mod:`zipmvs_ros.core.camera`)
with camera-frame direction ``K^-1 [u, v, 1]``, whose z component is 1: the ray parameter of a hit
is therefore exactly its z-depth. Every primitive intersects rays in its own local frame
(``world_T_local``) and reports, per hit, a face id from which its normal and 2D surface
coordinates (metres along the surface, for the texture) follow.

Only the pixels inside the projection of a primitive's local bounding box are tested against it,
which keeps scenes of dozens of small parts cheap.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from zipmvs_ros.errors import InputError
from zipmvs_ros.data.textures import Texture

NEAR = 1e-3  #: minimum accepted hit depth (scene units)


@dataclass(frozen=True)
class Material:
    """Surface appearance: albedo texture plus Blinn-Phong specular strength and exponent."""

    texture: Texture
    specular: float = 0.1
    shininess: float = 20.0


@dataclass
class Primitive:
    """Base class: a shape in its local frame placed by ``world_T_local`` (4, 4)."""

    world_T_local: np.ndarray
    material: Material

    def __post_init__(self) -> None:
        T = np.asarray(self.world_T_local, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(f"world_T_local must be 4x4, got {T.shape}")
        self.world_T_local = T

    # --- to be provided by subclasses -------------------------------------------------------
    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners (3,) of a local axis-aligned box containing the shape (inf: unbounded)."""
        raise NotImplementedError

    def local_radius(self) -> float:
        """Radius of a sphere about the local origin that contains the shape (inf if unbounded)."""
        lo, hi = self.local_box()
        return float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Intersect rays ``o + t d`` given in the local frame.

        Args:
            o: (3,) ray origin (shared by all rays).
            d: (N, 3) ray directions (not normalised).

        Returns:
            t: (N,) ray parameter of the first hit beyond NEAR, inf for a miss.
            face: (N,) int8 face id (meaning per shape).
        """
        raise NotImplementedError

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (N, 3) (unit, local frame) and uv (N, 2) of local hit points p (N, 3)."""
        raise NotImplementedError

    # --- shared -------------------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """(3,) world position of the local origin."""
        return self.world_T_local[:3, 3]


@dataclass
class Quad(Primitive):
    """Rectangle ``|x| <= half[0], |y| <= half[1]`` in the local z = 0 plane (inf: unbounded)."""

    half: tuple[float, float] = (1.0, 1.0)

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.array([self.half[0], self.half[1], 0.0])
        return -h, h

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        x = o[0] + t * d[:, 0]
        y = o[1] + t * d[:, 1]
        ok = (t > NEAR) & (np.abs(x) <= self.half[0]) & (np.abs(y) <= self.half[1])
        return np.where(ok, t, np.inf), np.zeros(d.shape[0], np.int8)

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        return n, p[:, :2]


@dataclass
class Box(Primitive):
    """Axis-aligned box ``|x_i| <= half[i]`` in the local frame. Face = 2*axis + (side > 0)."""

    half: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.asarray(self.half, dtype=np.float64)
        return -h, h

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tnear = np.full(d.shape[0], -np.inf)
        tfar = np.full(d.shape[0], np.inf)
        face = np.zeros(d.shape[0], np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            for ax in range(3):
                h = self.half[ax]
                inv = 1.0 / d[:, ax]
                t1 = (-h - o[ax]) * inv
                t2 = (h - o[ax]) * inv
                lo = np.fmin(t1, t2)
                hi = np.fmax(t1, t2)
                later = lo > tnear
                tnear = np.where(later, lo, tnear)
                # entering through the + face when the ray runs towards -axis
                face = np.where(later, 2 * ax + (d[:, ax] < 0), face).astype(np.int8)
                tfar = np.fmin(tfar, hi)
        ok = (tnear <= tfar) & (tnear > NEAR)
        return np.where(ok, tnear, np.inf), face

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        axis = face // 2
        sign = np.where(face % 2 == 1, 1.0, -1.0)
        n = np.zeros_like(p)
        n[np.arange(p.shape[0]), axis] = sign
        # uv: the two coordinates other than the face axis (offset per face to avoid repeats).
        ua = np.where(axis == 0, 1, 0)
        va = np.where(axis == 2, 1, 2)
        rows = np.arange(p.shape[0])
        uv = np.stack([p[rows, ua] + 3.1 * face, p[rows, va] + 1.7 * face], axis=1)
        return n, uv


@dataclass
class Sphere(Primitive):
    """Sphere of ``radius`` about the local origin."""

    radius: float = 0.5

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.full(3, float(self.radius))
        return -h, h

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.einsum("ij,ij->i", d, d)
        b = 2.0 * (d @ o)
        c = float(o @ o) - self.radius ** 2
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = (-b - sq) / (2.0 * a)
        t1 = (-b + sq) / (2.0 * a)
        t = np.where(t0 > NEAR, t0, t1)
        ok = (disc >= 0) & (t > NEAR)
        return np.where(ok, t, np.inf), np.zeros(d.shape[0], np.int8)

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = p / np.linalg.norm(p, axis=1, keepdims=True)
        r = self.radius
        uv = np.stack([r * np.arctan2(n[:, 1], n[:, 0]), r * np.arccos(np.clip(n[:, 2], -1, 1))], 1)
        return n, uv


@dataclass
class Cylinder(Primitive):
    """Capped cylinder about the local z axis, ``x^2 + y^2 <= radius^2, |z| <= half_length``.

    Face 0 = side, 1 = top cap (+z), 2 = bottom cap.
    """

    radius: float = 0.1
    half_length: float = 1.0

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        h = np.array([self.radius, self.radius, self.half_length], dtype=np.float64)
        return -h, h

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, hl = self.radius, self.half_length
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
        c = o[0] ** 2 + o[1] ** 2 - r * r
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            ts0 = (-b - sq) / (2.0 * a)
            ts1 = (-b + sq) / (2.0 * a)
            best = np.full(d.shape[0], np.inf)
            face = np.zeros(d.shape[0], np.int8)
            for ts in (ts0, ts1):
                z = o[2] + ts * d[:, 2]
                ok = (disc >= 0) & (a > 1e-12) & (ts > NEAR) & (np.abs(z) <= hl) & (ts < best)
                best = np.where(ok, ts, best)
            for fid, zc in ((1, hl), (2, -hl)):
                tc = (zc - o[2]) / d[:, 2]
                x = o[0] + tc * d[:, 0]
                y = o[1] + tc * d[:, 1]
                ok = (tc > NEAR) & (x * x + y * y <= r * r) & (tc < best)
                best = np.where(ok, tc, best)
                face = np.where(ok, fid, face).astype(np.int8)
        return best, face

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        side = face == 0
        n = np.zeros_like(p)
        rad = np.hypot(p[:, 0], p[:, 1])
        safe = np.maximum(rad, 1e-12)
        n[:, 0] = np.where(side, p[:, 0] / safe, 0.0)
        n[:, 1] = np.where(side, p[:, 1] / safe, 0.0)
        n[:, 2] = np.where(side, 0.0, np.where(face == 1, 1.0, -1.0))
        ang = self.radius * np.arctan2(p[:, 1], p[:, 0])
        uv = np.where(side[:, None], np.stack([ang, p[:, 2]], 1),
                      p[:, :2] + np.where(face == 1, 0.0, 5.3)[:, None])
        return n, uv


@dataclass
class HeightField(Primitive):
    """Terrain ``z = h(x, y) = sum_k a_k exp(-|xy - c_k|^2 / (2 s_k^2))`` over a rectangle.

    Intersected by marching through the bounding slab in horizontal steps of a third of the
    narrowest bump's sigma (at most ``max_steps``; rays leave the active set at their first sign
    change) and bisecting that step 10 times, so a returned depth lies on the surface to ~1e-3
    of a step. Rays that enter the slab already below the surface hit its vertical skirt (face 1).

    Attributes:
        half: (hx, hy) extent.
        bumps: (K, 4) rows (cx, cy, sigma, amplitude); amplitudes may be negative.
        max_steps: cap on marching samples per ray.
    """

    half: tuple[float, float] = (1.0, 1.0)
    bumps: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    max_steps: int = 40

    def __post_init__(self) -> None:
        super().__post_init__()
        self.bumps = np.asarray(self.bumps, dtype=np.float64).reshape(-1, 4)
        if np.any(self.bumps[:, 2] <= 0):
            raise InputError("HeightField bump sigmas must be positive")
        # Height bounds: extremes on a grid plus the largest change possible between grid points
        # (slope bound times half a cell diagonal), so the slab is tight yet safe.
        n = 65
        x, y = np.meshgrid(np.linspace(-self.half[0], self.half[0], n), np.linspace(-self.half[1], self.half[1], n))
        z = self.height(x, y)
        slope = float(np.sum(np.abs(self.bumps[:, 3]) / self.bumps[:, 2])) * np.exp(-0.5)
        margin = slope * 0.5 * np.hypot(2 * self.half[0] / (n - 1), 2 * self.half[1] / (n - 1)) + 1e-6
        self._zmax = float(z.max()) + margin
        self._zmin = float(z.min()) - margin

    def local_box(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([-self.half[0], -self.half[1], self._zmin]),
                np.array([self.half[0], self.half[1], self._zmax]))

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height at local (x, y) (any matching shapes; computed in their dtype)."""
        x = np.asarray(x)
        y = np.asarray(y)
        z = np.zeros(np.broadcast(x, y).shape, dtype=np.result_type(x, y))
        for cx, cy, s, a in self.bumps:
            z += a * np.exp(((x - cx) ** 2 + (y - cy) ** 2) * (-0.5 / (s * s)))
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy) at local (x, y)."""
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for cx, cy, s, a in self.bumps:
            e = a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * s * s)) / (s * s)
            gx -= e * (x - cx)
            gy -= e * (y - cy)
        return gx, gy

    def _above(self, o: np.ndarray, t: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Signed height of points o + t d above the surface, (M,)."""
        return o[2] + t * d[:, 2] - self.height(o[0] + t * d[:, 0], o[1] + t * d[:, 1])

    def intersect(self, o: np.ndarray, d: np.ndarray, t_max: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """As Primitive.intersect; ``t_max`` (N,), when given, skips marching beyond it."""
        lo, hi = self.local_box()
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o) / d
            t2 = (hi - o) / d
        tn = np.maximum(np.max(np.fmin(t1, t2), axis=1), NEAR)
        tf = np.min(np.fmax(t1, t2), axis=1)
        if t_max is not None:
            tf = np.minimum(tf, t_max)
        n = d.shape[0]
        t = np.full(n, np.inf)
        face = np.zeros(n, np.int8)
        idx = np.nonzero(tn < tf)[0]
        if idx.size == 0:
            return t, face
        a = tn[idx]
        b = tf[idx]
        dd = d[idx]
        skirt = self._above(o, a, dd) <= 0.0
        t[idx[skirt]] = a[skirt]
        face[idx[skirt]] = 1
        # March the other rays with steps of about a third of the narrowest bump (at most
        # max_steps per ray); a ray leaves the active set at its first crossing or at its end.
        keep = ~skirt
        act = idx[keep]
        a_act = a[keep]
        len_act = b[keep] - a[keep]
        d_act = dd[keep]
        # length of a ray segment per unit of horizontal travel
        horiz = np.hypot(d_act[:, 0], d_act[:, 1]) * len_act
        spacing = 0.33 * float(self.bumps[:, 2].min()) if self.bumps.size else np.inf
        n_steps = np.clip(np.ceil(horiz / spacing), 2, self.max_steps)
        found: list[np.ndarray] = []
        lo_s: list[np.ndarray] = []
        hi_s: list[np.ndarray] = []
        prev = a_act
        for step in range(1, self.max_steps + 1):
            if act.size == 0:
                break
            cur = a_act + len_act * np.minimum(step / n_steps, 1.0)
            hit = self._above(o, cur, d_act) <= 0.0
            done = hit | (step >= n_steps)
            if hit.any():
                found.append(act[hit])
                lo_s.append(prev[hit])
                hi_s.append(cur[hit])
            if done.any():
                live = ~done
                act, a_act, len_act, d_act = act[live], a_act[live], len_act[live], d_act[live]
                n_steps, cur = n_steps[live], cur[live]
            prev = cur
        if found:
            rows = np.concatenate(found)
            lo_t = np.concatenate(lo_s)
            hi_t = np.concatenate(hi_s)
            dk = d[rows]
            for _ in range(10):
                mid = 0.5 * (lo_t + hi_t)
                above = self._above(o, mid, dk) > 0.0
                lo_t = np.where(above, mid, lo_t)
                hi_t = np.where(above, hi_t, mid)
            t[rows] = 0.5 * (lo_t + hi_t)
        return t, face

    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx, gy = self.gradient(p[:, 0], p[:, 1])
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return n, p[:, :2]


@dataclass
class Scene:
    """A list of primitives plus lighting and background.

    Attributes:
        primitives: the shapes.
        sun: (3,) unit vector pointing from the scene towards the light.
        ambient: ambient light level.
        light_color: (3,) RGB intensity of the directional light.
        background: "black" (space), "sky" (gradient above the horizon) or "dark" (studio grey).
        up: (3,) world up, used by the sky background.
    """

    primitives: list[Primitive]
    sun: np.ndarray
    ambient: float = 0.25
    light_color: np.ndarray = field(default_factory=lambda: np.ones(3))
    background: str = "black"
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))


@dataclass(frozen=True)
class ViewLighting:
    """Per-view photometric changes: light direction, exposure gain, sensor noise (sigma, 0-1)."""

    sun: np.ndarray
    gain: float = 1.0
    noise_sigma: float = 0.005


def _window(prim: Primitive, K: np.ndarray, cam_T_world: np.ndarray, hw: tuple[int, int]
            ) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (r0, r1, c0, c1) containing the primitive's projection, or None if unseen.

    Uses the 8 corners of the local bounding box: when all lie in front of the camera, the
    projection of the (convex) box is the convex hull of the projected corners.
    """
    h, w = hw
    lo, hi = prim.local_box()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return 0, h, 0, w
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam_T_local = cam_T_world @ prim.world_T_local
    pc = corners @ cam_T_local[:3, :3].T + cam_T_local[:3, 3]
    if np.all(pc[:, 2] <= NEAR):
        return None
    if np.any(pc[:, 2] <= NEAR):
        return 0, h, 0, w
    uv = pc @ K.T
    u = uv[:, 0] / uv[:, 2]
    v = uv[:, 1] / uv[:, 2]
    c0, c1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, w)
    r0, r1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def camera_rays(K: np.ndarray, world_T_cam: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """World-frame ray directions (H, W, 3) through pixel centres, camera-frame z component 1."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Kinv = np.linalg.inv(K)
    d_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
    d_cam[..., 2] = 1.0
    return d_cam @ world_T_cam[:3, :3].T


def cast(scene: Scene, K: np.ndarray, world_T_cam: np.ndarray, hw: tuple[int, int]
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Find the first hit per pixel.

    Returns:
        depth: (H, W) float64 z-depth, inf where nothing is hit.
        prim_id: (H, W) int32 index into scene.primitives, -1 for background.
        face: (H, W) int8 face id.
        rays: (H, W, 3) world ray directions.
    """
    h, w = hw
    rays = camera_rays(K, world_T_cam, hw)
    cam_T_world = np.linalg.inv(world_T_cam)
    origin = world_T_cam[:3, 3]
    depth = np.full((h, w), np.inf)
    prim_id = np.full((h, w), -1, np.int32)
    face = np.zeros((h, w), np.int8)
    # Marched height fields go last so that what is already hit in front of them bounds the march.
    order = sorted(range(len(scene.primitives)), key=lambda j: isinstance(scene.primitives[j], HeightField))
    for i in order:
        prim = scene.primitives[i]
        win = _window(prim, K, cam_T_world, hw)
        if win is None:
            continue
        r0, r1, c0, c1 = win
        R = prim.world_T_local[:3, :3]
        o_l = R.T @ (origin - prim.world_T_local[:3, 3])
        d_l = rays[r0:r1, c0:c1].reshape(-1, 3) @ R
        sub = depth[r0:r1, c0:c1]
        if isinstance(prim, HeightField):
            t, f = prim.intersect(o_l, d_l, sub.reshape(-1))
        else:
            t, f = prim.intersect(o_l, d_l)
        t = t.reshape(r1 - r0, c1 - c0)
        closer = t < sub
        if not closer.any():
            continue
        sub[closer] = t[closer]
        prim_id[r0:r1, c0:c1][closer] = i
        face[r0:r1, c0:c1][closer] = f.reshape(t.shape)[closer]
    return depth, prim_id, face, rays


def _background(scene: Scene, rays: np.ndarray) -> np.ndarray:
    """Background colour (H, W, 3) in [0, 1]."""
    h, w = rays.shape[:2]
    if scene.background == "black":
        return np.zeros((h, w, 3))
    if scene.background == "dark":
        return np.full((h, w, 3), 0.06)
    up = rays @ scene.up / np.sqrt(np.einsum("...i,...i->...", rays, rays))
    t = np.clip(up, 0.0, 1.0)[..., None]
    horizon = np.array([0.85, 0.88, 0.92])
    zenith = np.array([0.35, 0.55, 0.85])
    return horizon + (zenith - horizon) * np.sqrt(t)


def render_view(scene: Scene, K: np.ndarray, world_T_cam: np.ndarray, hw: tuple[int, int],
                lighting: ViewLighting, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        scene: the scene.
        K: (3, 3) intrinsics at ``hw``.
        world_T_cam: (4, 4) camera optical frame -> world.
        hw: (H, W) image size.
        lighting: per-view light direction, gain and noise.
        rng: generator for the sensor noise.

    Returns:
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth, NaN where no surface is hit.
    """
    K = np.asarray(K, dtype=np.float64)
    world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
    h, w = hw
    depth, prim_id, face, rays = cast(scene, K, world_T_cam, hw)
    hit = prim_id >= 0
    color = _background(scene, rays).reshape(-1, 3)
    pid = prim_id.ravel()
    # Hit pixels grouped by primitive: each primitive shades one contiguous slice.
    hit_idx = np.flatnonzero(pid >= 0)
    order = hit_idx[np.argsort(pid[hit_idx], kind="stable")]
    if order.size:
        origin = world_T_cam[:3, 3]
        sun = np.asarray(lighting.sun, dtype=np.float64)
        sun = sun / np.linalg.norm(sun)
        light = np.asarray(scene.light_color, dtype=np.float64)
        d_all = rays.reshape(-1, 3)[order]
        t_all = depth.ravel()[order]
        f_all = face.ravel()[order]
        view_all = -d_all / np.sqrt(np.einsum("ij,ij->i", d_all, d_all))[:, None]
        counts = np.bincount(pid[order], minlength=len(scene.primitives))
        out = np.empty((order.size, 3))
        start = 0
        for i, count in enumerate(counts):
            if count == 0:
                continue
            sl = slice(start, start + int(count))
            start += int(count)
            prim = scene.primitives[i]
            R = prim.world_T_local[:3, :3]
            p_l = (origin - prim.world_T_local[:3, 3] + t_all[sl, None] * d_all[sl]) @ R
            n_l, uv = prim.surface(p_l, f_all[sl])
            n = n_l @ R.T
            view = view_all[sl]
            flip = np.where(np.einsum("ij,ij->i", n, view) < 0, -1.0, 1.0)  # two-sided surfaces
            n *= flip[:, None]
            albedo = prim.material.texture(uv)
            lam = np.maximum(n @ sun, 0.0)
            half = view + sun[None, :]
            half /= np.maximum(np.sqrt(np.einsum("ij,ij->i", half, half)), 1e-12)[:, None]
            spec = np.maximum(np.einsum("ij,ij->i", n, half), 0.0) ** prim.material.shininess
            spec *= prim.material.specular * (lam > 0)
            out[sl] = albedo * (scene.ambient + lam[:, None] * light[None, :]) + spec[:, None] * light[None, :]
        color[order] = out
    color *= lighting.gain
    if lighting.noise_sigma > 0:
        noise = rng.standard_normal(size=color.shape, dtype=np.float32) * np.float32(lighting.noise_sigma)
        if scene.background == "black":
            noise[pid < 0] = 0.0  # keep the space background exactly black
        color += noise
    image = np.clip(np.rint(color * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)
    depth_out = np.where(hit, depth, np.nan).astype(np.float32)
    return image, depth_out
