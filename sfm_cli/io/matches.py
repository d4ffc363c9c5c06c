"""``matches.h5``: putative and verified matches of image pairs (stage `match`).

Layout (HDF5), one row per pair in every table of ``pairs/`` rather than a group per pair:
HDF5's cost is per object, so tables keep thousands of pairs cheap to write and read
(docs/DECISIONS.md has the numbers)::

    /                     attrs: format_version (sfm_cli.WORKSPACE_FORMAT_VERSION),
                                 kind = "matches", sfm_cli_version,
                                 match_options (JSON of the options the matches depend on),
                                 features_hash (the features_hash of the features.h5 the
                                 matches were computed from: a hash of its image names, content
                                 hashes and detection options; compare it with
                                 FeatureSet.features_hash to tell whether matches are stale)
    /pairs/
        name0, name1 (P,) str   the pair's images, name0 < name1
        putative (K, 2) int32   keypoint indices (into name0's, name1's keypoints) of the
                                descriptor matches (ratio test, mutual nearest neighbours),
                                pair after pair: pair p's are the rows from
                                putative_start[p] to putative_start[p + 1]
        putative_start (P + 1,) int64
        inliers (L, 2) int32    the matches verified by ``model`` (rows of the pair's putative),
        inliers_start (P + 1,)  stored the same way
        model (P,) str          "E" | "F" | "H" | "none" (fewer than min_inliers: no inliers)
        matrix (P, 3, 3)        the matrix of that model, NaN for "none"
        config (P,) str         "calibrated" (E of two known cameras) | "uncalibrated" (F) |
                                "planar_or_panoramic" (H explains > max_h_ratio of the E/F
                                inliers; the inliers are then H's) | "degenerate" (too few)
        num_h_inliers, num_e_inliers, num_f_inliers (P,) int64
        E, F, H (P, 3, 3)       every matrix that was estimated, NaN otherwise
        R (P, 3, 3), t (P, 3)   unit: relative pose x_cam1 = R x_cam0 + t from E (of the known
                                cameras, or of the focal priors when they are not known); NaN
        median_tri_angle_deg (P,)  of the E inliers in front of both cameras with that pose
        key (P,) str            a hash of everything the pair was computed from (re-use)

Every dataset but the strings' (HDF5 cannot filter those) is chunked with Fletcher-32
checksums: damaged bytes fail the read of their chunk instead of being trusted. A damaged
chunk of match rows fails only the pairs in it; one of the tables, the whole file.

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

import h5py
import numpy as np

from .. import WORKSPACE_FORMAT_VERSION, __version__
from ..errors import SfmError
from .features import StageFile, _text

KIND = "matches"
MODELS = ("E", "F", "H", "none")
CONFIGS = ("calibrated", "uncalibrated", "planar_or_panoramic", "degenerate")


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


# The per-pair tables of pairs/ (the match rows aside): name -> (dtype, shape of one row).
_STR = h5py.string_dtype()
_TABLE = {"name0": (_STR, ()), "name1": (_STR, ()), "key": (_STR, ()), "model": (_STR, ()),
          "config": (_STR, ()), "num_h_inliers": (np.int64, ()),
          "num_e_inliers": (np.int64, ()), "num_f_inliers": (np.int64, ()),
          "matrix": (np.float64, (3, 3)), "E": (np.float64, (3, 3)),
          "F": (np.float64, (3, 3)), "H": (np.float64, (3, 3)), "R": (np.float64, (3, 3)),
          "t": (np.float64, (3,)), "median_tri_angle_deg": (np.float64, ())}
_ROWS = ("putative", "inliers")
_ROWS_CHUNK = 1 << 14  # match rows per HDF5 chunk (128 KB)


def write_matches(path: Path, pairs: Iterable[PairMatches], options: dict[str, Any],
                  features_hash: str, attrs: dict[str, Any] | None = None) -> int:
    """Write matches.h5 at ``path`` (use ``ws.atomic_path``), pair by pair as ``pairs`` yields
    them: the match rows go to the file a chunk at a time (memory stays bounded), the small
    per-pair tables at the end. Returns the number of pairs written."""
    table: dict[str, list[Any]] = {name: [] for name in _TABLE}
    starts = {name: [0] for name in _ROWS}
    pending: dict[str, list[np.ndarray]] = {name: [] for name in _ROWS}
    with h5py.File(path, "w") as f:
        f.attrs["format_version"] = WORKSPACE_FORMAT_VERSION
        f.attrs["kind"] = KIND
        f.attrs["sfm_cli_version"] = __version__
        f.attrs["match_options"] = json.dumps(options, sort_keys=True)
        f.attrs["features_hash"] = features_hash
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        g = f.create_group("pairs")
        rows = {name: g.create_dataset(name, (0, 2), np.int32, maxshape=(None, 2),
                                       chunks=(_ROWS_CHUNK, 2), fletcher32=True)
                for name in _ROWS}

        def flush() -> None:
            for name, ds in rows.items():
                written, total = len(ds), starts[name][-1]
                if total > written:
                    ds.resize(total, axis=0)
                    ds[written:total] = np.concatenate(pending[name])
                pending[name].clear()

        for pm in pairs:
            if not pm.name0 < pm.name1:
                raise ValueError(f"pair ({pm.name0}, {pm.name1}): name0 must be < name1")
            if pm.model not in MODELS or pm.config not in CONFIGS:
                raise ValueError(f"pair ({pm.name0}, {pm.name1}): model {pm.model!r}, "
                                 f"config {pm.config!r}")
            for name, column in table.items():
                column.append(getattr(pm, name))
            for name in _ROWS:
                pending[name].append(getattr(pm, name))
                starts[name].append(starts[name][-1] + len(pending[name][-1]))
            if sum(len(a) for a in pending["putative"]) >= _ROWS_CHUNK:
                flush()
        flush()
        for name, (dtype, shape) in _TABLE.items():
            data = np.array(table[name], dtype=dtype).reshape(-1, *shape)
            checked = {} if dtype is _STR else {"chunks": True, "fletcher32": True}
            g.create_dataset(name, data=data, **checked)
        for name in _ROWS:
            g.create_dataset(f"{name}_start", data=np.array(starts[name], np.int64),
                             chunks=True, fletcher32=True)
    return len(table["key"])


class MatchFile(StageFile):
    """Read access to matches.h5: ``with MatchFile(p) as mf: mf.pair(name0, name1)``. The
    per-pair tables are read when it opens, the match rows too unless a chunk is damaged:
    then each pair reads its own rows, and only the pairs in damaged chunks fail."""

    kind = KIND
    producer = "match"

    def __init__(self, path: Path):
        super().__init__(path)
        try:
            g = self._group("pairs")
            self.options = json.loads(_text(self._f.attrs.get("match_options", "{}")))
            self.features_hash = _text(self._f.attrs.get("features_hash", ""))
            self.attrs = {k: self._f.attrs[k] for k in self._f.attrs}
            self._table = {name: g[name].asstr()[()] if dtype is _STR else g[name][()]
                           for name, (dtype, _) in _TABLE.items()}
            self._starts = {name: g[f"{name}_start"][()] for name in _ROWS}
            self._rows = {name: g[name] for name in _ROWS}
            self._num_rows = {name: len(ds) for name, ds in self._rows.items()}
            num_pairs = len(self._table["key"])
            for name, (_, shape) in _TABLE.items():
                if self._table[name].shape != (num_pairs, *shape):
                    raise ValueError(f"pairs/{name} has shape {self._table[name].shape}, "
                                     f"not ({num_pairs}, {shape})")
            for name in _ROWS:
                if self._starts[name].shape != (num_pairs + 1,):
                    raise ValueError(f"pairs/{name}_start has {len(self._starts[name])} "
                                     f"entries for {num_pairs} pairs")
            self._loaded: dict[str, np.ndarray] = {}
            for name, ds in self._rows.items():
                try:
                    self._loaded[name] = ds[()]
                except OSError:  # a damaged chunk: pairs read their own rows
                    pass
            self._index = {(str(a), str(b)): p for p, (a, b) in
                           enumerate(zip(self._table["name0"], self._table["name1"]))}
        except (KeyError, ValueError, OSError, TypeError, AttributeError) as err:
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
        """The ``key`` of a pair ("" if the pair is not in the file)."""
        p = self._index.get((name0, name1))
        return "" if p is None else str(self._table["key"][p])

    def _pair_rows(self, name: str, p: int) -> np.ndarray:
        start, end = int(self._starts[name][p]), int(self._starts[name][p + 1])
        if not 0 <= start <= end <= self._num_rows[name]:
            raise ValueError(f"its {name} rows {start}:{end} are outside pairs/{name}")
        rows = self._loaded.get(name)
        return rows[start:end] if rows is not None else self._rows[name][start:end]

    def pair(self, name0: str, name1: str) -> PairMatches:
        p = self._index.get((name0, name1))
        if p is None:
            raise SfmError(f"{self.path} has no pair ({name0}, {name1}): run `sfm match`")
        t = self._table
        try:
            pm = PairMatches(
                name0=name0, name1=name1, putative=self._pair_rows("putative", p),
                inliers=self._pair_rows("inliers", p), model=str(t["model"][p]),
                matrix=t["matrix"][p], config=str(t["config"][p]),
                num_h_inliers=int(t["num_h_inliers"][p]),
                num_e_inliers=int(t["num_e_inliers"][p]),
                num_f_inliers=int(t["num_f_inliers"][p]), R=t["R"][p], t=t["t"][p],
                median_tri_angle_deg=float(t["median_tri_angle_deg"][p]), E=t["E"][p],
                F=t["F"][p], H=t["H"][p], key=str(t["key"][p]))
        except (ValueError, OSError) as err:
            raise self._corrupted(ValueError(f"pair ({name0}, {name1}): {err}")) from err
        if pm.model not in MODELS or pm.config not in CONFIGS:
            raise self._corrupted(ValueError(f"pair ({name0}, {name1}) has model {pm.model!r}"
                                             f", config {pm.config!r}"))
        return pm


def read_matches(path: Path) -> dict[tuple[str, str], PairMatches]:
    """All pairs of matches.h5 (including model "none" ones), sorted by names."""
    with MatchFile(path) as mf:
        return {k: mf.pair(*k) for k in mf.keys()}


def check_matches_file(path: Path) -> None:
    """Raise SfmError (naming the file and `sfm match`) unless ``path`` is a valid matches.h5:
    its tables agree and every pair reads."""
    with MatchFile(path) as mf:
        for k in mf.keys():
            mf.pair(*k)
