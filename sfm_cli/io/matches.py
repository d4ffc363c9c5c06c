"""``matches.h5``: putative and verified matches of image pairs (stage `match`).

Layout (HDF5)::

    /                     attrs: format_version (sfm_cli.WORKSPACE_FORMAT_VERSION),
                                 kind = "matches", sfm_cli_version,
                                 match_options (JSON of the options the matches depend on),
                                 features_hash (the features_hash of the features.h5 the
                                 matches were computed from: a hash of its image names, content
                                 hashes and detection options; compare it with
                                 FeatureSet.features_hash to tell whether matches are stale)
    /pairs/<quote(name0)> <quote(name1)>
                          one group per pair, name0 < name1; each name is
                          urllib.parse.quote(name, safe="") (so the one space separates them)
        putative (K, 2) int32   keypoint indices (into name0's, name1's keypoints) of the
                                descriptor matches (ratio test, mutual nearest neighbours)
        inliers  (L, 2) int32   the matches verified by ``model`` (rows of putative)
        attrs: name0, name1,
               model   "E" | "F" | "H" | "none" (fewer than min_inliers: inliers is empty)
               matrix  (3, 3) the matrix of that model, NaN for "none"
               config  "calibrated" (E of two known cameras) | "uncalibrated" (F) |
                       "planar_or_panoramic" (H explains > max_h_ratio of the E/F inliers;
                       the inliers are then H's) | "degenerate" (too few inliers)
               num_putative, num_inliers, num_h_inliers, num_e_inliers, num_f_inliers
               E, F, H (3, 3) every matrix that was estimated, NaN otherwise
               R (3, 3), t (3,) unit: relative pose x_cam1 = R x_cam0 + t from E (of the known
                       cameras, or of the focal priors when they are not known); NaN if none
               median_tri_angle_deg  median triangulation angle of the E inliers in front of
                       both cameras with that pose, NaN if none
               key     a hash of everything the pair was computed from (re-use)

Conventions: F and H map COLMAP pixel coordinates of image 0 to image 1
(``x1^T F x0 = 0``, ``x1 ~ H x0``); E is in normalised camera coordinates
(``y1^T E y0 = 0``, ``y = K^-1 x``).

    pairs = read_matches(ws.matches_path)     # {(name0, name1): PairMatches}
    pm = pairs["a.jpg", "b.jpg"]; pm.inliers  # (L, 2)
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import h5py
import numpy as np

from .. import WORKSPACE_FORMAT_VERSION, __version__
from ..workspace import SfmError
from .features import StageFile, _text

KIND = "matches"
MODELS = ("E", "F", "H", "none")
CONFIGS = ("calibrated", "uncalibrated", "planar_or_panoramic", "degenerate")


def pair_group_name(name0: str, name1: str) -> str:
    return f"{quote(name0, safe='')} {quote(name1, safe='')}"


def _nan33() -> np.ndarray:
    return np.full((3, 3), np.nan)


def _empty_pairs() -> np.ndarray:
    return np.zeros((0, 2), np.int32)


@dataclass
class PairMatches:
    name0: str
    name1: str
    putative: np.ndarray = field(default_factory=_empty_pairs)  # (K, 2) int32
    inliers: np.ndarray = field(default_factory=_empty_pairs)  # (L, 2) int32
    model: str = "none"
    matrix: np.ndarray = field(default_factory=_nan33)
    config: str = "degenerate"
    num_h_inliers: int = 0
    num_e_inliers: int = 0
    num_f_inliers: int = 0
    R: np.ndarray = field(default_factory=_nan33)
    t: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    median_tri_angle_deg: float = float("nan")
    E: np.ndarray = field(default_factory=_nan33)
    F: np.ndarray = field(default_factory=_nan33)
    H: np.ndarray = field(default_factory=_nan33)
    key: str = ""

    def __post_init__(self) -> None:
        self.putative = np.asarray(self.putative, np.int32).reshape(-1, 2)
        self.inliers = np.asarray(self.inliers, np.int32).reshape(-1, 2)
        for name in ("matrix", "R", "E", "F", "H"):
            setattr(self, name, np.asarray(getattr(self, name), np.float64).reshape(3, 3))
        self.t = np.asarray(self.t, np.float64).reshape(3)

    @property
    def num_putative(self) -> int:
        return len(self.putative)

    @property
    def num_inliers(self) -> int:
        return len(self.inliers)

    @property
    def verified(self) -> bool:
        return self.model != "none"

    @property
    def has_pose(self) -> bool:
        return bool(np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t)))


def write_matches(path: Path, pairs: Iterable[PairMatches], options: dict[str, Any],
                  features_hash: str, attrs: dict[str, Any] | None = None) -> int:
    """Write matches.h5 at ``path`` (use ``ws.atomic_path``), pair by pair as ``pairs`` yields
    them (a generator keeps the memory bounded). Returns the number of pairs written."""
    n = 0
    with h5py.File(path, "w") as f:
        f.attrs["format_version"] = WORKSPACE_FORMAT_VERSION
        f.attrs["kind"] = KIND
        f.attrs["sfm_cli_version"] = __version__
        f.attrs["match_options"] = json.dumps(options, sort_keys=True)
        f.attrs["features_hash"] = features_hash
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        g_pairs = f.create_group("pairs")
        for pm in pairs:
            if not pm.name0 < pm.name1:
                raise ValueError(f"pair ({pm.name0}, {pm.name1}): name0 must be < name1")
            if pm.model not in MODELS or pm.config not in CONFIGS:
                raise ValueError(f"pair ({pm.name0}, {pm.name1}): model {pm.model!r}, "
                                 f"config {pm.config!r}")
            g = g_pairs.create_group(pair_group_name(pm.name0, pm.name1))
            g.create_dataset("putative", data=pm.putative)
            g.create_dataset("inliers", data=pm.inliers)
            a = g.attrs
            a["name0"], a["name1"] = pm.name0, pm.name1
            a["model"], a["config"] = pm.model, pm.config
            a["matrix"] = pm.matrix
            a["num_putative"] = pm.num_putative
            a["num_inliers"] = pm.num_inliers
            a["num_h_inliers"] = int(pm.num_h_inliers)
            a["num_e_inliers"] = int(pm.num_e_inliers)
            a["num_f_inliers"] = int(pm.num_f_inliers)
            a["R"], a["t"] = pm.R, pm.t
            a["median_tri_angle_deg"] = float(pm.median_tri_angle_deg)
            a["E"], a["F"], a["H"] = pm.E, pm.F, pm.H
            a["key"] = pm.key
            n += 1
    return n


class MatchFile(StageFile):
    """Read access to matches.h5: ``with MatchFile(p) as mf: mf.pair(name0, name1)``."""

    kind = KIND
    producer = "match"

    def __init__(self, path: Path):
        super().__init__(path)
        try:
            self._pairs = self._group("pairs")
            self.options = json.loads(_text(self._f.attrs.get("match_options", "{}")))
            self.features_hash = _text(self._f.attrs.get("features_hash", ""))
            self.attrs = {k: self._f.attrs[k] for k in self._f.attrs}
            self._index: dict[tuple[str, str], str] = {}
            for key, grp in self._pairs.items():
                self._index[_text(grp.attrs["name0"]), _text(grp.attrs["name1"])] = key
        except (KeyError, ValueError, OSError, TypeError) as err:
            self.close()
            raise self._corrupted(err) from err
        except BaseException:
            self.close()
            raise


    def keys(self) -> list[tuple[str, str]]:
        return sorted(self._index)

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return tuple(pair) in self._index

    def __len__(self) -> int:
        return len(self._index)

    def pair_key(self, name0: str, name1: str) -> str:
        """The ``key`` attr of a pair ("" if the pair is not in the file)."""
        group = self._index.get((name0, name1))
        if group is None:
            return ""
        return _text(self._pairs[group].attrs.get("key", ""))

    def pair(self, name0: str, name1: str) -> PairMatches:
        group = self._index.get((name0, name1))
        if group is None:
            raise SfmError(f"{self.path} has no pair ({name0}, {name1}): run `sfm match`")
        try:
            g = self._pairs[group]
            a = g.attrs
            pm = PairMatches(
                name0=name0, name1=name1, putative=g["putative"][()], inliers=g["inliers"][()],
                model=_text(a["model"]), matrix=a["matrix"], config=_text(a["config"]),
                num_h_inliers=int(a["num_h_inliers"]),
                num_e_inliers=int(a.get("num_e_inliers", 0)),
                num_f_inliers=int(a.get("num_f_inliers", 0)),
                R=a["R"], t=a["t"], median_tri_angle_deg=float(a["median_tri_angle_deg"]),
                E=a.get("E", _nan33()), F=a.get("F", _nan33()), H=a.get("H", _nan33()),
                key=_text(a.get("key", "")))
        except (KeyError, ValueError, OSError, TypeError) as err:
            raise self._corrupted(err) from err
        if pm.model not in MODELS or pm.config not in CONFIGS:
            raise self._corrupted(ValueError(f"pair ({name0}, {name1}) has model {pm.model!r}"))
        return pm


def read_matches(path: Path) -> dict[tuple[str, str], PairMatches]:
    """All pairs of matches.h5 (including model "none" ones), sorted by names."""
    with MatchFile(path) as mf:
        return {k: mf.pair(*k) for k in mf.keys()}


def check_matches_file(path: Path) -> None:
    """Raise SfmError (naming the file and `sfm match`) unless ``path`` is a valid matches.h5."""
    required = ("model", "config", "matrix", "num_h_inliers", "R", "t", "median_tri_angle_deg")
    with MatchFile(path) as mf:
        for k in mf.keys():
            g = mf._pairs[mf._index[k]]
            missing = [n for n in ("putative", "inliers") if not isinstance(g.get(n), h5py.Dataset)]
            missing += [n for n in required if n not in g.attrs]
            if missing:
                raise SfmError(f"{mf.path} is corrupted (pair {k[0]} {k[1]} has no "
                               f"{', '.join(missing)}): run `sfm match`")
