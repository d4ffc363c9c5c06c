"""Render the scale benchmark's scene: a ring street of textured buildings, walked by N cameras.

    python scripts/make_street_views.py OUT --views 200 [--width 1024 --height 768]

The cameras stand on a circle (1.6 m high, 1.5 m apart along it, so the circle grows with N)
and look outwards, jittered in yaw, pitch and roll, at a row of buildings 7-12 m away: boxes of
random width, height and setback (their fronts and the sides between setbacks are seen), with
pillars in the street before them and a tiled ground. Every face has its own texture of
make_sample_data.make_texture, seeded by the face: no two walls look alike, so a view
shares content only with the views that see the same place, about a dozen on each side.

Writes ``OUT/images/street0000.jpg ...``, the ground truth as a COLMAP text model in
``OUT/gt/`` (PINHOLE, no points; make_sample_data.write_gt), ``OUT/K.txt``,
``OUT/overlaps.txt`` (``name_i name_j share`` for every pair sharing content: the share of a
grid of i's pixels, back-projected by their depth, that j sees unoccluded) and, last,
``OUT/scene.json`` (the parameters; present means complete). Deterministic: the layout is seeded
by (seed, N), each texture by (seed, face), each image's noise by (seed, view).

Each face is warped by its plane-induced homography (``cv2.warpPerspective``) into only the
rectangle its clipped outline covers in a 2x supersampled frame and composited by an inverse
depth buffer, which is linear in the pixel coordinates for a plane; the frame is then
area-averaged down. The sky (no face) is a plain gradient, without features.

Conventions (``sfm_cli``): world-to-camera ``x = R X + t``; world z up; COLMAP pixel
coordinates (centre of the top-left pixel at (0.5, 0.5)).

    scene = make_street(200)                     # faces and camera poses
    image, inv_depth = render_view(scene, 0)     # BGR uint8, inverse depth (0: sky)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_sample_data import make_texture, num, write_gt  # noqa: E402

SEED = 2026
WIDTH, HEIGHT = 1024, 768
FOCAL_FACTOR = 0.78          # focal length / image width: a 65 degree horizontal field of view
SUPERSAMPLE = 2
STEP = 1.5                   # metres between consecutive cameras along the circle
EYE_HEIGHT = 1.6
SETBACK = (7.0, 12.0)        # distance of the building fronts from the camera circle, metres
BUILDING_WIDTH = (6.0, 14.0)
BUILDING_HEIGHT = (6.0, 18.0)
BUILDING_DEPTH = 6.0
PILLAR_SPACING = 6.0         # metres of street per pillar, on average
WALL_TEXEL = 0.015           # metres per texel: about a pixel at 10 m
GROUND_TEXEL = 0.02
GROUND_TILE = 12.0
VIEW_DISTANCE = 45.0         # faces farther than this from a camera are not drawn (hidden)
SAMPLE_GRID = (16, 12)       # pixels per view whose 3D points make overlaps.txt
JPEG_QUALITY = 92
TEXTURE_CACHE = 48           # textures kept; views are rendered in order along the street


@dataclass
class Face:
    """A one-sided textured rectangle ``origin + a u + b v`` (a, b in [0, 1]), seen from the side
    its ``normal`` points to; its texture is made on first use from its ``key``."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    key: int                     # seeds the texture
    texel: float
    tint: tuple[float, float, float]
    shade: float


@dataclass
class Street:
    faces: list[Face]
    poses: list[tuple[np.ndarray, np.ndarray]]   # world-to-camera (R, t) per view
    K: np.ndarray                                # 3x3, COLMAP pixel convention
    width: int
    height: int
    seed: int
    radius: float
    _textures: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _layout: tuple[np.ndarray, ...] | None = field(default=None, repr=False)

    def layout(self) -> tuple[np.ndarray, ...]:
        """The faces' origins, middles, half diagonals and normals as arrays (for culling)."""
        if self._layout is None:
            o = np.array([f.origin for f in self.faces])
            d = np.array([f.u + f.v for f in self.faces])
            self._layout = (o, o + d / 2, np.linalg.norm(d, axis=1) / 2,
                            np.array([f.normal for f in self.faces]))
        return self._layout

    def texture(self, face: Face) -> np.ndarray:
        """The face's BGRA texture (alpha 255: it marks the face's pixels once warped)."""
        if face.key in self._textures:
            self._textures.move_to_end(face.key)
            return self._textures[face.key]
        rng = np.random.default_rng([self.seed, face.key])
        w, h = (max(32, int(round(np.linalg.norm(e) / face.texel))) for e in (face.u, face.v))
        rgb = make_texture(w, h, rng).astype(np.float32) * np.float32(face.tint) * face.shade
        tex = np.dstack([rgb.round().clip(0, 255).astype(np.uint8),
                         np.full((h, w), 255, np.uint8)])
        self._textures[face.key] = tex
        if len(self._textures) > TEXTURE_CACHE:
            self._textures.popitem(last=False)
        return tex


# --- the scene ------------------------------------------------------------------------------
def _polar(angle: float, radius: float, z: float = 0.0) -> np.ndarray:
    return np.array([radius * np.cos(angle), radius * np.sin(angle), z])


def _box(base: np.ndarray, ex: np.ndarray, ey: np.ndarray, height: float, sides: str,
         key: int, texel: float, tint: tuple[float, float, float]) -> list[Face]:
    """The faces ``sides`` (f front, b back, l left, r right, t top) of the box on ``base``
    spanned by the horizontal edges ``ex`` (front, left to right) and ``ey`` (front to back)."""
    ez = np.array([0.0, 0.0, height])
    nx, ny = ex / np.linalg.norm(ex), ey / np.linalg.norm(ey)
    table = {"f": (base, ex, ez, -ny, 0.9), "b": (base + ey, ex, ez, ny, 0.7),
             "l": (base, ey, ez, -nx, 0.75), "r": (base + ex, ey, ez, nx, 0.8),
             "t": (base + ez, ex, ey, np.array([0.0, 0.0, 1.0]), 1.0)}
    return [Face(o, u, v, n, key * 8 + i, texel, tint, shade)
            for i, (o, u, v, n, shade) in enumerate(table[s] for s in sides)]


def make_street(n: int, width: int = WIDTH, height: int = HEIGHT, seed: int = SEED) -> Street:
    """The scene for ``n`` views: the camera circle's circumference is ``n * STEP``."""
    rng = np.random.default_rng([seed, n])
    radius = n * STEP / (2 * np.pi)
    faces: list[Face] = []
    key = 1
    # Buildings around the circle: the front of each is the chord of its arc, its sides are
    # radial, so that neighbours meet without a gap whatever their setbacks.
    angle = 0.0
    while angle < 2 * np.pi - 1e-9:
        r = radius + rng.uniform(*SETBACK)
        span = min(rng.uniform(*BUILDING_WIDTH) / r, 2 * np.pi - angle)
        if 2 * np.pi - angle - span < BUILDING_WIDTH[0] / r:  # no sliver at the end
            span = 2 * np.pi - angle
        a0, a1 = angle, angle + span
        ez = np.array([0.0, 0.0, rng.uniform(*BUILDING_HEIGHT)])
        tint = tuple(rng.uniform(0.6, 1.0, 3))
        left, right = _polar(a0, r), _polar(a1, r)
        for k, (origin, u, normal, shade) in enumerate((
                (left, right - left, -_polar((a0 + a1) / 2, 1.0), 0.9),
                (left, _polar(a0, BUILDING_DEPTH), -_polar(a0 + np.pi / 2, 1.0), 0.75),
                (right, _polar(a1, BUILDING_DEPTH), _polar(a1 + np.pi / 2, 1.0), 0.8))):
            faces.append(Face(origin, u, ez, normal, key * 8 + k, WALL_TEXEL, tint, shade))
        key += 1
        angle = a1
    # Pillars in the street, between the cameras and the fronts.
    for _ in range(int(2 * np.pi * (radius + 5) / PILLAR_SPACING)):
        a, r = rng.uniform(0, 2 * np.pi), radius + rng.uniform(2.5, 5.0)
        side = rng.uniform(0.4, 1.2)
        tangent, outward = _polar(a + np.pi / 2, 1.0), _polar(a, 1.0)
        base = _polar(a, r) - side / 2 * (tangent + outward)
        faces += _box(base, side * tangent, side * outward, rng.uniform(0.8, 3.0), "fblrt", key,
                      WALL_TEXEL, tuple(rng.uniform(0.6, 1.0, 3)))
        key += 1
    # Ground tiles covering the ring from just behind the cameras to the farthest fronts.
    inner, outer = max(0.0, radius - 5), radius + SETBACK[1] + 1
    count = int(np.ceil(outer / GROUND_TILE))
    for i in range(-count, count):
        for j in range(-count, count):
            corners = GROUND_TILE * np.array([[i, j], [i + 1, j], [i, j + 1], [i + 1, j + 1]])
            dist = np.linalg.norm(corners, axis=1)
            nearest = np.linalg.norm(np.clip([0.0, 0.0], corners.min(0), corners.max(0)))
            if dist.max() < inner or nearest > outer:
                continue
            faces.append(Face(np.array([i * GROUND_TILE, j * GROUND_TILE, 0.0]),
                              np.array([GROUND_TILE, 0, 0]), np.array([0, GROUND_TILE, 0]),
                              np.array([0.0, 0.0, 1.0]), key * 8, GROUND_TEXEL,
                              (0.85, 0.9, 0.95), 0.95))
            key += 1
    f = FOCAL_FACTOR * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        centre = _polar(a, radius, EYE_HEIGHT + rng.normal(0, 0.05))
        yaw, pitch, roll = np.radians(rng.normal(0, 6)), np.radians(5 + rng.normal(0, 2)), \
            np.radians(rng.normal(0, 1))
        poses.append(_pose(centre, a + yaw, pitch, roll))
    return Street(faces, poses, K, width, height, seed, radius)


def _pose(centre: np.ndarray, heading: float, pitch: float, roll: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at ``centre`` looking towards ``heading`` (radians in
    the ground plane), ``pitch`` up, rolled by ``roll``."""
    forward = np.array([np.cos(heading) * np.cos(pitch), np.sin(heading) * np.cos(pitch),
                        np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])  # rows: x right, y down, z forward
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    return R, -R @ centre


# --- rendering ------------------------------------------------------------------------------
def _outline(face: Face, R: np.ndarray, t: np.ndarray, near: float = 0.05) -> np.ndarray:
    """The face's corners in camera coordinates, clipped to z >= near (Sutherland-Hodgman)."""
    corners = np.array([face.origin, face.origin + face.u, face.origin + face.u + face.v,
                        face.origin + face.v]) @ R.T + t
    out = []
    for k in range(4):
        p, q = corners[k], corners[(k + 1) % 4]
        if p[2] >= near:
            out.append(p)
        if (p[2] >= near) != (q[2] >= near):
            out.append(p + (q - p) * (near - p[2]) / (q[2] - p[2]))
    return np.array(out).reshape(-1, 3)


def visible_faces(scene: Street, view: int) -> list[Face]:
    """The faces near the camera that turn their front to it."""
    R, t = scene.poses[view]
    centre = -R.T @ t
    origin, middle, reach, normal = scene.layout()
    near = np.linalg.norm(middle - centre, axis=1) < VIEW_DISTANCE + reach
    facing = np.einsum("fa,fa->f", centre - origin, normal) > 0.01  # 1 cm: not edge-on
    return [scene.faces[k] for k in np.flatnonzero(near & facing)]


def render_view(scene: Street, view: int) -> tuple[np.ndarray, np.ndarray]:
    """The BGR image of view ``view`` and its inverse depth (1 / z, 0 where sky), both at the
    image's size."""
    R, t = scene.poses[view]
    S = SUPERSAMPLE
    w, h = scene.width * S, scene.height * S
    Ks = np.diag([S, S, 1.0]) @ scene.K                   # exact in COLMAP's pixel convention
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])  # COLMAP -> OpenCV pixels
    Ks_inv = np.linalg.inv(Ks)
    image = np.zeros((h, w, 3), np.uint8)
    inv_depth = np.zeros((h, w), np.float32)
    for face in visible_faces(scene, view):
        outline = _outline(face, R, t)
        if len(outline) < 3:
            continue
        px = (outline @ (to_cv @ Ks).T)
        px = px[:, :2] / px[:, 2:]
        x0, y0 = np.maximum(np.floor(px.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(px.max(0)).astype(int) + 2, (w, h))
        if x0 >= x1 or y0 >= y1:
            continue
        tex = scene.texture(face)
        th, tw = tex.shape[:2]
        # camera coordinates of the texel whose OpenCV centre is (a, b): A @ (a, b, 1)
        A = np.column_stack([R @ face.u / tw, R @ face.v / th,
                             R @ (face.origin + 0.5 * face.u / tw + 0.5 * face.v / th) + t])
        # The inverse homography (OpenCV pixel -> texel) as remap's maps: warpPerspective
        # crashes on faces seen edge-on, whose maps reach huge values; clipped here.
        Hi = (np.linalg.inv(to_cv @ Ks @ A)).astype(np.float32)
        xs = np.arange(x0, x1, dtype=np.float32)[None, :]
        ys = np.arange(y0, y1, dtype=np.float32)[:, None]
        hom = [Hi[k, 0] * xs + (Hi[k, 1] * ys + Hi[k, 2]) for k in range(3)]
        ahead = hom[2] > 1e-9
        scale = 1 / np.where(ahead, hom[2], 1)
        maps = [np.where(ahead, hom[k] * scale, -8).clip(-8, size + 8)  # -8: outside
                for k, size in ((0, tw), (1, th))]
        warped = cv2.remap(tex, maps[0], maps[1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT)
        # The plane n.X = d in camera coordinates: along the ray X = z Ks^-1 (x, y, 1) its
        # inverse depth is n.Ks^-1 (x, y, 1) / d, linear in the (COLMAP) pixel coordinates.
        n_cam = R @ face.normal
        coef = (n_cam @ Ks_inv) / (n_cam @ (R @ face.origin + t))
        inv = (coef[0] * (xs + 0.5) + (coef[1] * (ys + 0.5) + coef[2])).astype(np.float32)
        region = inv_depth[y0:y1, x0:x1]
        front = (warped[..., 3] > 127) & (inv > region)
        np.copyto(region, inv, where=front)
        np.copyto(image[y0:y1, x0:x1], warped[..., :3], where=front[..., None])
    sky = inv_depth == 0
    if sky.any():  # a plain gradient: no features where there is nothing
        level = np.linspace(235, 190, h, dtype=np.float32)[:, None, None]
        gradient = (level * np.float32([1.0, 0.93, 0.85])).astype(np.uint8)
        np.copyto(image, np.broadcast_to(gradient, (h, w, 3)), where=sky[..., None])
    small = cv2.resize(image, (scene.width, scene.height), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng([scene.seed, 1 << 20, view])
    noise = rng.standard_normal(small.shape, dtype=np.float32) * np.float32(1.5)
    noisy = (small + noise).round().clip(0, 255).astype(np.uint8)
    # The depth of a pixel is that of its supersample's nearest face (not averaged across edges).
    return noisy, inv_depth[S // 2::S, S // 2::S].copy()


# --- overlaps -------------------------------------------------------------------------------
def sample_points(scene: Street, view: int, inv_depth: np.ndarray) -> np.ndarray:
    """World points of a grid of the view's pixels (NaN rows where sky)."""
    R, t = scene.poses[view]
    gx, gy = SAMPLE_GRID
    xs = ((np.arange(gx) + 0.5) * scene.width / gx).astype(int)
    ys = ((np.arange(gy) + 0.5) * scene.height / gy).astype(int)
    X, Y = np.meshgrid(xs, ys)
    w = inv_depth[Y.ravel(), X.ravel()].astype(np.float64)
    pix = np.stack([X.ravel() + 0.5, Y.ravel() + 0.5, np.ones(X.size)])
    with np.errstate(divide="ignore"):
        cam = (np.linalg.inv(scene.K) @ pix) / np.where(w > 0, w, np.nan)
    return (cam.T - t) @ R  # R^T (x - t), row-wise


def overlaps(scene: Street, points: np.ndarray, inv_depths: np.ndarray, min_share: float = 0.02
             ) -> dict[tuple[int, int], float]:
    """``{(i, j): share}`` (i < j): the larger of the share of i's sample points that j sees
    and the reverse, where j "sees" a point that projects into it in front of what j's depth
    map holds there (5% tolerance); pairs below ``min_share`` are left out."""
    n = len(scene.poses)
    Rs = np.array([R for R, _ in scene.poses])
    ts = np.array([t for _, t in scene.poses])
    seen = np.zeros((n, n))
    for i in range(n):
        P = points[i][np.isfinite(points[i]).all(axis=1)]
        if len(P) == 0:
            continue
        cam = np.einsum("jab,pb->jpa", Rs, P) + ts[:, None, :]          # (n, p, 3)
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = scene.K[0, 0] * cam[..., 0] / z + scene.K[0, 2]
            v = scene.K[1, 1] * cam[..., 1] / z + scene.K[1, 2]
        inside = (z > 0.1) & (u >= 0) & (u < scene.width) & (v >= 0) & (v < scene.height)
        jj, pp = np.nonzero(inside)
        held = inv_depths[jj, v[jj, pp].astype(int), u[jj, pp].astype(int)]
        unoccluded = 1 / z[jj, pp] >= held / 1.05
        seen[i] = np.bincount(jj[unoccluded], minlength=n) / len(P)
    share = np.maximum(seen, seen.T)
    return {(i, j): float(share[i, j]) for i in range(n) for j in range(i + 1, n)
            if share[i, j] >= min_share}


# --- output ---------------------------------------------------------------------------------
def render_street(out: Path, n: int, width: int = WIDTH, height: int = HEIGHT, seed: int = SEED,
                  ext: str = "jpg") -> dict:
    """Write the ``n`` views, ground truth and overlaps into ``out`` (kept if ``scene.json``
    says they are there with the same parameters); return the parameters."""
    params = {"views": n, "width": width, "height": height, "seed": seed, "ext": ext,
              "step_m": STEP, "supersample": SUPERSAMPLE}
    marker = out / "scene.json"
    if marker.is_file():
        old = json.loads(marker.read_text())
        if {k: old.get(k) for k in params} == params:
            return old
        marker.unlink()
    scene = make_street(n, width, height, seed)
    names = [f"street{i:04d}.{ext}" for i in range(n)]
    (out / "images").mkdir(parents=True, exist_ok=True)
    small = (max(1, width // 16), max(1, height // 16))  # the depth maps kept for overlaps
    points, depths = [], np.zeros((n, small[1], small[0]), np.float32)
    start, cpu = time.perf_counter(), time.process_time()
    for i, name in enumerate(names):
        image, inv_depth = render_view(scene, i)
        params_jpeg = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if ext == "jpg" else []
        cv2.imwrite(str(out / "images" / name), image, params_jpeg)
        points.append(sample_points(scene, i, inv_depth))
        # the nearest surface of each cell: the largest inverse depth
        cy, cx = height // small[1], width // small[0]
        depths[i] = inv_depth[:small[1] * cy, :small[0] * cx].reshape(
            small[1], cy, small[0], cx).max(axis=(1, 3))
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    write_gt(out / "gt", names, scene.poses, scene.K, width, height)
    (out / "K.txt").write_text("\n".join(" ".join(num(v) for v in row) for row in scene.K)
                               + "\n")
    shared = overlaps(_coarse(scene, small), np.array(points), depths)
    (out / "overlaps.txt").write_text("".join(f"{names[i]} {names[j]} {s:.3f}\n"
                                              for (i, j), s in sorted(shared.items())))
    params.update(radius_m=scene.radius, faces=len(scene.faces),
                  render_s_per_view=seconds / n, render_cpu_s_per_view=cpu / n,
                  overlapping_pairs=len(shared),
                  camera_params=",".join(num(v) for v in (scene.K[0, 0], scene.K[1, 1],
                                                          scene.K[0, 2], scene.K[1, 2])))
    marker.write_text(json.dumps(params, indent=1) + "\n")
    return params


def _coarse(scene: Street, size: tuple[int, int]) -> Street:
    """The scene's cameras with K scaled to the (coarse) depth maps' size."""
    scale = np.diag([size[0] / scene.width, size[1] / scene.height, 1.0])
    return Street([], scene.poses, scale @ scene.K, size[0], size[1], scene.seed, scene.radius)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="folder to write (outside the repository)")
    parser.add_argument("--views", type=int, default=200)
    parser.add_argument("--width", type=int, default=WIDTH)
    parser.add_argument("--height", type=int, default=HEIGHT)
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--png", action="store_true", help="PNG instead of JPEG")
    args = parser.parse_args()
    params = render_street(args.out, args.views, args.width, args.height, args.seed,
                           "png" if args.png else "jpg")
    print(f"{args.views} views in {args.out}: {params['render_s_per_view']:.3f} s per view "
          f"({params['render_cpu_s_per_view']:.3f} CPU s), {params['overlapping_pairs']} "
          f"overlapping pairs")


if __name__ == "__main__":
    main()
