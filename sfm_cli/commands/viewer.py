"""`sfm view`: an interactive open3d window with the points (in their colours) and the cameras
as frusta. open3d is optional (``pip install 'sfm-cli[viewer]'``) and imported only here;
without a display or without open3d the command says so and points to ``sfm report``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from ..errors import SfmError
from ..workspace import Workspace

NO_DISPLAY = ("no display (DISPLAY and WAYLAND_DISPLAY are unset): use `sfm report` for an "
              "HTML view, or `sfm export --format ply`")
NO_OPEN3D = ("open3d is not installed: pip install 'sfm-cli[viewer]' (it needs the system "
             "library libusb-1.0); or use `sfm report` for an HTML view")


def has_display() -> bool:
    """False on Linux/BSD without an X11 or Wayland display; True elsewhere."""
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def frustum_lines(centers: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (5N, 3) and line index pairs (8N, 2) of N frusta (centre + 4 image corners)."""
    n = len(centers)
    vertices = np.concatenate([centers[:, None], corners], axis=1).reshape(-1, 3)
    one = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])
    lines = (one[None] + 5 * np.arange(n)[:, None, None]).reshape(-1, 2)
    return vertices, lines


def run(ws: Workspace, model: Path) -> None:
    """Open a window on ``model``; raise SfmError where no display or no open3d exists."""
    if not has_display():
        raise SfmError(NO_DISPLAY)
    try:
        import open3d as o3d
    except ImportError:
        raise SfmError(NO_OPEN3D) from None
    except OSError as err:  # the wheel is there but a shared library (libusb-1.0) is not
        raise SfmError(f"open3d cannot load ({err}): install the system library libusb-1.0 "
                       "(Debian: apt-get install libusb-1.0-0); or use `sfm report`") from None

    from ..io.colmap_model import read_model
    from ..scene.view_geometry import camera_frusta

    rec = read_model(model)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(rec.xyz)
    pcd.colors = o3d.utility.Vector3dVector(rec.rgb / 255.0)
    _, centers, corners = camera_frusta(rec)
    vertices, lines = frustum_lines(centers, corners)
    frusta = o3d.geometry.LineSet()
    frusta.points = o3d.utility.Vector3dVector(vertices)
    frusta.lines = o3d.utility.Vector2iVector(lines)
    frusta.colors = o3d.utility.Vector3dVector(np.tile([[0.86, 0.08, 0.24]], (len(lines), 1)))
    o3d.visualization.draw_geometries(
        [pcd, frusta], window_name=f"sfm view: {model} ({len(rec.images)} cameras, "
                                   f"{rec.num_points:,} points)")
