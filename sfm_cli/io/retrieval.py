"""``retrieval.h5``: the visual vocabulary and the global descriptor of every image, kept so that
a rerun of `sfm match` with retrieval pairs does not learn and aggregate them again.

Layout (HDF5)::

    /             attrs: format_version (sfm_cli.WORKSPACE_FORMAT_VERSION), kind = "retrieval",
                         sfm_cli_version, key (sha256 of the features_hash of the features.h5
                         the index was made from and of the retrieval's constants: see
                         index_key)
    names         (n,) str            the images, in the order of the rows
    vocabulary    (k, 128) float32    the visual words
    vectors       (n, D) float32      one unit-norm global descriptor per image

    stored = read_index(ws.retrieval_path, key)    # StoredIndex, or None (absent, stale, bad)
    with atomic_path(ws.retrieval_path) as tmp:
        write_index(tmp, StoredIndex(names, vocabulary, vectors), key)
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .. import WORKSPACE_FORMAT_VERSION, __version__
from ..errors import SfmError
from .features import _text, check_layout

log = logging.getLogger("sfm_cli")

KIND = "retrieval"


@dataclass
class StoredIndex:
    """What the file holds (features.retrieval.GlobalIndex's fields)."""

    names: list[str]
    vocabulary: np.ndarray  # (k, 128) float32
    vectors: np.ndarray     # (n, k * 128) float32


def index_key(features_hash: str, constants: dict[str, Any]) -> str:
    """The key of an index: what its vocabulary and vectors depend on."""
    data = {"features_hash": features_hash, "constants": constants}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def write_index(path: Path, index: StoredIndex, key: str) -> None:
    """Write ``index`` to ``path`` (a temporary name of ``atomic_path``)."""
    with h5py.File(path, "w") as f:
        f.attrs["format_version"] = WORKSPACE_FORMAT_VERSION
        f.attrs["kind"] = KIND
        f.attrs["sfm_cli_version"] = __version__
        f.attrs["key"] = key
        f.create_dataset("names", data=np.array(index.names, dtype=h5py.string_dtype()))
        f.create_dataset("vocabulary", data=index.vocabulary, fletcher32=True, chunks=True)
        f.create_dataset("vectors", data=index.vectors, fletcher32=True, chunks=True)


def read_index(path: Path, key: str) -> StoredIndex | None:
    """The index at ``path`` if it was made with ``key``; None when there is none, it is of
    another key, or it cannot be read (it is then made again, so a damaged cache costs time,
    never a wrong result)."""
    if not path.exists():
        return None
    try:
        with h5py.File(path, "r") as f:
            check_layout(f, path, KIND, "match")
            if _text(f.attrs.get("key", "")) != key:
                log.info("%s: made from other features or options, made again", path)
                return None
            names = [str(n) for n in f["names"].asstr()[()]]
            vocabulary = np.asarray(f["vocabulary"][()], np.float32)
            vectors = np.asarray(f["vectors"][()], np.float32)
    except (OSError, KeyError, ValueError, TypeError, SfmError) as err:
        log.warning("%s cannot be read (%s): made again", path, err)
        return None
    if vectors.shape != (len(names), len(vocabulary) * 128):
        log.warning("%s has %s vectors for %d images: made again", path, vectors.shape,
                    len(names))
        return None
    return StoredIndex(names, vocabulary, vectors)
