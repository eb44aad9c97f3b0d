"""Named train/val splits, kept as text lists in ``acfnet/data/splits/<dataset>_<name>.txt``.

A split list holds one sample name per line (``000160_10``, ``TEST/A/0000/0006``); ``#`` starts a comment
and blank lines are ignored. A split is a rule of its dataset (``all``) or names a list in one of three ways:

* an alias of the dataset (``"train"`` → ``kitti2015_psmnet_train.txt``),
* the bare name of a shipped list (``"psmnet_val"`` → ``splits/kitti2015_psmnet_val.txt``),
* a path to your own ``.txt`` list (anything ending in ``.txt`` or containing a path separator).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from acfnet.data.paths import expand_home
from acfnet.errors import DataError

__all__ = ["SPLITS_DIR", "available_splits", "read_split_file", "split_names"]

SPLITS_DIR = Path(__file__).resolve().parent / "splits"


def read_split_file(path: str | os.PathLike[str]) -> list[str]:
    """Read a split list: one name per line, ``#`` comments, duplicates rejected."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"split list {path} does not exist") from None
    except UnicodeDecodeError as exc:
        raise DataError(
            f"split list {path} is not UTF-8 text (byte {exc.start}); it must hold one sample name per line"
        ) from None
    except OSError as exc:
        raise DataError(f"cannot read split list {path}: {exc}") from exc
    names: dict[str, None] = {}  # an ordered set
    for number, line in enumerate(text.splitlines(), start=1):
        name = line.split("#", 1)[0].strip()
        if name in names:
            raise DataError(f"split list {path}, line {number}: '{name}' is listed twice")
        if name:
            names[name] = None
    if not names:
        raise DataError(f"split list {path} names no samples")
    return list(names)


def available_splits(dataset: str) -> list[str]:
    """Names of the lists shipped for ``dataset`` (``"kitti2015"`` → ``["psmnet_train", "psmnet_val"]``)."""
    prefix = f"{dataset}_"
    return sorted(p.stem[len(prefix) :] for p in SPLITS_DIR.glob(f"{prefix}*.txt"))


def split_names(
    dataset: str, split: str, builtin: Sequence[str], what: str, example: str, aliases: dict[str, str] | None = None
) -> list[str] | None:
    """The names the list ``split`` holds, or None when ``split`` is one of ``builtin`` (a rule such as ``all``).

    ``what`` (``"KITTI 2015"``) and ``example`` (``"names such as 000012_10"``) word the unknown-split error.

    Raises:
        DataError: ``split`` is no list (naming the known splits), or its list is missing or invalid.
    """
    if split in builtin:
        return None
    if split.endswith(".txt") or os.sep in split or "/" in split:
        path = expand_home(split, "split list")
        if not path.is_file():
            raise DataError(f"split list {path} does not exist (data split given as a path)")
    else:
        path = SPLITS_DIR / f"{dataset}_{(aliases or {}).get(split, split)}.txt"
        if not path.is_file():
            known = [*builtin, *(aliases or {}), *available_splits(dataset)]
            raise DataError(
                f"{what}: unknown split '{split}'; use one of {', '.join(known)} or a path to a .txt list of {example}"
            )
    return read_split_file(path)
