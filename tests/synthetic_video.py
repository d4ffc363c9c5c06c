"""A small synthetic sequence for the video tests: a camera sliding past a textured box on a
textured ground plane, rendered at 320x240 with a known K and known poses (world-to-camera,
``x = R X + t``, COLMAP pixel convention), small motion between frames.

    frames, poses = render_sequence(20)       # BGR uint8 frames, [(R, t)]
    frames, poses = render_loop(90)           # a camera going round a room, back to its start
    frames, poses = render_loop(160, laps=2, drift=0.2)   # twice, the second lap farther
    write_frames(folder, frames)              # 000000.png, ...
    write_video(path, frames)                 # mp4v through cv2.VideoWriter (or codec="FFV1")
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

WIDTH, HEIGHT, FOCAL = 320, 240, 300.0
K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])
SUPERSAMPLE = 1


def texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Colour noise at several scales with random discs: corners at every scale."""
    noise = np.zeros((height, width, 3), np.float32)
    for cell in (64, 16, 4):
        grid = rng.random((max(2, height // cell), max(2, width // cell), 3)).astype(np.float32)
        noise += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    img = ((noise - noise.min()) / (noise.max() - noise.min()) * 255).astype(np.uint8)
    for _ in range(width * height // 1500):
        centre = tuple(int(v) for v in rng.integers(0, (width, height)))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.circle(img, centre, int(rng.integers(2, 12)), colour, -1, cv2.LINE_AA)
    return img


def scene(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray]]:
    """Faces (origin, u, v, texture): the ground and the visible sides of a box."""
    faces = [(np.array([-10.0, -10.0, 0.0]), np.array([20.0, 0, 0]), np.array([0, 20.0, 0]),
              texture(768, 768, rng))]
    size = np.array([2.0, 2.0, 1.5])
    base = np.array([-1.0, -1.0, 0.0])
    ex, ey, ez = np.array([size[0], 0, 0]), np.array([0, size[1], 0]), np.array([0, 0, size[2]])
    for origin, u, v in ((base + ez, ex, ey), (base, ex, ez), (base, ey, ez),
                         (base + ex, ey, ez), (base + ey, ex, ez)):
        faces.append((origin, u, v, texture(256, 256, rng)))
    return faces


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = (target - centre) / np.linalg.norm(target - centre)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])
    return R, -R @ centre


def poses(n: int, step: float = 0.08) -> list[tuple[np.ndarray, np.ndarray]]:
    """A camera 6 m from the box, 3.5 m high, sliding sideways by ``step`` m per frame."""
    out = []
    for k in range(n):
        s = (k - (n - 1) / 2) * step
        centre = np.array([-6.0, s * 1.0, 3.5 + 0.1 * np.sin(k / 3)])
        out.append(look_at(centre, np.array([0.0, 0.3 * s, 0.5])))
    return out


def render(faces, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The BGR frame of camera (K, R, t), faces composited by a per-pixel depth test."""
    S = SUPERSAMPLE
    w, h = WIDTH * S, HEIGHT * S
    Ks = np.diag([S, S, 1.0]) @ K
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]])
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.linalg.inv(Ks) @ np.stack([xs.ravel(), ys.ravel(), np.ones(w * h)])
    image = np.zeros((h * w, 3), np.float32)
    zbuf = np.full(h * w, np.inf)
    for origin, u, v, tex in faces:
        th, tw = tex.shape[:2]
        A = np.column_stack([R @ u / tw, R @ v / th, R @ (origin + 0.5 * u / tw + 0.5 * v / th)
                             + t])
        warped = cv2.warpPerspective(tex, to_cv @ Ks @ A, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)
        hom = np.linalg.solve(A, rays)
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b, depth = hom[0] / hom[2], hom[1] / hom[2], 1 / hom[2]
        inside = (hom[2] > 0) & (a >= -0.5) & (a <= tw - 0.5) & (b >= -0.5) & (b <= th - 0.5)
        front = inside & (depth < zbuf)
        zbuf[front] = depth[front]
        image[front] = warped[front]
    image = image.reshape(h, w, 3)
    return cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA).round().clip(
        0, 255).astype(np.uint8)


def render_sequence(n: int = 20, seed: int = 7, step: float = 0.08
                    ) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    faces = scene(np.random.default_rng(seed))
    cams = poses(n, step)
    return [render(faces, R, t) for R, t in cams], cams


def room(rng: np.random.Generator, half_side: float = 6.0, height: float = 3.0
         ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The faces of a square room: four textured walls and the floor."""
    corners = [np.array([x, y, 0.0]) * half_side for x, y in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    faces = [(a, b - a, np.array([0, 0, height]), texture(1024, 256, rng))
             for a, b in zip(corners, corners[1:] + corners[:1])]
    faces.append((corners[0], corners[1] - corners[0], corners[3] - corners[0],
                  texture(768, 768, rng)))
    return faces


def circle_poses(n: int, radius: float = 1.5, height: float = 1.5, laps: int = 1,
                 drift: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """A camera going ``laps`` times round a circle, looking outwards (slightly down): its
    last frames see what its first ones saw, and nothing in between does. ``drift``: m it
    moves outwards and up over all the laps, so a later lap sees an earlier one's views from
    a little farther."""
    out = []
    for k in range(n):
        a = 2 * np.pi * laps * k / n
        r, z = radius + drift * k / n, height + drift * k / n
        centre = np.array([r * np.cos(a), r * np.sin(a), z])
        out.append(look_at(centre, centre + np.array([np.cos(a), np.sin(a), -0.15])))
    return out


def render_loop(n: int = 90, seed: int = 3, laps: int = 1, drift: float = 0.0
                ) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    faces = room(np.random.default_rng(seed))
    cams = circle_poses(n, laps=laps, drift=drift)
    return [render(faces, R, t) for R, t in cams], cams


def write_frames(folder: Path, frames: list[np.ndarray]) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"{k:06d}.png" for k in range(len(frames))]
    for name, frame in zip(names, frames):
        cv2.imwrite(str(folder / name), frame)
    return names


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0,
                codec: str = "mp4v") -> Path:
    """mp4v is lossy (OpenCV's writer has no quality setting for it); FFV1 is lossless."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps,
                             (frames[0].shape[1], frames[0].shape[0]))
    assert writer.isOpened(), f"OpenCV cannot write {codec}"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def write_k(path: Path) -> Path:
    path.write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in K) + "\n")
    return path
