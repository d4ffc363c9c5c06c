"""Render the synthetic sample data set: two textured boxes on a textured ground plane.

    python scripts/make_sample_data.py [--out sample_data]

Writes ``images/view00.jpg .. view09.jpg`` (640x480, JPEG quality 90), the ground truth as a
COLMAP text model in ``gt/`` (cameras.txt, images.txt without 2D points, points3D.txt with no
points), ``K.txt`` and ``README.md``. Each planar face is warped by its plane-induced
homography with ``cv2.warpPerspective`` into a 2x supersampled frame and composited with a
per-pixel depth test, then the frame is area-averaged down to 640x480. Deterministic: fixed
seeds, so re-running writes identical files.

Conventions (``sfm_cli``): world-to-camera poses ``x = R X + t``; world z is up; COLMAP pixel
coordinates (centre of the top-left pixel at (0.5, 0.5)).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

WIDTH, HEIGHT, FOCAL = 640, 480, 600.0
K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])
SUPERSAMPLE = 2
NUM_VIEWS = 10
SEED = 2024
JPEG_QUALITY = 90


@dataclass
class Face:
    """A textured rectangle ``origin + a u + b v`` (a, b in [0, 1]) with a constant shading."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray  # (H, W, 3) uint8, BGR
    shade: float


# --- textures -------------------------------------------------------------------------------
def make_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Multi-scale colour noise (cells of 4..128 texels) under random shapes (3..80 texels)
    that are themselves blended with the noise: textured at every scale, no flat areas."""
    noise = np.zeros((height, width, 3), np.float32)
    for cell in (128, 64, 32, 16, 8, 4):
        grid = rng.random((max(2, height // cell), max(2, width // cell), 3)).astype(np.float32)
        noise += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    noise = (noise - noise.min()) / (noise.max() - noise.min()) * 255
    shapes = np.zeros((height, width, 3), np.uint8)
    mask = np.zeros((height, width), np.uint8)
    for _ in range(width * height // 850):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        size = int(3 * (80 / 3) ** rng.random())
        x, y = (int(v) for v in rng.integers(0, (width, height)))
        thick = -1 if rng.random() < 0.7 else int(rng.integers(1, 4))
        kind = int(rng.integers(0, 4))
        pts = (np.array([x, y]) + rng.normal(0, size / 2, (5, 2))).astype(np.int32)
        for layer, value in ((shapes, colour), (mask, 255)):
            if kind == 0:
                cv2.circle(layer, (x, y), size // 2, value, thick, cv2.LINE_AA)
            elif kind == 1:
                cv2.rectangle(layer, (x, y), (x + size, y + size * 2 // 3), value, thick)
            elif kind == 2:
                cv2.fillPoly(layer, [pts], value, cv2.LINE_AA)
            else:
                cv2.line(layer, (x, y), tuple(int(v) for v in pts[0]), value, 2, cv2.LINE_AA)
    alpha = mask[..., None].astype(np.float32) / 255 * 0.7
    return (noise * (1 - alpha) + shapes * alpha).round().astype(np.uint8)


# --- scene ----------------------------------------------------------------------------------
def box_faces(centre: np.ndarray, size: np.ndarray, yaw_deg: float, texel: float,
              tint: tuple[float, float, float], rng: np.random.Generator) -> list[Face]:
    """The top and four sides of a box standing on z = 0 (no bottom: it touches the ground)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    ex, ey, ez = np.array([c, s, 0]) * size[0], np.array([-s, c, 0]) * size[1], np.array(
        [0, 0, size[2]])
    base = np.array([centre[0], centre[1], 0.0]) - ex / 2 - ey / 2
    faces = [(base + ez, ex, ey, 1.0),  # top
             (base, ex, ez, 0.8), (base + ey, ex, ez, 0.6),  # sides along x
             (base, ey, ez, 0.9), (base + ex, ey, ez, 0.7)]  # sides along y
    out = []
    for origin, u, v, shade in faces:
        w, h = (max(64, int(np.linalg.norm(e) / texel)) for e in (u, v))
        tex = (make_texture(w, h, rng) * np.float32(tint)).round().astype(np.uint8)
        out.append(Face(origin, u, v, tex, shade))
    return out


def make_scene(rng: np.random.Generator) -> list[Face]:
    half = 22.0
    ground = Face(np.array([-half, -half, 0.0]), np.array([2 * half, 0, 0]),
                  np.array([0, 2 * half, 0.0]), make_texture(4096, 4096, rng), 0.95)
    return ([ground]
            + box_faces(np.array([0.0, 0.0]), np.array([3.0, 2.4, 1.8]), 25, 0.01,
                        (0.55, 0.8, 1.0), rng)  # BGR: warm
            + box_faces(np.array([-2.0, 2.0]), np.array([1.0, 1.0, 2.4]), -10, 0.01,
                        (1.0, 0.75, 0.5), rng))  # cool


def make_cameras(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, t) world-to-camera of an arc of cameras looking at the boxes."""
    poses = []
    for az in np.linspace(-70, 70, NUM_VIEWS):
        a = np.radians(az)
        centre = np.array([6.5 * np.cos(a), 6.5 * np.sin(a), 5.5 + 0.4 * np.sin(3 * a)])
        target = np.array([0.0, 0.0, 0.6]) + rng.normal(0, 0.15, 3)
        f = (target - centre) / np.linalg.norm(target - centre)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        R = np.stack([r, np.cross(f, r), f])  # rows: x right, y down, z forward
        poses.append((R, -R @ centre))
    return poses


# --- rendering ------------------------------------------------------------------------------
def render(faces: list[Face], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 640x480 BGR image of the scene seen by camera (K, R, t)."""
    S = SUPERSAMPLE
    w, h = WIDTH * S, HEIGHT * S
    Ks = np.diag([S, S, 1.0]) @ K  # exact in COLMAP's pixel convention
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])  # COLMAP -> OpenCV pixels
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.linalg.inv(Ks) @ np.stack([xs.ravel(), ys.ravel(), np.ones(w * h)])
    image = np.zeros((h, w, 3), np.float32)
    zbuf = np.full(h * w, np.inf)
    for face in faces:
        th, tw = face.texture.shape[:2]
        # camera coordinates of the texel whose OpenCV centre is (a, b): A @ (a, b, 1)
        A = np.column_stack([R @ face.u / tw, R @ face.v / th,
                             R @ (face.origin + 0.5 * face.u / tw + 0.5 * face.v / th) + t])
        H = to_cv @ Ks @ A
        warped = cv2.warpPerspective(face.texture, H, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        hom = np.linalg.solve(A, rays)  # texel coordinates (homogeneous); depth = 1 / hom[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b, depth = hom[0] / hom[2], hom[1] / hom[2], 1 / hom[2]
        inside = (hom[2] > 0) & (a >= -0.5) & (a <= tw - 0.5) & (b >= -0.5) & (b <= th - 0.5)
        front = inside & (depth < zbuf)
        zbuf[front] = depth[front]
        image.reshape(-1, 3)[front] = warped.reshape(-1, 3)[front] * face.shade
    if not np.isfinite(zbuf).all():
        raise RuntimeError("the scene does not cover the whole image")
    return cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA).round().clip(
        0, 255).astype(np.uint8)


# --- output ---------------------------------------------------------------------------------
def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to COLMAP's quaternion (w, x, y, z), w >= 0."""
    tr = np.trace(R)
    if tr > 0:
        w = np.sqrt(1 + tr) / 2
        q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                      (R[1, 0] - R[0, 1]) / (4 * w)])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        r = np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / (2 * r)
        q[1 + i], q[1 + j], q[1 + k] = r / 2, (R[j, i] + R[i, j]) / (2 * r), (
            R[k, i] + R[i, k]) / (2 * r)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def num(x: float) -> str:
    return repr(float(x))


def write_gt(folder: Path, names: list[str], poses: list[tuple[np.ndarray, np.ndarray]],
             K: np.ndarray = K, width: int = WIDTH, height: int = HEIGHT) -> None:
    """The poses as a COLMAP text model of one PINHOLE camera ``K`` and no points."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 PINHOLE {width} {height} {num(K[0, 0])} {num(K[1, 1])} {num(K[0, 2])} "
        f"{num(K[1, 2])}\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(names)}, mean observations per image: 0"]
    for i, (name, (R, t)) in enumerate(zip(names, poses, strict=True), start=1):
        q = " ".join(num(v) for v in rotmat_to_quat(R))
        lines += [f"{i} {q} {' '.join(num(v) for v in t)} 1 {name}", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")


README = """# Sample data: two textured boxes on a textured ground plane

A small synthetic scene of our own (no third-party content), for quick runs, tests and docs:
{n} images of {w}x{h} (JPEG quality {q}) from an arc of cameras (azimuth -70..70 degrees,
6.5 m from the centre, about 5.5 m high) looking at two boxes (3.0 x 2.4 x 1.8 m and
1.0 x 1.0 x 2.4 m) on a 44 x 44 m ground plane. The textures are procedural (multi-scale colour
noise and random shapes, seeded): rich in SIFT features.

- `images/view00.jpg .. view{last:02d}.jpg` - the images.
- `K.txt` - the calibration (PINHOLE, f = {f:g}, cx = {cx:g}, cy = {cy:g}), rows on lines.
- `gt/` - the ground-truth poses as a COLMAP text model (world-to-camera, metres, world z up,
  COLMAP pixel convention), no 3D points.

Made by `python scripts/make_sample_data.py` (deterministic: re-running gives identical
files). Each face is warped by its plane-induced homography (`cv2.warpPerspective`) into a
2x supersampled frame, composited with a per-pixel depth test and area-averaged to {w}x{h}.

Checked with pycolmap 4.2.1 (SIFT, exhaustive matching, incremental mapping): all {n} images
register, with rotation errors below 0.03 degrees, with the known K (`python
scripts/bench.py --datasets sample_data`) and self-calibrated (f = 600.03).
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1]
                        / "sample_data")
    out = parser.parse_args().out
    rng = np.random.default_rng(SEED)
    faces = make_scene(rng)
    poses = make_cameras(rng)
    names = [f"view{i:02d}.jpg" for i in range(len(poses))]
    (out / "images").mkdir(parents=True, exist_ok=True)
    for name, (R, t) in zip(names, poses, strict=True):
        cv2.imwrite(str(out / "images" / name), render(faces, R, t),
                    [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    write_gt(out / "gt", names, poses)
    (out / "K.txt").write_text("\n".join(" ".join(num(v) for v in row) for row in K) + "\n")
    (out / "README.md").write_text(README.format(
        n=len(names), w=WIDTH, h=HEIGHT, q=JPEG_QUALITY, last=len(names) - 1, f=FOCAL,
        cx=K[0, 2], cy=K[1, 2]))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {len(names)} images and the ground truth to {out} ({size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
