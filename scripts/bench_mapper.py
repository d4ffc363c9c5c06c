"""How the mapper's cost grows with the number of images, without images: a synthetic street
(cameras walking along a facade) turned straight into a correspondence graph (keypoints,
verified pairs with their relative poses, tracks), then the bootstrap, triangulate and
register steps on it, timed per image.

    python scripts/bench_mapper.py --sizes 100 200 400 800 1600 [--output DIR]

Per size: wall and CPU seconds of register, seconds per registered image, registered images,
the median rotation error against the truth, the global adjustments and their share of the
time; then the log-log slope of register's time against N. Detection and matching are not
in it (scripts/bench_scale.py measures the whole pipeline on rendered images); this isolates
the part whose per-image cost must stay flat.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sfm_cli.geometry.rotation import rotation_angle_deg  # noqa: E402
from sfm_cli.geometry.similarity import align_similarity  # noqa: E402
from sfm_cli.options import Options  # noqa: E402
from sfm_cli.scene.correspondence_graph import (  # noqa: E402
    CorrespondenceGraph,
    VerifiedPair,
    ViewGraphReport,
)
from sfm_cli.scene.reconstruction import Camera  # noqa: E402
from sfm_cli.scene.tracks import build_tracks  # noqa: E402
from sfm_cli.sfm import incremental_pipeline  # noqa: E402
from sfm_cli.sfm.incremental_mapper import IncrementalMapper  # noqa: E402

WIDTH, HEIGHT, FOCAL = 1024, 768, 800.0
STEP = 1.0              # m between cameras along the street
FACADE_DISTANCE = 10.0  # m from the cameras' path to the facade
POINTS_PER_M2 = 25.0    # about 3,000 points in each view
NOISE_PX = 0.5
OUTLIER_RATIO = 0.003   # wrong matches per pair (more would chain tracks together)
MIN_PAIR_INLIERS = 30

# The mapper's steps whose seconds are summed per run, to tell which one grows.
TIMED_STEPS = ("find_next_images", "register_next_image", "triangulate_image",
               "adjust_local_bundle", "adjust_global_bundle", "retriangulate", "filter_points",
               "num_visible_points")


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``, y down."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, -1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def street(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras (R (n,3,3), t (n,3)) along the x axis facing a facade at y = FACADE_DISTANCE,
    with heading jitter, and the facade's points (P, 3) with 1 m of relief."""
    rng = np.random.default_rng(seed)
    centers = np.stack([np.arange(n) * STEP, rng.normal(0, 0.3, n),
                        1.6 + rng.normal(0, 0.1, n)], axis=1)
    targets = centers + np.stack([rng.normal(0, 2.0, n), np.full(n, FACADE_DISTANCE),
                                  rng.normal(0, 0.5, n)], axis=1)
    R = np.stack([look_at(c, g) for c, g in zip(centers, targets)])
    t = -np.einsum("nij,nj->ni", R, centers)
    length, height = n * STEP + 16.0, 12.0
    num = int(POINTS_PER_M2 * length * height)
    points = np.stack([rng.uniform(-8.0, length - 8.0, num),
                       FACADE_DISTANCE + rng.uniform(-1.0, 0.0, num),
                       rng.uniform(-4.0, height - 4.0, num)], axis=1)
    return R, t, points


def street_graph(n: int, seed: int = 0
                 ) -> tuple[CorrespondenceGraph, np.ndarray, np.ndarray]:
    """The correspondence graph of ``street(n, seed)`` as detection and verified matching
    would give it, with the true rotations (n, 3, 3) and camera centres (n, 3)."""
    rng = np.random.default_rng(seed + 1)
    R, t, points = street(n, seed)
    keypoints, point_of_kp = [], []
    for i in range(n):
        Xc = points @ R[i].T + t[i]
        uv = FOCAL * Xc[:, :2] / np.maximum(Xc[:, 2:], 1e-9) + [WIDTH / 2, HEIGHT / 2]
        seen = (Xc[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & \
            (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
        ids = np.flatnonzero(seen)
        ids = ids[rng.permutation(len(ids))]
        keypoints.append(uv[ids] + rng.normal(0, NOISE_PX, (len(ids), 2)))
        point_of_kp.append(ids)
    pairs = []
    reach = int(np.ceil(2 * FACADE_DISTANCE * WIDTH / 2 / FOCAL / STEP)) + 2
    for i in range(n):
        for j in range(i + 1, min(n, i + reach)):
            common, ki, kj = np.intersect1d(point_of_kp[i], point_of_kp[j],
                                            return_indices=True)
            if len(common) < MIN_PAIR_INLIERS:
                continue
            wrong = rng.random(len(ki)) < OUTLIER_RATIO
            kj = kj.copy()
            kj[wrong] = rng.integers(0, len(point_of_kp[j]), wrong.sum())
            R_rel = R[j] @ R[i].T
            t_rel = t[j] - R_rel @ t[i]
            Ci, Cj = -R[i].T @ t[i], -R[j].T @ t[j]
            X = points[common]
            a, b = X - Ci, X - Cj
            cos = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
            angle = float(np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
            pairs.append(VerifiedPair((i, j), np.stack([ki, kj], 1).astype(np.int64),
                                      "calibrated", 0, angle, R_rel,
                                      t_rel / np.linalg.norm(t_rel)))
    camera = Camera(1, "PINHOLE", WIDTH, HEIGHT,
                    np.array([FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]))
    tracks = build_tracks(np.array([len(k) for k in keypoints], np.int64),
                          np.array([p.images for p in pairs], np.int64).reshape(-1, 2),
                          [p.inliers for p in pairs])
    graph = CorrespondenceGraph(
        [f"{i:05d}.png" for i in range(n)], np.ones(n, np.int64), keypoints,
        [np.full((len(k), 3), 128, np.uint8) for k in keypoints], {1: camera}, {1: True},
        pairs, tracks, ViewGraphReport(0.0, len(pairs), 1.0, []))
    return graph, R, -np.einsum("nji,nj->ni", R, t)


def rotation_errors(R_est: np.ndarray, R_true: np.ndarray, centers_est: np.ndarray,
                    centers_true: np.ndarray) -> np.ndarray:
    """Per image, the rotation error in degrees after a similarity alignment of the centres."""
    _, Q, _ = align_similarity(centers_est, centers_true)
    return np.array([rotation_angle_deg(Re @ Q.T, Rt) for Re, Rt in zip(R_est, R_true)])


def timed_steps(seconds: dict[str, float]) -> None:
    """Wrap the mapper's TIMED_STEPS so that each call adds its CPU seconds to ``seconds``
    (a nested call counts in both; CPU, not wall, so that a loaded machine still compares)."""
    for name in TIMED_STEPS:
        method = getattr(IncrementalMapper, name)
        method = getattr(method, "__wrapped__", method)

        def timed(self, *a, _method=method, _name=name, **k):
            start = time.process_time()
            try:
                return _method(self, *a, **k)
            finally:
                seconds[_name] = seconds.get(_name, 0.0) + time.process_time() - start

        timed.__wrapped__ = method
        setattr(IncrementalMapper, name, timed)


def run_mapper(n: int, seed: int = 0) -> dict:
    """Bootstrap, triangulate and register on the street of ``n`` images; timings and
    accuracy."""
    steps: dict[str, float] = {}
    timed_steps(steps)
    start = time.perf_counter()
    graph, R_true, centers_true = street_graph(n, seed)
    build_s = time.perf_counter() - start
    opts = Options()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    first = incremental_pipeline.initialize_model(graph, opts).mapper
    incremental_pipeline.triangulate_all(first)
    times = []

    def on_register(_: int) -> None:
        times.append(time.perf_counter())

    models = incremental_pipeline.reconstruct_all(first, opts, on_register)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    mapper = models.mappers[0]
    reg = np.flatnonzero(mapper.registered)
    errors = rotation_errors(mapper.R[reg], R_true[reg], mapper.centers()[reg],
                             centers_true[reg])
    per_image = np.diff(times) if len(times) > 1 else np.zeros(1)
    quarter = max(len(per_image) // 4, 1)
    return {"n": n, "graph_seconds": round(build_s, 2),
            "tracks": graph.tracks.num_tracks, "elements": len(graph.tracks.elem_kp),
            "pairs": len(graph.pairs), "registered": int(mapper.registered.sum()),
            "models": len(models.mappers),
            "register_wall_s": round(wall, 2), "register_cpu_s": round(cpu, 2),
            "s_per_image": round(wall / max(len(reg), 1), 4),
            "s_per_image_first_quarter": round(float(np.mean(per_image[:quarter])), 4),
            "s_per_image_last_quarter": round(float(np.mean(per_image[-quarter:])), 4),
            "global_ba": len(mapper.stats.global_ba),
            "step_cpu_seconds": {k: round(v, 2) for k, v in sorted(steps.items())},
            "median_rotation_error_deg": round(float(np.median(errors)), 4),
            "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}


def loglog_slope(sizes: list[float], seconds: list[float]) -> float:
    """Least-squares slope of log(seconds) against log(size)."""
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[100, 200, 400, 800])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, help="write mapper.json here")
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        row = run_mapper(n, args.seed)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if len(rows) >= 2:
        slope = loglog_slope([r["n"] for r in rows], [r["register_wall_s"] for r in rows])
        print(f"register: log-log slope {slope:.2f} over N = {args.sizes}")
    if args.output:
        args.output.mkdir(parents=True, exist_ok=True)
        (args.output / "mapper.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
