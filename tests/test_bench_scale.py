"""The scale benchmark's arithmetic (scripts/bench_scale.py): log-log slopes over the Ns from
200 to 1600 that ran, ratios against pycolmap, the retrieval recall, on made-up results."""

from __future__ import annotations

import sys

import pytest
from conftest import load_script

bench = load_script("bench_scale")
EXPONENTS = {"detect": 1.0, "match": 1.1, "register": 1.5, "bundle_adjust": 2.0}


def _ours(n: int, error: bool = False) -> dict:
    """A result of ours whose stage k takes c_k N^e_k seconds (CPU: half of it)."""
    stages = {s: 0.01 * (i + 1) * n ** e for i, (s, e) in enumerate(EXPONENTS.items())}
    stages.update(bootstrap=1.0, triangulate=0.5)
    wall = 3.0 * n ** 1.25
    result = {"wall_s": wall, "cpu_s": wall / 2, "stages": stages,
              "stages_cpu": {s: t / 2 for s, t in stages.items()}, "peak_rss_mb": n * 2.0,
              "peak_tree_pss_mb": n * 3.0}
    if error:
        result["error"] = "timeout after 3600 s"
    return result


def _rows() -> list[dict]:
    rows = [{"name": f"street{n}", "images": n, "views": n, "ours": _ours(n)}
            for n in (50, 100, 200, 400, 1600)]
    rows.append({"name": "street800", "images": 800, "views": 800, "ours": _ours(800, True)})
    rows.append({"name": "kitti-vo-seq1", "images": 51, "ours": _ours(51)})
    return rows


def test_loglog_slope_of_a_power_law_and_too_few_points():
    ns = [200, 400, 800, 1600]
    assert bench.loglog_slope(ns, [5 * n ** 1.3 for n in ns]) == pytest.approx(1.3)
    assert bench.loglog_slope([200], [1.0]) is None
    assert bench.loglog_slope([200, 400], [1.0, None]) is None


def test_slopes_use_the_synthetic_runs_from_200_to_1600_that_succeeded():
    slopes = bench.slopes(_rows())
    for stage, exponent in EXPONENTS.items():
        assert slopes[stage]["wall"] == pytest.approx(exponent)
        assert slopes[stage]["cpu"] == pytest.approx(exponent)
    assert slopes["total"]["wall"] == pytest.approx(1.25)
    assert slopes["detect"]["views"] == [200, 400, 1600]  # not 50, 100, the failed 800, kitti


def test_summary_peak_memory_at_the_largest_n_that_ran_and_the_table():
    summary = bench.summarise(_rows(), None)
    assert summary["peak_at_largest"] == {"views": 1600, "peak_rss_mb": 3200.0,
                                          "peak_tree_pss_mb": 4800.0}
    text = bench.markdown(summary)
    assert "FAILED: timeout after 3600 s" in text
    assert "| register | 1.50 | 1.50 |" in text


def test_ratios_per_phase_against_pycolmap():
    ours = _ours(100)
    ref = {"wall_s": ours["wall_s"] * 2, "stages": {
        "extraction": ours["stages"]["detect"] * 4, "matching": ours["stages"]["match"],
        "mapping": sum(ours["stages"][s] for s in bench.MAPPING) / 2}}
    ratios = bench.ratios({"ours": ours, "pycolmap": ref})
    assert ratios == pytest.approx({"features": 0.25, "matching": 1.0, "mapping": 2.0,
                                    "total": 0.5})
    assert bench.ratios({"ours": ours, "pycolmap": {**ref, "error": "failed"}}) == {}


def test_retrieval_recall_counts_the_pairs_with_enough_inliers():
    inliers = {("a", "b"): 300, ("b", "c"): 150, ("c", "d"): 99, ("a", "d"): 120}
    proposed = {("a", "b"), ("c", "d"), ("b", "c")}
    result = bench.retrieval_recall(proposed, inliers, num_images=5)
    assert result["true_pairs"] == 3
    assert result["recall"] == pytest.approx(2 / 3)
    assert result["share_of_all_pairs"] == pytest.approx(3 / 10)


def test_cpu_seconds_count_this_process_and_its_joined_children():
    """What run.json's per-stage cpu_seconds rest on: the work of a stage's worker processes
    counts once they have ended."""
    import subprocess
    import time

    from sfm_cli.stages.common import cpu_seconds

    start = cpu_seconds()
    end = time.process_time() + 0.2
    while time.process_time() < end:
        pass
    mine = cpu_seconds() - start
    assert mine >= 0.19
    subprocess.run([sys.executable, "-c", "import time\nend = time.process_time() + 0.3\n"
                    "while time.process_time() < end: pass"], check=True)
    assert cpu_seconds() - start >= mine + 0.29
