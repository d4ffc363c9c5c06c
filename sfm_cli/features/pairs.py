"""Which image pairs to match: ``exhaustive`` (every pair), ``sequential`` (each image with
the next ``overlap`` ones in name order) or a text file of ``name0 name1`` lines ('#'
comments; a name may contain spaces when the split is unambiguous).

    pairs = select_pairs(names, "sequential", overlap=10)     # [(name0, name1), ...]
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..errors import SfmError

log = logging.getLogger("sfm_cli")

Pair = tuple[str, str]


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """Every pair of the sorted ``names``."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def sequential_pairs(names: list[str], overlap: int) -> list[Pair]:
    """Each of the sorted ``names`` with the next ``overlap`` ones."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:i + 1 + overlap]]


def split_pair_line(line: str, index: dict[str, int]) -> Pair | None:
    """The two known names of a pairs-file line, or None when no split (or more than one)
    gives two names of ``index``."""
    tokens = line.split()
    if len(tokens) == 2 and tokens[0] in index and tokens[1] in index:
        return tokens[0], tokens[1]
    found = [(line[:i], line[i + 1:]) for i, c in enumerate(line)
             if c == " " and line[:i] in index and line[i + 1:] in index]
    return found[0] if len(found) == 1 else None


def pairs_from_file(path: Path, index: dict[str, int]) -> list[Pair]:
    """The pairs (name0 < name1) a pairs file lists, ordered as ``index`` (name -> position)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SfmError(f"pairs file {path}: cannot read it: {err}") from err
    pairs: set[Pair] = set()
    unknown: list[str] = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        pair = split_pair_line(line, index)
        if pair is None:
            tokens = line.split()
            if len(tokens) < 2:
                raise SfmError(f"pairs file {path}, line {number}: expected 'name0 name1', "
                               f"got {line!r}")
            bad = [t for t in (tokens[0], " ".join(tokens[1:])) if t not in index]
            unknown.extend(bad or [line])  # no known split: ambiguous names with spaces
            continue
        a, b = pair
        if a == b:
            log.warning("pairs file %s, line %d: an image paired with itself, ignored", path,
                        number)
            continue
        pairs.add((a, b) if a < b else (b, a))
    if unknown:
        shown = sorted(set(unknown))
        more = f" and {len(shown) - 10} more" if len(shown) > 10 else ""
        raise SfmError(f"pairs file {path} names images that are not in features.h5: "
                       f"{', '.join(shown[:10])}{more}")
    return sorted(pairs, key=lambda p: (index[p[0]], index[p[1]]))


def select_pairs(names: list[str], mode: str, overlap: int = 10) -> list[Pair]:
    """Image pairs (name0 < name1), sorted by the positions of the names in sorted order;
    ``mode`` is ``exhaustive``, ``sequential`` or the path of a pairs file."""
    names = sorted(names)
    if mode == "exhaustive":
        return exhaustive_pairs(names)
    if mode == "sequential":
        return sequential_pairs(names, overlap)
    return pairs_from_file(Path(mode), {n: i for i, n in enumerate(names)})
