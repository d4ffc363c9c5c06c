"""Render views of a textured ground plane whose overlaps are known: the synthetic sets of the
pair-selection measurements (scripts/bench_retrieval.py) and tests (tests/test_pairs.py).

    python scripts/make_plane_views.py OUT [--views 80] [--grid] [--width 256 --height 192]

Each view is a pinhole camera above the plane z = 0, looking down with a tilt towards where it
is heading. On the ``ring`` path the centres are on a circle: the last view sees what the first
one sees, so the path is a loop. On the ``grid`` path (``--grid``) they go back and forth along
rows, as an aerial survey, each row overlapping the next: a view overlaps its neighbours in
its own row and in the rows beside it. The plane carries one texture of
make_sample_data.make_texture (random at every scale, so two views share content only where
their footprints on the plane overlap); plane units are texels. Writes
``OUT/images/<path>000.png ...`` and ``OUT/footprints.txt`` (per view its name and the plane
coordinates of its four image corners). Deterministic: fixed seeds.

    views = render_views(Path("out"), 80)           # [View(name, H, footprint)]
    overlap_fraction(views[0].footprint, views[1].footprint)   # 0.8
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_sample_data import make_texture  # noqa: E402

SEED = 2025
FOCAL_FACTOR = 1.0        # focal length as a factor of the image width
TEXELS_PER_PIXEL = 1.25   # plane resolution seen by a view (texture minified: no blur)
STEP_FRACTION = 0.2       # distance between consecutive views / footprint width
ROW_FRACTION = 0.6        # grid: distance between rows / footprint width (across the rows)
TILT_DEG = 15.0


@dataclass
class View:
    name: str
    H: np.ndarray          # (3, 3) plane (texels, x, y) -> image pixels (OpenCV's)
    footprint: np.ndarray  # (4, 2) plane coordinates of the image corners


def _rotation(heading: float, tilt: float, roll: float) -> np.ndarray:
    """World-to-camera rotation of a camera looking down, the image's up towards ``heading``
    (radians in the plane), tilted forward by ``tilt`` and rolled by ``roll``."""
    forward = np.array([np.cos(heading), np.sin(heading), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = -forward
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    ct, st = np.cos(tilt), np.sin(tilt)
    tilt_x = np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]])
    cr, sr = np.cos(roll), np.sin(roll)
    roll_z = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return roll_z @ tilt_x @ R


def _view(name: str, position: np.ndarray, heading: float, width: int, height: int,
          rng: np.random.Generator, wave: float = 0.0, jitter: float = 0.05) -> View:
    """The view of a camera above ``position`` (plane coordinates) heading to ``heading``, its
    altitude ``1 + wave`` times the nominal one, jittered, as are its tilt and roll."""
    f = FOCAL_FACTOR * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    altitude = f * TEXELS_PER_PIXEL * (1 + wave + rng.normal(0, jitter))
    C = np.array([position[0], position[1], altitude])
    R = _rotation(heading + rng.normal(0, 0.1), np.radians(TILT_DEG + rng.normal(0, 3)),
                  rng.normal(0, 0.05))
    H = K @ np.column_stack([R[:, 0], R[:, 1], -R @ C])
    H /= H[2, 2]
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    return View(name, H, cv2.perspectiveTransform(corners[None], np.linalg.inv(H))[0])


def ring_views(n: int, width: int, height: int, rng: np.random.Generator
               ) -> tuple[list[View], tuple[int, int]]:
    """``n`` views on a circle, and the (width, height) of the texture they need."""
    footprint = width * TEXELS_PER_PIXEL
    radius = n * STEP_FRACTION * footprint / (2 * np.pi)
    side = int(2 * (radius + 1.5 * footprint))
    centre = np.array([side / 2, side / 2])
    views = [_view(f"ring{i:03d}.png", centre + radius * np.array([np.cos(a), np.sin(a)]),
                   a + np.pi / 2, width, height, rng, wave=0.15 * np.sin(3 * a), jitter=0.03)
             for i, a in enumerate(2 * np.pi * np.arange(n) / n)]
    return views, (side, side)


def grid_views(n: int, width: int, height: int, rng: np.random.Generator
               ) -> tuple[list[View], tuple[int, int]]:
    """``n`` views back and forth along rows (the image's up along the row, so its height lies
    along the row and its width across), the rows about as long as the grid is wide, and the
    (width, height) of the texture they need."""
    step = STEP_FRACTION * height * TEXELS_PER_PIXEL
    row_step = ROW_FRACTION * width * TEXELS_PER_PIXEL
    per_row = max(1, int(np.ceil(np.sqrt(n * row_step / step))))
    rows = int(np.ceil(n / per_row))
    margin = 1.5 * width * TEXELS_PER_PIXEL
    size = (int(2 * margin + per_row * step), int(2 * margin + rows * row_step))
    views = []
    for i in range(n):
        row, col = divmod(i, per_row)
        forward = row % 2 == 0
        x = margin + step * (col if forward else per_row - 1 - col)
        views.append(_view(f"grid{i:03d}.png", np.array([x, margin + row * row_step]),
                           0.0 if forward else np.pi, width, height, rng))
    return views, size


def overlap_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """The area shared by two convex footprints over the smaller one's area."""
    area, _ = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    smaller = min(cv2.contourArea(a.astype(np.float32)), cv2.contourArea(b.astype(np.float32)))
    return float(area) / smaller if smaller > 0 else 0.0


def render_views(out: Path, n: int = 80, path: str = "ring", width: int = 256,
                 height: int = 192, seed: int = SEED) -> list[View]:
    """Write the ``n`` views of ``path`` (ring or grid) into ``out/images`` and their
    footprints; return the views."""
    rng = np.random.default_rng(seed)
    views, (tw, th) = (ring_views if path == "ring" else grid_views)(n, width, height, rng)
    texture = make_texture(tw, th, rng)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for view in views:
        image = cv2.warpPerspective(texture, view.H, (width, height), flags=cv2.INTER_AREA,
                                    borderMode=cv2.BORDER_REFLECT)
        noise = rng.normal(0, 2.0, image.shape)
        cv2.imwrite(str(out / "images" / view.name),
                    (image + noise).round().clip(0, 255).astype(np.uint8))
    lines = [f"{v.name} " + " ".join(f"{c:.2f}" for c in v.footprint.ravel()) for v in views]
    (out / "footprints.txt").write_text("\n".join(lines) + "\n")
    return views


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--views", type=int, default=80)
    parser.add_argument("--grid", action="store_true", help="rows of an aerial survey")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=192)
    args = parser.parse_args()
    views = render_views(args.out, args.views, "grid" if args.grid else "ring", args.width,
                         args.height)
    print(f"wrote {len(views)} views to {args.out / 'images'}")


if __name__ == "__main__":
    main()
