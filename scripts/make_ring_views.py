"""Render a loop of views of a textured ground plane whose overlaps are known: the synthetic set
of the pair-selection measurements (scripts/bench_retrieval.py) and tests (tests/test_pairs.py).

    python scripts/make_ring_views.py OUT [--views 80] [--width 256 --height 192]

Each view is a pinhole camera above the plane z = 0, looking down with a tilt towards where it
is heading, its centre on a circle: the last view sees what the first one sees, so the path is
a loop. The plane carries one texture of make_sample_data.make_texture (random at every scale,
so two views share content only where their footprints on the plane overlap); plane units are
texels. Writes ``OUT/images/ring000.png ...`` and ``OUT/footprints.txt`` (per view its name and
the plane coordinates of its four image corners). Deterministic: fixed seeds.

    views = render_ring(Path("out"), 80)           # [View(name, H, footprint)]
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


def ring_views(n: int, width: int, height: int, rng: np.random.Generator
               ) -> tuple[list[View], int]:
    """``n`` views on a circle (and the side of the square texture they need)."""
    f = FOCAL_FACTOR * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    altitude = f * TEXELS_PER_PIXEL
    footprint_width = width * TEXELS_PER_PIXEL
    radius = n * STEP_FRACTION * footprint_width / (2 * np.pi)
    side = int(2 * (radius + 1.5 * footprint_width))
    centre = np.array([side / 2, side / 2])
    views = []
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    for i in range(n):
        a = 2 * np.pi * i / n
        C = np.array([*(centre + radius * np.array([np.cos(a), np.sin(a)])),
                      altitude * (1 + 0.15 * np.sin(3 * a) + rng.normal(0, 0.03))])
        R = _rotation(a + np.pi / 2 + rng.normal(0, 0.1),
                      np.radians(TILT_DEG + rng.normal(0, 3)), rng.normal(0, 0.05))
        H = K @ np.column_stack([R[:, 0], R[:, 1], -R @ C])
        H /= H[2, 2]
        plane = cv2.perspectiveTransform(corners[None], np.linalg.inv(H))[0]
        views.append(View(f"ring{i:03d}.png", H, plane))
    return views, side


def overlap_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """The area shared by two convex footprints over the smaller one's area."""
    area, _ = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    smaller = min(cv2.contourArea(a.astype(np.float32)), cv2.contourArea(b.astype(np.float32)))
    return float(area) / smaller if smaller > 0 else 0.0


def render_ring(out: Path, n: int = 80, width: int = 256, height: int = 192,
                seed: int = SEED) -> list[View]:
    """Write the ``n`` views into ``out/images`` and their footprints; return the views."""
    rng = np.random.default_rng(seed)
    views, side = ring_views(n, width, height, rng)
    texture = make_texture(side, side, rng)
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
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=192)
    args = parser.parse_args()
    views = render_ring(args.out, args.views, args.width, args.height)
    print(f"wrote {len(views)} views to {args.out / 'images'}")


if __name__ == "__main__":
    main()
