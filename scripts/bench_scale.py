"""Scale benchmark: time, memory and accuracy of `sfm run` against the number of images.

    python scripts/bench_scale.py --work DIR [--views 50 100 200] [--pycolmap-max-n 100]
    python scripts/bench_scale.py --work DIR --summary-only      # tables and plot of DIR

For each N of ``--views`` (default 50 100 200 400 800 1600) the ring street of
make_street_views.py is rendered into DIR/data/streetN (1024x768, known K) and `sfm run
--pairs auto` (exhaustive up to 100 images, retrieval above) runs on it with the known K; then
middlebury-templeRing (exhaustive, known K) and the two kitti-vo excerpts (`--pairs
sequential`, K from calib.txt). Beside ours, `sfm reference` (pycolmap: SIFT, exhaustive
matching, incremental mapping, the same camera settings) runs on every set of at most
``--pycolmap-max-n`` images. Each run is its own process tree in a fresh workspace
(DIR/ws/<set>-<system>), under ``--timeout``; recorded: wall and CPU seconds per stage (the
stage reports, run.json's and reference.json's cpu_seconds), the process's wall and CPU, the
peak memory (the largest process's RSS from getrusage, as scripts/bench.py, and the largest
sum of the tree's proportional set sizes, sampled twice a second), registered images, median
rotation error and AUC@3 against ground truth (sfm_cli.evaluation.metrics). A run's result is
kept in DIR/results/<set>-<system>.json and not run again (a long benchmark is continued by
running the same command again; delete a file to redo that run).

With 800 in ``--views``, the retrieval check: the pairs that exhaustive verification finds
with >= 100 inliers (the pairs of overlaps.txt, verified: those ours matched as ours' matches.h5
has them, the others by `sfm match` in DIR/ws/street800-overlaps; pairs that share no content
cannot have 100 true inliers) and the share of them that ours proposed (WS/pairs.txt), with the
share of all pairs proposed.

Writes ``--output``/scale.json, scale.md (tables, the log-log slope of each stage's time
against N over the Ns from 200 to 1600 that ran, the peak memory at the largest N) and
scale.png (time against N, log-log).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_retrieval import MIN_INLIERS  # noqa: E402
from make_street_views import render_street  # noqa: E402

from sfm_cli.evaluation.metrics import evaluate_poses  # noqa: E402
from sfm_cli.evaluation.readers import read_gt  # noqa: E402
from sfm_cli.io.colmap_model import read_model  # noqa: E402

VIEWS = (50, 100, 200, 400, 800, 1600)
SLOPE_RANGE = (200, 1600)
RECALL_N = 800
STAGES = ("detect", "match", "bootstrap", "triangulate", "register", "bundle_adjust")
SLOPE_STAGES = ("detect", "match", "register", "bundle_adjust", "total")
MAPPING = ("bootstrap", "triangulate", "register", "bundle_adjust")
# ours' phase -> pycolmap's part of `sfm reference`
PHASES = {"features": ("detect", "extraction"), "matching": ("match", "matching"),
          "mapping": (MAPPING, "mapping")}
# Run a command as a child; print the largest RSS of its tree (KiB) and the tree's CPU seconds.
RUSAGE = ("import resource, subprocess, sys; rc = subprocess.call(sys.argv[1:]); "
          "r = resource.getrusage(resource.RUSAGE_CHILDREN); "
          "print('RUSAGE', r.ru_maxrss, r.ru_utime + r.ru_stime, file=sys.stderr); sys.exit(rc)")
DATASETS = ROOT.parent / "shared" / "datasets"


# --- the sets --------------------------------------------------------------------------------
def real_sets() -> list[dict[str, Any]]:
    """templeRing as configs/bench.yaml gives it, and the kitti-vo excerpts with K from P0."""
    manifest = yaml.safe_load((ROOT / "configs" / "bench.yaml").read_text())
    temple = next(e for e in manifest["datasets"] if e["name"] == "middlebury-templeRing")
    sets = [{"name": temple["name"], "images": ROOT / temple["images"], "gt": ROOT / temple["gt"],
             "camera": ["--camera-params", temple["camera_params"]], "pairs": "exhaustive"}]
    for seq in ("kitti-vo-seq1", "kitti-vo-seq2"):
        folder = DATASETS / seq
        if not (folder / "calib.txt").is_file():
            continue
        P0 = np.array(folder.joinpath("calib.txt").read_text().splitlines()[0].split(":")[-1]
                      .split(), float).reshape(3, 4)
        params = ",".join(repr(float(v)) for v in (P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]))
        sets.append({"name": seq, "images": folder / "images", "gt": folder / "poses.txt",
                     "camera": ["--camera-params", params], "pairs": "sequential"})
    return [s for s in sets if Path(s["images"]).is_dir()]


def street_set(work: Path, n: int) -> dict[str, Any]:
    data = work / "data" / f"street{n}"
    params = render_street(data, n)
    return {"name": f"street{n}", "images": data / "images", "gt": data / "gt",
            "camera": ["--intrinsics", str(data / "K.txt")], "pairs": "auto", "views": n,
            "render": {k: params[k] for k in ("render_s_per_view", "render_cpu_s_per_view",
                                              "overlapping_pairs", "faces", "radius_m")}}


# --- one run -----------------------------------------------------------------------------------
def _tree(pid: int) -> list[int]:
    """The process and its descendants (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in open(f"/proc/{p}/task/{task}/children").read().split()]
        except OSError:
            continue
    return out


def _pss_kib(pid: int) -> int:
    try:
        for line in open(f"/proc/{pid}/smaps_rollup"):
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def run_measured(cmd: list[str], timeout: float) -> dict[str, Any]:
    """Run ``cmd`` as its own process group under the rusage wrapper: wall, CPU, peak memory;
    on timeout the whole group is stopped (SIGTERM, then SIGKILL)."""
    proc = subprocess.Popen([sys.executable, "-c", RUSAGE, *cmd], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    peak = [0]
    done = threading.Event()

    def sample() -> None:  # the tree's memory: proportional set sizes, shared pages once
        while not done.wait(0.5):
            peak[0] = max(peak[0], sum(_pss_kib(p) for p in _tree(proc.pid)))

    sampler = threading.Thread(target=sample, daemon=True)
    start = time.perf_counter()
    sampler.start()
    try:
        _, stderr = proc.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        timed_out = True
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            _, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, stderr = proc.communicate()
    wall = time.perf_counter() - start
    done.set()
    sampler.join()
    lines = (stderr or "").strip().splitlines()
    usage = next((ln.split() for ln in reversed(lines) if ln.startswith("RUSAGE")), None)
    result: dict[str, Any] = {"wall_s": wall, "returncode": proc.returncode,
                              "peak_rss_mb": int(usage[1]) / 1024 if usage else None,
                              "cpu_s": float(usage[2]) if usage else None,
                              "peak_tree_pss_mb": peak[0] / 1024}
    if timed_out:
        result["error"] = f"timeout after {timeout:.0f} s"
    elif proc.returncode != 0:
        messages = [ln for ln in lines if not ln.startswith("RUSAGE")]
        result["error"] = (messages[-1] if messages else f"exit {proc.returncode}")[:300]
    return result


def _report(ws: Path, name: str) -> dict[str, Any]:
    path = ws / "reports" / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def accuracy(model: Path, gt: Path) -> dict[str, Any]:
    rec = read_model(model)
    ev = evaluate_poses({im.name: (im.R, im.t) for im in rec.images.values()}, read_gt(gt))
    return {"registered": ev["num_registered"], "images": ev["num_gt"],
            "rotation_deg": ev["rotation_error_deg"]["median"], "auc3": ev["auc"][3],
            "auc": {str(k): v for k, v in ev["auc"].items()}, "points": rec.num_points}


def _run_sfm(command: str, entry: dict[str, Any], ws: Path, extra: list[str],
             timeout: float) -> dict[str, Any]:
    """`sfm COMMAND` (run or reference) on the set's images in a fresh workspace ``ws``."""
    if ws.exists():
        shutil.rmtree(ws)
    cmd = [sys.executable, "-m", "sfm_cli", command, str(entry["images"]), "-w", str(ws),
           *entry["camera"], "--camera-model", "PINHOLE", *extra, "-q"]
    return run_measured(cmd, timeout)


def _add_accuracy(result: dict[str, Any], model: Path, entry: dict[str, Any]) -> dict[str, Any]:
    if "error" not in result and model.is_dir():
        result["accuracy"] = accuracy(model, Path(entry["gt"]))
    return result


def run_ours(entry: dict[str, Any], ws: Path, timeout: float) -> dict[str, Any]:
    result = _run_sfm("run", entry, ws, ["--pairs", entry["pairs"]], timeout)
    run = _report(ws, "run")
    result["stages"] = {s: sum(_report(ws, s).get("timings", {}).values()) for s in STAGES
                        if _report(ws, s)}
    result["stages_cpu"] = run.get("cpu_seconds", {})
    match = _report(ws, "match")
    result["pairs"] = {"mode": match.get("pairs", {}).get("mode"),
                       "count": match.get("counts", {}).get("pairs"),
                       "verified": match.get("counts", {}).get("verified_pairs")}
    result["models"] = len(_report(ws, "bundle_adjust").get("models", []))
    return _add_accuracy(result, ws / "sparse" / "0", entry)


def run_pycolmap(entry: dict[str, Any], ws: Path, timeout: float) -> dict[str, Any]:
    result = _run_sfm("reference", entry, ws, [], timeout)
    report = _report(ws, "reference")
    result["stages"] = report.get("timings", {})
    result["stages_cpu"] = report.get("cpu_seconds", {})
    if report.get("failed"):
        result.setdefault("error", report.get("message", "failed")[:300])
    return _add_accuracy(result, ws / "reference" / "sparse" / "0", entry)


def cached_run(work: Path, name: str, system: str, run: Any) -> dict[str, Any]:
    """The result of ``system`` on set ``name``: kept from an earlier run, else ``run()``."""
    path = work / "results" / f"{name}-{system}.json"
    if path.is_file():
        print(f"{name} {system}: kept from {path}", file=sys.stderr, flush=True)
        return json.loads(path.read_text())
    print(f"{name} {system}: running", file=sys.stderr, flush=True)
    result = run()
    result["date"] = time.strftime("%Y-%m-%d %H:%M")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    print(f"{name} {system}: {result.get('error', 'done')} in {result['wall_s']:.0f} s",
          file=sys.stderr, flush=True)
    return result


# --- retrieval recall --------------------------------------------------------------------------
def retrieval_recall(proposed: set[tuple[str, str]], inliers: dict[tuple[str, str], int],
                     num_images: int, min_inliers: int = MIN_INLIERS) -> dict[str, Any]:
    """The share of the pairs verified with >= ``min_inliers`` inliers that ``proposed`` holds,
    and the share of all pairs that it proposes (pairs as sorted name tuples)."""
    true = {p for p, v in inliers.items() if v >= min_inliers}
    all_pairs = num_images * (num_images - 1) // 2
    return {"true_pairs": len(true), "proposed": len(proposed),
            "recall": len(true & proposed) / len(true) if true else float("nan"),
            "share_of_all_pairs": len(proposed) / all_pairs if all_pairs else float("nan")}


def _read_pairs(path: Path) -> set[tuple[str, str]]:
    return {tuple(sorted(line.split()[:2])) for line in path.read_text().splitlines()
            if len(line.split()) >= 2}


def recall_check(work: Path, n: int, timeout: float) -> dict[str, Any]:
    """The overlapping pairs of streetN verified, and compared with the pairs ours proposed.

    A pair's verification depends only on its two images' features and its RANSAC seed, which
    comes from the pair's names (sfm_cli.stages.match.pair_seed): the overlapping pairs that
    ours matched are read from its matches.h5, and only the others are matched, in a workspace
    of their own with ours' features.
    """
    from sfm_cli.io.matches import read_matches

    ours, data = work / "ws" / f"street{n}-ours", work / "data" / f"street{n}"
    if not (ours / "pairs.txt").is_file():
        return {"error": f"no {ours / 'pairs.txt'}: ours did not match street{n}"}
    overlapping = _read_pairs(data / "overlaps.txt")
    proposed = _read_pairs(ours / "pairs.txt")

    def verified_inliers(path: Path) -> dict[tuple[str, str], int]:
        return {key: pm.num_inliers for k, pm in read_matches(path).items()
                if pm.verified and (key := tuple(sorted(k))) in overlapping}

    inliers = verified_inliers(ours / "matches.h5")
    unmatched = sorted(overlapping - proposed)
    if unmatched:
        # `sfm match` runs every time: it reuses the pairs it verified before under the same
        # features (its pair keys hold the images' hashes), so a changed list or features.h5
        # cannot leave stale results behind.
        check = work / "ws" / f"street{n}-overlaps"
        check.mkdir(parents=True, exist_ok=True)
        features = ours / "features.h5"
        copy = check / "features.h5"
        if not copy.is_file() or (copy.stat().st_size, copy.stat().st_mtime_ns) != (
                features.stat().st_size, features.stat().st_mtime_ns):
            shutil.copy2(features, copy)
        pairs = check / "unproposed-overlapping-pairs.txt"
        pairs.write_text("".join(f"{a} {b}\n" for a, b in unmatched))
        run = run_measured([sys.executable, "-m", "sfm_cli", "match", "-w", str(check),
                            "--pairs", str(pairs), "-q"], timeout)
        if "error" in run:
            return {"error": run["error"]}
        inliers.update(verified_inliers(check / "matches.h5"))
    return {"views": n, "overlapping_pairs": len(overlapping), "matched_apart": len(unmatched),
            **retrieval_recall(proposed, inliers, n)}


# --- summary -------------------------------------------------------------------------------------
def loglog_slope(ns: list[float], times: list[float]) -> float | None:
    """The least-squares slope of log t against log N (None with fewer than two points)."""
    pts = [(n, t) for n, t in zip(ns, times) if t is not None and t > 0 and np.isfinite(t)]
    if len(set(n for n, _ in pts)) < 2:
        return None
    x, y = np.log([n for n, _ in pts]), np.log([t for _, t in pts])
    return float(np.polyfit(x, y, 1)[0])


def stage_time(result: dict[str, Any], stage: str, cpu: bool = False) -> float | None:
    """A stage's seconds (wall or CPU) in a result of ours; ``total`` is the process's."""
    if "error" in result:
        return None
    if stage == "total":
        return result.get("cpu_s" if cpu else "wall_s")
    return result.get("stages_cpu" if cpu else "stages", {}).get(stage)


def slopes(rows: list[dict[str, Any]], lo: int = SLOPE_RANGE[0], hi: int = SLOPE_RANGE[1]
           ) -> dict[str, dict[str, Any]]:
    """Per stage of SLOPE_STAGES the log-log slope of ours' wall and CPU seconds against N,
    over the synthetic rows with lo <= N <= hi whose run succeeded, and the Ns used."""
    use = [r for r in rows if "views" in r and lo <= r["views"] <= hi
           and "error" not in r["ours"]]
    ns = [r["views"] for r in use]
    return {stage: {"wall": loglog_slope(ns, [stage_time(r["ours"], stage) for r in use]),
                    "cpu": loglog_slope(ns, [stage_time(r["ours"], stage, True) for r in use]),
                    "views": ns} for stage in SLOPE_STAGES}


def phase(result: dict[str, Any], name: str, system: str, cpu: bool = False) -> float | None:
    """Seconds of a phase (features, matching, mapping) of ours or pycolmap."""
    if "error" in result:
        return None
    times = result.get("stages_cpu" if cpu else "stages", {})
    key = PHASES[name][0 if system == "ours" else 1]
    keys = key if isinstance(key, tuple) else (key,)
    if not all(k in times for k in keys):
        return None
    return float(sum(times[k] for k in keys))


def ratios(row: dict[str, Any]) -> dict[str, float | None]:
    """ours / pycolmap per phase and in total (process wall), where both ran."""
    ours, ref = row["ours"], row.get("pycolmap")
    if ref is None or "error" in ours or "error" in ref:
        return {}
    out: dict[str, float | None] = {}
    for name in PHASES:
        a, b = phase(ours, name, "ours"), phase(ref, name, "pycolmap")
        out[name] = a / b if a is not None and b else None
    out["total"] = ours["wall_s"] / ref["wall_s"]
    return out


def _f(v: Any, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _wc(result: dict[str, Any], key: str, system: str) -> str:
    """'wall (cpu)' seconds of a stage or phase."""
    if key in PHASES:
        w, c = phase(result, key, system), phase(result, key, system, True)
    else:
        w, c = stage_time(result, key), stage_time(result, key, True)
    return "-" if w is None else f"{w:.1f} ({_f(c)})"


def markdown(summary: dict[str, Any]) -> str:
    rows = summary["rows"]
    head = ["set", "images", "pairs", "system", "detect / extraction", "match", "register",
            "bundle-adjust", "mapping", "total", "ours / pycolmap (feat, match, map, total)",
            "peak MB (process; tree PSS)", "registered", "rot err deg", "AUC@3"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        for system in ("ours", "pycolmap"):
            r = row.get(system)
            if r is None:
                continue
            acc = r.get("accuracy", {})
            pairs = row["ours"].get("pairs", {}) if system == "ours" else {}
            cells = [row["name"], str(row.get("images", "")),
                     f"{pairs.get('mode')} {pairs.get('count')}" if pairs.get("mode") else
                     ("exhaustive" if system == "pycolmap" else "-"), system]
            if system == "ours":
                cells += [_wc(r, "detect", system), _wc(r, "match", system),
                          _wc(r, "register", system), _wc(r, "bundle_adjust", system)]
            else:
                cells += [_wc(r, "features", system), _wc(r, "matching", system), "", ""]
            rat = ratios(row) if system == "ours" else {}
            cells += [_wc(r, "mapping", system),
                      f"{r['wall_s']:.1f} ({_f(r.get('cpu_s'))})",
                      " / ".join(_f(rat.get(k), 2) for k in ("features", "matching", "mapping",
                                                             "total")) if rat else "",
                      f"{_f(r.get('peak_rss_mb'), 0)}; {_f(r.get('peak_tree_pss_mb'), 0)}",
                      f"{acc['registered']}/{acc['images']}" if acc else "-",
                      _f(acc.get("rotation_deg"), 3), _f(acc.get("auc3"), 1)]
            if "error" in r:
                cells[-3] = f"FAILED: {r['error']}"
            lines.append("| " + " | ".join(cells) + " |")
    out = ["Seconds are wall (CPU) seconds; total is the process's wall (CPU), start-up "
           "included. Peak memory: the largest process's RSS, and the largest sum of the "
           "process tree's proportional set sizes (sampled every 0.5 s).", "",
           "\n".join(lines), ""]
    sl = summary["slopes"]
    used = sl[SLOPE_STAGES[0]]["views"]
    out += [f"Log-log slope of ours' time against N (least squares over N = "
            f"{', '.join(map(str, used)) or 'none'} of {SLOPE_RANGE[0]}..{SLOPE_RANGE[1]}; "
            "target <= 1.2 for detect, match and register):", "",
            "| stage | wall | CPU |", "|---|---|---|"]
    out += [f"| {s} | {_f(sl[s]['wall'], 2)} | {_f(sl[s]['cpu'], 2)} |" for s in SLOPE_STAGES]
    peak = summary.get("peak_at_largest")
    if peak:
        out += ["", f"Peak memory at the largest N that ran ({peak['views']}): "
                    f"{_f(peak['peak_rss_mb'], 0)} MB (largest process), "
                    f"{_f(peak['peak_tree_pss_mb'], 0)} MB (tree PSS); target <= 6 GB at 1600."]
    rec = summary.get("recall")
    if rec:
        out += [""] + ([f"Retrieval check: {rec['error']}"] if "error" in rec else [
            f"Retrieval at {rec['views']} views: recall {rec['recall']:.3f} of the "
            f"{rec['true_pairs']} pairs with >= {MIN_INLIERS} inliers, {rec['proposed']} pairs "
            f"proposed = {rec['share_of_all_pairs']:.2%} of all pairs (target >= 95% with "
            "<= 5%)."])
    return "\n".join(out) + "\n"


def summarise(rows: list[dict[str, Any]], recall: dict[str, Any] | None) -> dict[str, Any]:
    streets = [r for r in rows if "views" in r and "error" not in r["ours"]]
    largest = max(streets, key=lambda r: r["views"]) if streets else None
    return {"rows": [{**r, "ratios": ratios(r)} for r in rows], "slopes": slopes(rows),
            "peak_at_largest": {"views": largest["views"],
                                "peak_rss_mb": largest["ours"].get("peak_rss_mb"),
                                "peak_tree_pss_mb": largest["ours"].get("peak_tree_pss_mb")}
            if largest else None, "recall": recall}


def plot(summary: dict[str, Any], path: Path) -> None:
    """Wall seconds of ours' stages and total, and pycolmap's total, against N (log-log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in summary["rows"] if "views" in r]
    fig, ax = plt.subplots(figsize=(7, 5))
    for stage in SLOPE_STAGES:
        pts = [(r["views"], stage_time(r["ours"], stage)) for r in rows]
        pts = [(n, t) for n, t in pts if t]
        if pts:
            ax.plot(*zip(*pts), "o-", label=f"ours {stage}")
    ref = [(r["views"], r["pycolmap"]["wall_s"]) for r in rows
           if r.get("pycolmap") and "error" not in r["pycolmap"]]
    if ref:
        ax.plot(*zip(*ref), "ks--", label="pycolmap total")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ns = sorted({r["views"] for r in rows})
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.minorticks_off()
    ax.set_xlabel("views (synthetic street)")
    ax.set_ylabel("wall seconds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(output: Path, summary: dict[str, Any], args: argparse.Namespace) -> None:
    import pycolmap

    output.mkdir(parents=True, exist_ok=True)
    machine = {"date": time.strftime("%Y-%m-%d"), "platform": platform.platform(),
               "python": platform.python_version(), "cpus": len(os.sched_getaffinity(0)),
               "pycolmap": pycolmap.__version__, "pycolmap_max_n": args.pycolmap_max_n,
               "timeout_s": args.timeout}
    (output / "scale.json").write_text(json.dumps({"machine": machine, **summary}, indent=1,
                                                  default=float))
    (output / "scale.md").write_text(
        f"# Scale benchmark\n\nMeasured {machine['date']} on {machine['platform']}, "
        f"{machine['cpus']} cores (shared), pycolmap {machine['pycolmap']} beside ours up to "
        f"{args.pycolmap_max_n} images (`python scripts/bench_scale.py`).\n\n"
        + markdown(summary))
    plot(summary, output / "scale.png")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, required=True,
                        help="folder of the data, workspaces and results (outside the repo)")
    parser.add_argument("--views", type=int, nargs="*", default=list(VIEWS))
    parser.add_argument("--no-real", action="store_true",
                        help="leave out templeRing and the kitti-vo excerpts")
    parser.add_argument("--datasets", nargs="+", metavar="NAME",
                        help="of templeRing and the kitti-vo excerpts, only these")
    parser.add_argument("--pycolmap-max-n", type=int, default=100,
                        help="run pycolmap (exhaustive) on sets of at most this many images")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    parser.add_argument("--summary-only", action="store_true",
                        help="run nothing: the tables and plot of the results in --work")
    parser.add_argument("--output", type=Path, default=ROOT / "bench")
    args = parser.parse_args()

    entries = [] if args.no_real else [e for e in real_sets()
                                       if not args.datasets or e["name"] in args.datasets]
    rows = []
    for n in sorted(args.views):
        data = args.work / "data" / f"street{n}"
        if args.summary_only and not (args.work / "results" / f"street{n}-ours.json").is_file():
            continue
        if args.summary_only:
            params = json.loads((data / "scene.json").read_text())
            entry = {"name": f"street{n}", "views": n, "render": params}
        else:
            print(f"street{n}: rendering into {data}", file=sys.stderr, flush=True)
            entry = street_set(args.work, n)
        rows.append(_row(args, entry, n))
    for entry in entries:
        if args.summary_only and not (args.work / "results" / f"{entry['name']}-ours.json"
                                      ).is_file():
            continue
        count = len([p for p in Path(entry["images"]).iterdir() if p.is_file()])
        rows.append(_row(args, entry, count))
    recall = None
    if RECALL_N in args.views and any(r.get("views") == RECALL_N for r in rows):
        path = args.work / "results" / f"street{RECALL_N}-recall.json"
        if path.is_file():
            recall = json.loads(path.read_text())
        elif not args.summary_only:
            recall = recall_check(args.work, RECALL_N, args.timeout)
            path.write_text(json.dumps(recall, indent=1))
    summary = summarise(rows, recall)
    write(args.output, summary, args)
    print(markdown(summary))
    return 0


def _row(args: argparse.Namespace, entry: dict[str, Any], count: int) -> dict[str, Any]:
    """Ours (and pycolmap, up to --pycolmap-max-n images) on one set."""
    name, ws = entry["name"], args.work / "ws"

    def never() -> dict[str, Any]:
        raise SystemExit(f"--summary-only: no result for {name}")

    ours = cached_run(args.work, name, "ours", never if args.summary_only else
                      lambda: run_ours(entry, ws / f"{name}-ours", args.timeout))
    row: dict[str, Any] = {"name": name, "images": count, "ours": ours}
    if "views" in entry:
        row.update(views=entry["views"], render=entry.get("render"))
    if count <= args.pycolmap_max_n:
        path = args.work / "results" / f"{name}-pycolmap.json"
        if path.is_file() or not args.summary_only:
            row["pycolmap"] = cached_run(
                args.work, name, "pycolmap",
                lambda: run_pycolmap(entry, ws / f"{name}-pycolmap", args.timeout))
    return row


if __name__ == "__main__":
    sys.exit(main())
