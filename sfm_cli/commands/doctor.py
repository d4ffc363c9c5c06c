"""`sfm doctor`: check a workspace's files against each other and name the stage to re-run.

    report = run(Workspace(Path("ws")))    # {"findings": [...], "rerun": "match", ...}
    print_report(report, Console())         # one line per check, then the verdict

Checks, stage by stage (detect, match, bootstrap, triangulate, register, bundle-adjust; on a
workspace of `sfm track`, track in place of detect and match: its report and its name in
the advice):
each output opens with this code's layout version (``WORKSPACE_FORMAT_VERSION``, also in
the reports); the inputs of every output that exists are present; ``matches.h5`` was made
from this ``features.h5`` (its ``features_hash``), its pairs name images of ``features.h5``
and keypoints within their counts; every model's images are in ``features.h5`` with the
same keypoints, and its track elements index existing keypoints; each model is newer than
what it was made from (timestamps, as ``sfm run`` decides); the reports' counts agree with
the files. Leftovers of interrupted runs (``.tmp-*``, ``.old-*``, see
``io.files.atomic_path``, and checkpoints older than their stage's output) are harmless but
take space: "clean" findings, which :func:`clean` (`sfm doctor --clean`, under the workspace's
lock) removes; checkpoints that the next run resumes from are kept. Apart from ``clean``,
nothing is written to the workspace.
"""

from __future__ import annotations

import json
import os
import re
import shlex
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape

from .. import WORKSPACE_FORMAT_VERSION
from ..errors import SfmError
from ..io.colmap_model import read_model
from ..io.features import FeatureFile, features_fingerprint
from ..io.files import LEFTOVER_PREFIXES, newest_mtime, remove
from ..io.images import list_images
from ..io.matches import MatchFile, check_matches_file
from ..io.ply import read_ply
from ..lock import holder_as_dict, read_holder
from ..scene.reconstruction import Reconstruction
from ..stages.registry import BY_NAME, STAGES, stages_after
from ..workspace import Workspace

# The stages in pipeline order, by command name (findings name the command that fixes them).
STAGE_NAMES = tuple(stage.name for stage in STAGES)
XY_TOLERANCE = 1e-3  # pixels: a model's points2D are the keypoints of features.h5
SHOWN = 3  # examples named in a message


@dataclass
class Finding:
    """One check's outcome: ``status`` is "ok", "note" (harmless), "clean" (harmless, to
    remove with `sfm doctor --clean`) or "problem"."""

    status: str
    file: str  # relative to the workspace
    check: str
    message: str
    stage: str | None = None  # the stage whose re-run fixes a problem

    def as_dict(self) -> dict[str, Any]:
        """The finding as JSON, with the command that fixes it."""
        return {**asdict(self), "rerun": f"sfm {self.stage}" if self.stage else None}


@dataclass
class _Features:
    """What the later checks need from a readable features.h5."""

    hash: str
    num_keypoints: dict[str, int]
    xy: dict[str, np.ndarray]  # (N, 2) float32 per image
    sizes: dict[str, tuple[int, int]]
    num_cameras: int


@dataclass
class _Matches:
    """What the later checks need from a readable matches.h5."""

    features_hash: str
    pairs: int = 0
    verified: int = 0
    putative: int = 0
    inliers: int = 0


@dataclass
class _Checker:
    """The findings so far, and the workspace's layout and reports as the checks need them."""

    ws: Workspace
    findings: list[Finding] = field(default_factory=list)
    # the stages that wrote features.h5 and matches.h5: detect and match, or track for both
    features_stage: str = "detect"
    matches_stage: str = "match"

    # --- recording ----------------------------------------------------------------------
    def rel(self, path: Path) -> str:
        """``path`` relative to the workspace, folders with a trailing '/'."""
        try:
            name = path.relative_to(self.ws.root).as_posix()
        except ValueError:
            name = str(path)
        return name + "/" if path.is_dir() else name

    def ok(self, path: Path, check: str, message: str) -> None:
        self.findings.append(Finding("ok", self.rel(path), check, message))

    def note(self, path: Path, check: str, message: str) -> None:
        self.findings.append(Finding("note", self.rel(path), check, message))

    def problem(self, path: Path, check: str, message: str, stage: str) -> None:
        self.findings.append(Finding("problem", self.rel(path), check, message, stage))

    def absent(self, path: Path, stage: str, announce: bool = True) -> None:
        """``stage``'s output that does not exist: a problem when a later stage's output (made
        from it) exists, else, with ``announce``, a note that ``stage`` is the next to run."""
        needed_by = self.required_by_later(stage)
        if needed_by is not None:
            self.problem(path, "present", f"missing, but {self.rel(needed_by)} (made from it) "
                                          "exists", stage)
        elif announce:
            self.note(path, "present", f"not made yet: the next stage is `sfm {stage}`")

    def unreadable(self, path: Path, err: SfmError, stage: str, opened: bool) -> None:
        """An h5 file that does not open, or (``opened``) opens but has unreadable parts (the
        stage re-does what it cannot re-read)."""
        self.problem(path, "opens" if not opened else "readable", _reason(err), stage)

    # --- the layout ---------------------------------------------------------------------
    def main_output(self, stage: str) -> Path:
        """The file or folder ``stage`` writes (model stages: the folder of their models)."""
        return BY_NAME[stage].output_path(self.ws)

    def outputs(self, stage: str) -> list[Path]:
        """The outputs of ``stage`` that exist."""
        return [p for p in BY_NAME[stage].outputs(self.ws) if p.exists()]

    def required_by_later(self, stage: str) -> Path | None:
        """The first existing output of a later stage that was made from ``stage``'s."""
        later = [other.name for other in stages_after(BY_NAME[stage])]
        if stage == "bootstrap" and not self.triangulated_from_bootstrap():
            later = ()  # triangulate --model: nothing was made from the bootstrap
        for other in later:
            found = self.outputs(other)
            if found:
                return found[0]
        return None

    def triangulated_from_bootstrap(self) -> bool:
        """False when the triangulate report says it read another model (``--model``)."""
        report = self.load_report("triangulate", quiet=True)
        recorded = (report or {}).get("input")
        return recorded is None or self.same_place(recorded, self.ws.bootstrap_dir)

    def same_place(self, recorded: str, path: Path) -> bool:
        """Whether a path recorded in a report is ``path`` (also after the workspace moved)."""
        rec = Path(recorded)
        if rec.resolve() == path.resolve():
            return True
        parts = path.relative_to(self.ws.root).parts
        return rec.parts[-len(parts):] == parts

    # --- reports ------------------------------------------------------------------------------
    def report_of(self, stage: str, key: str, path: Path) -> dict[str, Any] | None:
        """The stage's report (see load_report) when the file it describes (its ``key``) is
        ``path``; None with a note when it describes another file (another --output)."""
        report = self.load_report(stage)
        recorded = (report or {}).get(key)
        if recorded and not self.same_place(recorded, path):
            self.note(self.ws.report_path(BY_NAME[stage].report), "report",
                      f"describes {recorded} (another --output): not compared")
            return None
        return report

    def load_report(self, stage: str, quiet: bool = False) -> dict[str, Any] | None:
        """The stage's report if it is readable and of this layout version (recorded if not)."""
        name = BY_NAME[stage].report
        path = self.ws.report_path(name)
        if not path.exists():
            if not quiet:
                self.note(path, "report", f"missing: `sfm run` will redo {stage} (and what "
                                          "follows) since it cannot tell it is up to date")
            return None
        try:
            report = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as err:
            if not quiet:
                self.problem(path, "report", f"not readable JSON ({err})", stage)
            return None
        if not isinstance(report, dict):
            if not quiet:
                self.problem(path, "report", "not a JSON object", stage)
            return None
        version = report.get("format_version")
        if version != WORKSPACE_FORMAT_VERSION:
            if not quiet:
                self.problem(path, "format version",
                             f"written by layout version {version}, this sfm-cli writes "
                             f"version {WORKSPACE_FORMAT_VERSION}", stage)
            return None
        if report.get("stage") != name:
            if not quiet:
                self.problem(path, "report", f"is the report of {report.get('stage')!r}, "
                                             f"not of {name!r}", stage)
            return None
        return report

    def compare_counts(self, stage: str, report: dict[str, Any],
                       rows: list[tuple[str, Any, Any]]) -> None:
        """One problem listing each (what, recorded, actual) that disagrees, else one ok."""
        path = self.ws.report_path(BY_NAME[stage].report)
        rows = [row for row in rows if row[1] is not None and row[2] is not None]
        wrong = [f"{what}: report {rec}, files {act}" for what, rec, act in rows if rec != act]
        if wrong:
            more = f" and {len(wrong) - SHOWN} more" if len(wrong) > SHOWN else ""
            self.problem(path, "report counts",
                         "disagree with the files (" + "; ".join(wrong[:SHOWN]) + more + ")",
                         stage)
        elif rows:
            self.ok(path, "report counts", "agree with the files")

    # --- staleness ------------------------------------------------------------------------------
    def check_newer(self, stage: str, output: Path, inputs: list[Path]) -> None:
        """Problem when ``output`` is older than one of ``inputs`` (how `sfm run` decides)."""
        present = [p for p in inputs if p.exists()]
        if not present:
            return
        newest = max(present, key=newest_mtime)
        if newest_mtime(output) < newest_mtime(newest):
            self.problem(output, "up to date",
                         f"older than {self.rel(newest)}: made from an earlier version of it",
                         stage)
        else:
            self.ok(output, "up to date",
                    "newer than " + ", ".join(self.rel(p) for p in present))


def _reason(err: Exception) -> str:
    """The error's message without its advice (the finding names the stage itself)."""
    return re.sub(r":? (re-)?run `sfm [\w-]+`( first| again)?$", "", str(err))


def _examples(items: list[str]) -> str:
    """The first few items, and how many more there are."""
    more = f" and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return ", ".join(items[:SHOWN]) + more


# --- leftovers -------------------------------------------------------------------------------
def _leftovers(root: Path) -> Iterator[Path]:
    """Temporary names of interrupted writes under ``root`` (not descending into them)."""
    for folder, dirs, files in os.walk(root):
        base = Path(folder)
        for name in [*dirs, *files]:
            if name.startswith(LEFTOVER_PREFIXES):
                yield base / name
        dirs[:] = [d for d in dirs if not d.startswith(LEFTOVER_PREFIXES)]


def _writer_alive(path: Path) -> int | None:
    """The pid in a leftover's name (``.tmp-<name>-<pid>``) if that process is running."""
    tail = path.name.rsplit("-", 1)[-1]
    pid = int(tail) if tail.isdigit() else 0
    if pid <= 0 or pid == os.getpid():
        return None
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except PermissionError:
        return pid  # it exists, as another user
    except (OSError, OverflowError):
        return None
    return pid


@dataclass(frozen=True)
class _Leftover:
    """A thing an interrupted run left: a temporary name, or a folder of checkpoints."""

    path: Path
    what: str
    writer: int | None = None  # the live process that may still be writing it
    resumable: str = ""  # checkpoints: the stage that resumes from them
    why_clean: str = "stages ignore it; `sfm doctor --clean` removes it"


def _checkpoint_folders(ws: Workspace) -> list[tuple[Path, str, Path]]:
    """(checkpoint folder, its stage, that stage's output) of the stages that resume."""
    return [(ws.detect_checkpoint_dir, "detect", ws.features_path),
            (ws.match_checkpoint_dir, "match", ws.matches_path)]


def _found_leftovers(ws: Workspace) -> list[_Leftover]:
    """Temporary names of interrupted writes, and checkpoint folders, resumable or stale: a
    folder of checkpoints older than its stage's output was left by a run that ended between
    writing the output and removing them (the next run of the stage removes them too)."""
    found = []
    for path in sorted(_leftovers(ws.root)):
        what = ("the previous version of an output, moved aside while it was replaced"
                if path.name.startswith(".old-") else "temporary file of an interrupted write")
        found.append(_Leftover(path, what, _writer_alive(path)))
    for folder, stage, output in _checkpoint_folders(ws):
        files = [p for p in folder.glob("*") if p.is_file()] if folder.is_dir() else []
        if not files:
            continue
        newest = max(p.stat().st_mtime for p in files)
        what = f"{len(files)} checkpoint file(s) of an interrupted `sfm {stage}`"
        if output.exists() and newest_mtime(output) >= newest:
            found.append(_Leftover(folder, f"{what}, older than {output.name}",
                                   why_clean="no run needs them; `sfm doctor --clean` "
                                             "removes them"))
        else:
            found.append(_Leftover(folder, what, resumable=stage))
    return found


def check_leftovers(c: _Checker) -> None:
    """Leftovers of interrupted runs: "clean" findings (harmless, but taking space; `sfm
    doctor --clean` removes them), notes for those still being written or resumable."""
    holder = read_holder(c.ws.root)
    if holder is not None:
        c.note(c.ws.lock_path, "in use", f"locked by {holder.describe()}: it is writing the "
                                         "workspace, so files may change while this runs")
    found = _found_leftovers(c.ws)
    for item in found:
        if item.writer:
            c.note(item.path, "leftover", f"{item.what} (process {item.writer} is running: "
                                          "it may still be writing it)")
        elif item.resumable:
            c.note(item.path, "resumable", f"{item.what}: the next `sfm {item.resumable}` (or "
                                           "`sfm run`) resumes from them, and removes them "
                                           "once its output is written")
        else:
            c.findings.append(Finding("clean", c.rel(item.path), "leftover",
                                      f"{item.what}: {item.why_clean}"))
    if not found:
        c.ok(c.ws.root, "leftovers", "no temporary files of interrupted writes, no "
                                     "checkpoints")


def clean(ws: Workspace) -> list[Path]:
    """Remove the leftovers of interrupted runs that no live process is writing and no run
    resumes from (`sfm doctor --clean`, which holds the workspace's lock); returns what was
    removed."""
    _require_workspace(ws)
    removed = []
    for item in _found_leftovers(ws):
        if item.writer or item.resumable:
            continue
        remove(item.path)
        removed.append(item.path)
    if ws.checkpoints_root.is_dir() and not any(ws.checkpoints_root.iterdir()):
        ws.checkpoints_root.rmdir()
    return removed


# --- detect: features.h5 ---------------------------------------------------------------------
def check_features(c: _Checker) -> _Features | None:
    """features.h5: present if needed, every image readable, hash and report agree."""
    path = c.ws.features_path
    if not path.exists():
        c.absent(path, c.features_stage)
        return None
    try:
        ff = FeatureFile(path)
    except SfmError as err:
        c.unreadable(path, err, c.features_stage, opened=False)
        return None
    try:
        with ff:
            cameras = ff.cameras()
            num_kp: dict[str, int] = {}
            xy: dict[str, np.ndarray] = {}
            sizes: dict[str, tuple[int, int]] = {}
            hashes: list[tuple[str, str]] = []
            no_camera: list[str] = []
            for name in ff.names():
                im = ff.image(name)  # with descriptors: their shape is checked too
                num_kp[name] = im.num_keypoints
                xy[name] = im.keypoints[:, :2].copy()
                sizes[name] = (im.width, im.height)
                hashes.append((name, im.source_hash))
                if im.camera_id not in cameras:
                    no_camera.append(name)
            stored_hash, detect_options = ff.features_hash, ff.detect_options
    except SfmError as err:
        c.unreadable(path, err, c.features_stage, opened=True)
        return None
    if no_camera:
        c.problem(path, "cameras", f"image(s) whose camera is not in cameras/: "
                                   f"{_examples(no_camera)} (corrupted)", c.features_stage)
    feats = _Features(stored_hash, num_kp, xy, sizes, len(cameras))
    c.ok(path, "opens", f"format version {WORKSPACE_FORMAT_VERSION}: {len(num_kp)} images, "
                        f"{sum(num_kp.values()):,} keypoints, {len(cameras)} camera(s)")
    if features_fingerprint(hashes, detect_options) != stored_hash:
        c.problem(path, "features_hash", "the stored features_hash is not the hash of its "
                  "images and options (edited or corrupted)", c.features_stage)
    check_detect_report(c, feats)
    return feats


def check_detect_report(c: _Checker, feats: _Features) -> None:
    """reports/detect.json against features.h5, and the image folder it names."""
    report = c.report_of(c.features_stage, "features_path", c.ws.features_path)
    if report is None:
        return
    counts = report.get("counts", {})
    per_image = report.get("keypoints_per_image")
    c.compare_counts(c.features_stage, report, [
        ("features_hash", report.get("features_hash"), feats.hash),
        ("images", counts.get("images"), len(feats.num_keypoints)),
        ("keypoints_total", counts.get("keypoints_total"), sum(feats.num_keypoints.values())),
        ("cameras", counts.get("cameras"), feats.num_cameras),
        ("keypoints per image", None if per_image is None else dict(sorted(per_image.items())),
         dict(sorted(feats.num_keypoints.items()))),
    ])
    check_image_folder(c, report, feats)


def check_image_folder(c: _Checker, report: dict[str, Any], feats: _Features) -> None:
    """The images detect read: still there, with the same names (contents are not hashed)."""
    folder = report.get("images_dir")
    if not folder:
        return
    folder_path = Path(folder)
    try:
        names = set(list_images(folder_path))
    except SfmError as err:
        c.note(folder_path, "image folder", f"{err}: features.h5 stays usable, but `sfm "
                                            f"{c.features_stage}` cannot be re-run from it")
        return
    skipped = {s.get("file") for s in report.get("skipped_files", []) if isinstance(s, dict)}
    new = sorted(names - set(feats.num_keypoints) - skipped)
    gone = sorted(set(feats.num_keypoints) - names)
    if new or gone:
        what = [f"{len(new)} new ({_examples(new)})"] if new else []
        what += [f"{len(gone)} gone ({_examples(gone)})"] if gone else []
        c.problem(folder_path, "image folder", f"changed since {c.features_stage}: "
                                               + ", ".join(what) + " image(s)", c.features_stage)
    else:
        c.ok(folder_path, "image folder", f"the {len(names)} image names of features.h5")


# --- match: matches.h5 -------------------------------------------------------------------------
def check_matches(c: _Checker, feats: _Features | None) -> _Matches | None:
    """matches.h5: readable, made from this features.h5, indices within its keypoints."""
    path = c.ws.matches_path
    if not path.exists():
        c.absent(path, c.matches_stage, announce=feats is not None)
        return None
    unknown: list[str] = []
    checked: list[tuple[str, np.ndarray, int, int]] = []  # (pair, matches, limit0, limit1)
    not_in_putative: list[str] = []
    try:
        mf = MatchFile(path)
    except SfmError as err:
        c.unreadable(path, err, c.matches_stage, opened=False)
        return None
    try:
        with mf:
            check_matches_file(path)
            info = _Matches(mf.features_hash)
            for n0, n1 in mf.keys():
                pm = mf.pair(n0, n1)
                info.pairs += 1
                info.verified += pm.verified
                info.putative += pm.num_putative
                info.inliers += pm.num_inliers
                if feats is None:
                    continue
                if n0 not in feats.num_keypoints or n1 not in feats.num_keypoints:
                    unknown.append(f"{n0} {n1}")
                    continue
                limits = feats.num_keypoints[n0], feats.num_keypoints[n1]
                checked.append((f"{n0} {n1}", np.vstack([pm.putative, pm.inliers]), *limits))
                if not _rows_within(pm.inliers, pm.putative, limits[1]):
                    not_in_putative.append(f"{n0} {n1}")
    except SfmError as err:
        c.unreadable(path, err, c.matches_stage, opened=True)
        return None
    c.ok(path, "opens", f"format version {WORKSPACE_FORMAT_VERSION}: {info.pairs} pairs, "
                        f"{info.verified} verified")
    if feats is None:
        return info
    fresh = check_made_from_features(c, info, feats)
    if unknown:
        c.problem(path, "images", f"{len(unknown)} pair(s) name images not in features.h5: "
                                  f"{_examples(unknown)}", c.matches_stage)
    bad = _pairs_out_of_range(checked)
    if bad:
        c.problem(path, "keypoint indices", f"{len(bad)} pair(s) index keypoints beyond their "
                                            f"images' counts in features.h5: {_examples(bad)}",
                  c.matches_stage)
    if not_in_putative:
        c.problem(path, "inliers", f"{len(not_in_putative)} pair(s) have inliers that are not "
                  f"putative matches: {_examples(not_in_putative)}", c.matches_stage)
    if not (unknown or bad or not_in_putative):
        c.ok(path, "keypoint indices", f"every pair's images are in features.h5 and its "
                                       f"{info.putative:,} matches within their keypoints")
    check_match_report(c, info, feats if fresh else None)
    return info


def _rows_within(inliers: np.ndarray, putative: np.ndarray, limit1: int) -> bool:
    """Whether every inlier row is a putative row (rows encoded as one int64 each)."""
    if not len(inliers):
        return True
    base = max(limit1, int(putative[:, 1].max(initial=0)), int(inliers[:, 1].max())) + 1
    return bool(np.isin(inliers[:, 0].astype(np.int64) * base + inliers[:, 1],
                        putative[:, 0].astype(np.int64) * base + putative[:, 1]).all())


def _pairs_out_of_range(checked: list[tuple[str, np.ndarray, int, int]]) -> list[str]:
    """The pairs with a keypoint index outside [0, count), in one pass over all matches."""
    if not checked:
        return []
    rows = np.array([len(m) for _, m, _, _ in checked], np.int64)
    allm = np.concatenate([m for _, m, _, _ in checked]).astype(np.int64).reshape(-1, 2)
    limits = np.repeat(np.array([[a, b] for _, _, a, b in checked], np.int64), rows, axis=0)
    bad_row = ((allm < 0) | (allm >= limits)).any(axis=1)
    pair_of_row = np.repeat(np.arange(len(checked)), rows)
    return [checked[i][0] for i in np.unique(pair_of_row[bad_row])]


def check_made_from_features(c: _Checker, info: _Matches, feats: _Features) -> bool:
    """matches.h5's features_hash against features.h5's (timestamps when it has none)."""
    path = c.ws.matches_path
    if not info.features_hash:
        c.check_newer(c.matches_stage, path, [c.ws.features_path])
        return newest_mtime(path) >= newest_mtime(c.ws.features_path)
    if info.features_hash != feats.hash:
        c.problem(path, "made from features.h5",
                  f"stale: made from another features.h5 (features_hash "
                  f"{info.features_hash[:12]}..., features.h5 has {feats.hash[:12]}...)",
                  c.matches_stage)
        return False
    c.ok(path, "made from features.h5", "features_hash agrees")
    if newest_mtime(path) < newest_mtime(c.ws.features_path):
        c.note(path, "up to date", "older than features.h5 but made from the same features "
                                   "(features_hash agrees); `sfm run` would still redo match "
                                   "by the timestamps")
    return True


def check_match_report(c: _Checker, info: _Matches, feats: _Features | None) -> None:
    """reports/match.json against matches.h5 (image count only when it is not stale)."""
    report = c.report_of(c.matches_stage, "matches_path", c.ws.matches_path)
    if report is None:
        return
    counts = report.get("counts", {})
    c.compare_counts(c.matches_stage, report, [
        ("features_hash", report.get("features_hash"), info.features_hash),
        ("images", counts.get("images"),
         None if feats is None else len(feats.num_keypoints)),
        ("pairs", counts.get("pairs"), info.pairs),
        ("verified_pairs", counts.get("verified_pairs"), info.verified),
        ("putative_total", counts.get("putative_total"), info.putative),
        ("inliers_total", counts.get("inliers_total"), info.inliers),
    ])


# --- the model stages ----------------------------------------------------------------------------
def check_model(c: _Checker, path: Path, stage: str, feats: _Features | None
                ) -> Reconstruction | None:
    """One COLMAP model folder: opens, and its images and track elements are features.h5's."""
    try:
        rec = read_model(path)
    except SfmError as err:
        c.problem(path, "opens", _reason(err), stage)
        return None
    c.ok(path, "opens", f"{len(rec.images)} images, {rec.num_points:,} points, "
                        f"{rec.num_observations:,} observations")
    if feats is None:
        return rec
    images = [rec.images[i] for i in sorted(rec.images)]
    unknown = [im.name for im in images if im.name not in feats.num_keypoints]
    known = [im for im in images if im.name in feats.num_keypoints]
    counts = [f"{im.name}: {len(im.keypoints)} vs {feats.num_keypoints[im.name]}"
              for im in known if len(im.keypoints) != feats.num_keypoints[im.name]]
    moved = [im.name for im in known if len(im.keypoints) == feats.num_keypoints[im.name]
             and len(im.keypoints)
             and np.abs(im.keypoints - feats.xy[im.name]).max() > XY_TOLERANCE]
    sizes = [im.name for im in known
             if (rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height)
             != feats.sizes[im.name]]
    # Track elements: point2D index < the image's keypoint count in features.h5.
    ids = np.array(sorted(rec.images), np.int64)
    limit = np.array([feats.num_keypoints.get(im.name, np.iinfo(np.int64).max)
                      for im in images], np.int64)
    beyond = rec.obs_keypoint >= limit[np.searchsorted(ids, rec.obs_image)]
    if unknown:
        c.problem(path, "images", f"{len(unknown)} image(s) not in features.h5: "
                                  f"{_examples(unknown)}", stage)
    if counts:
        c.problem(path, "keypoints", f"points2D of {len(counts)} image(s) differ in number "
                                     f"from features.h5: {_examples(counts)}", stage)
    if moved:
        c.problem(path, "keypoints", f"points2D of {len(moved)} image(s) are not the "
                                     f"keypoints of features.h5: {_examples(moved)}", stage)
    if sizes:
        c.problem(path, "cameras", f"{len(sizes)} image(s) have a camera of another size than "
                                   f"in features.h5: {_examples(sizes)}", stage)
    if beyond.any():
        k = int(np.argmax(beyond))
        name = rec.images[int(rec.obs_image[k])].name
        c.problem(path, "point2D indices",
                  f"{int(beyond.sum())} track element(s) index keypoints beyond features.h5's "
                  f"counts (first: {name} point2D {int(rec.obs_keypoint[k])}, "
                  f"{feats.num_keypoints[name]} keypoints)", stage)
    if not (unknown or counts or moved or sizes or beyond.any()):
        c.ok(path, "images and point2D indices", "the images and keypoints of features.h5")
    return rec


def _model_rows(report_model: dict[str, Any], rec: Reconstruction | None, label: str
                ) -> list[tuple[str, Any, Any]]:
    """(what, recorded, actual) rows of one model's counts in a report."""
    if rec is None:
        return []
    return [(f"{label}images", report_model.get("images"), len(rec.images)),
            (f"{label}points", report_model.get("points"), rec.num_points),
            (f"{label}observations", report_model.get("observations"), rec.num_observations)]


def check_model_stage(c: _Checker, stage: str, feats: _Features | None,
                      matches: _Matches | None) -> None:
    """The models of one stage: present if needed, readable, consistent, newer, reported."""
    ws = c.ws
    output = c.main_output(stage)
    if not output.exists():
        c.absent(output, stage, announce=bool(c.outputs(STAGE_NAMES[STAGE_NAMES.index(stage) - 1])))
        if stage == "bundle-adjust" and ws.ply_path.exists():
            c.problem(ws.ply_path, "present", f"points.ply without {c.rel(output)}", stage)
        return
    single = BY_NAME[stage].models == "one"
    dirs = [output] if single else Workspace.numbered_models(output)
    if not dirs:
        c.problem(output, "models", "holds no model folders 0/, 1/, ...", stage)
        return
    recs = [check_model(c, d, stage, feats) for d in dirs]
    # Each model against the output it was made from, as `sfm run` decides (so a stale input
    # flags only the stage right after it); features.h5 comes in through matches.h5, whose
    # features_hash vouches for it.
    previous = BY_NAME[stage].input_paths(ws)[-1]
    if stage == "triangulate" and not c.triangulated_from_bootstrap():
        previous = ws.matches_path  # made with --model from another model
    c.check_newer(stage, output, [previous])
    if stage == "bundle-adjust":
        check_ply(c, recs[0])
    report = c.report_of(stage, "output", output)
    if report is None:
        return
    counts = report.get("counts", {})
    rows: list[tuple[str, Any, Any]] = []
    if stage == "bootstrap":
        rec = recs[0]
        rows = [("images", counts.get("images"),
                 None if feats is None else len(feats.num_keypoints)),
                ("verified_pairs", counts.get("verified_pairs"),
                 None if matches is None else matches.verified)]
        if rec is not None:
            rows += [("points", counts.get("points"), rec.num_points),
                     ("initial_pair", sorted(report.get("initial_pair") or []) or None,
                      sorted(im.name for im in rec.images.values()))]
    elif stage == "triangulate":
        rows = _model_rows(counts, recs[0], "")
    else:
        models = report.get("models", [])
        rows = [("models", counts.get("models"), len(dirs))]
        for k, (m, rec) in enumerate(zip(models, recs)):
            rows += _model_rows(m, rec, f"model {k} ")
        if stage == "register" and all(r is not None for r in recs):
            names = {im.name for r in recs if r is not None for im in r.images.values()}
            rows += [("registered", counts.get("registered"), len(names)),
                     ("images", counts.get("images"),
                      None if feats is None else len(feats.num_keypoints))]
    c.compare_counts(stage, report, [r for r in rows if r[2] is not None])


def check_ply(c: _Checker, first: Reconstruction | None) -> None:
    """points.ply: readable, with the points of sparse/0."""
    path = c.ws.ply_path
    if not path.exists():
        c.problem(path, "present", f"missing beside {c.rel(c.ws.sparse_root)}",
                  "bundle-adjust")
        return
    try:
        xyz, _ = read_ply(path)
    except (SfmError, ValueError) as err:
        c.problem(path, "opens", _reason(err), "bundle-adjust")
        return
    if first is not None and len(xyz) != first.num_points:
        c.problem(path, "points", f"{len(xyz):,} points, sparse/0 has {first.num_points:,}",
                  "bundle-adjust")
    else:
        c.ok(path, "opens", f"{len(xyz):,} points")


# --- the entry points ------------------------------------------------------------------------
def run(ws: Workspace) -> dict[str, Any]:
    """Check the workspace; the report lists findings and the earliest stage to re-run."""
    _require_workspace(ws)
    c = _Checker(ws)
    c.features_stage = c.matches_stage = producer = features_producer(ws)
    if producer == "detect":
        c.matches_stage = "match"
    check_leftovers(c)
    feats = check_features(c)
    matches = check_matches(c, feats)
    for stage in (s.name for s in STAGES if s.models):
        check_model_stage(c, stage, feats, matches)
    problems = [f for f in c.findings if f.status == "problem"]
    to_clean = [f.file for f in c.findings if f.status == "clean"]
    stage = min((f.stage for f in problems if f.stage), key=STAGE_NAMES.index, default=None)
    return {"workspace": str(ws.root), "format_version": WORKSPACE_FORMAT_VERSION,
            "consistent": not problems, "problems": len(problems), "rerun": stage,
            "command": rerun_command(ws, stage), "clean": to_clean,
            "clean_command": (f"sfm doctor --clean -w {shlex.quote(str(ws.root))}"
                              if to_clean else None),
            "in_use_by": holder_as_dict(read_holder(ws.root)),
            "findings": [f.as_dict() for f in c.findings]}


def _require_workspace(ws: Workspace) -> None:
    if not ws.root.is_dir():
        raise SfmError(f"{ws.root}: the workspace does not exist (or is not a folder)")
    layout = (ws.features_path, ws.matches_path, ws.root / "stages", ws.sparse_root,
              ws.reports_dir, ws.config_path, ws.checkpoints_root)
    if not any(p.exists() for p in layout):
        raise SfmError(f"{ws.root} is not an sfm workspace (none of features.h5, matches.h5, "
                       "stages/, sparse/, reports/, config.yaml, checkpoints/)")


def features_producer(ws: Workspace) -> str:
    """"track" when `sfm track` made features.h5 (its options say so; without a readable
    features.h5, when only track has a report), else "detect"."""
    try:
        with FeatureFile(ws.features_path) as ff:
            return "track" if ff.detect_options.get("tracker") == "klt" else "detect"
    except (SfmError, OSError):
        tracked = ws.report_path("track").exists()
        return "track" if tracked and not ws.report_path("detect").exists() else "detect"


def rerun_command(ws: Workspace, stage: str | None) -> str | None:
    """What to type: the stage, then `sfm run` for the later ones."""
    if stage is None:
        return None
    producer = features_producer(ws)
    try:
        report = ws.read_report(producer) or {}
    except SfmError:
        report = {}
    images = shlex.quote(str(report.get("images_dir") or "IMAGES"))
    root = shlex.quote(str(ws.root))
    first = f"sfm {stage}" + (f" {images}" if stage in ("detect", "track") else "") \
        + f" -w {root}"
    if stage == STAGE_NAMES[-1]:
        return first
    tracker = " --tracker klt" if producer == "track" else ""
    return f"{first}, then `sfm run {images} -w {root}{tracker}` redoes the later stages"


def print_report(report: dict[str, Any], console: Console, quiet: bool = False) -> None:
    """One line per check (problems and notes only with ``quiet``), then the verdict."""
    style = {"ok": "green", "note": "yellow", "clean": "magenta", "problem": "bold red"}
    for f in report["findings"]:
        if quiet and f["status"] == "ok":
            continue
        fix = f"  -> {f['rerun']}" if f["rerun"] else ""
        console.print(f"[{style[f['status']]}]{f['status']:<8}[/] {escape(f['file'])}: "
                      f"{escape(f['check'])}: {escape(f['message'])}{escape(fix)}")
    if report["clean"] and not report["consistent"]:
        console.print(f"[magenta]to clean:[/] {len(report['clean'])} leftover(s): "
                      f"{escape(report['clean_command'])}")
    if report["consistent"] and report["clean"]:
        console.print(f"[green]workspace is consistent[/], with {len(report['clean'])} "
                      f"leftover(s) to clean: {escape(report['clean_command'])}")
    elif report["consistent"]:
        console.print("[green]workspace is consistent[/]")
    else:
        console.print(f"[bold red]re-run:[/] {escape(report['command'])}")
