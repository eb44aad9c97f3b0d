"""KITTI 2012 and KITTI 2015 stereo (the official ``data_stereo_flow`` / ``data_scene_flow`` layouts).

``root`` holds ``training/`` and ``testing/`` (or is ``training/``), with the folders of :data:`KITTI_FOLDERS`;
only the annotated ``_10`` frames are used. Ground truth is sparse uint16 PNG (``d = v/256``, 0 = unknown → NaN).
``disp`` is the ``occ`` map by default (``gt="noc"`` selects the other); ``noc_mask`` is False exactly where
``disp_occ`` has a value and ``disp_noc`` has none (KITTI's occluded pixels). The test split has no ground truth:
its ``disp`` is all NaN. Layouts and the PSMNet-style splits: docs/datasets.md, "KITTI 2015 and 2012".
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from acfnet.data.io import read_image, read_kitti_disparity
from acfnet.data.paths import expand_home
from acfnet.data.sample import StereoDataset, StereoSample, describe_folder, folder_names, select_names
from acfnet.data.split_files import split_names
from acfnet.errors import DataError

__all__ = ["KITTI_FOLDERS", "KittiDataset"]

#: (left, right, gt all pixels, gt non-occluded) folder names per year.
KITTI_FOLDERS: dict[int, tuple[str, str, str, str]] = {
    2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
    2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
}
_SPLIT_ALIASES = {"train": "psmnet_train", "val": "psmnet_val"}
_FRAME_SUFFIX = "_10"


def _stems(folder: Path) -> set[str]:
    """Stems of the annotated-frame PNGs (``*_10.png``) in ``folder`` (empty set when it does not exist)."""
    suffix = f"{_FRAME_SUFFIX}.png"
    return {name[:-4] for name in folder_names(folder, only="files") if name.endswith(suffix)}


class KittiDataset(StereoDataset):
    """KITTI stereo pairs of one split, as :class:`StereoSample` (``name`` = ``"000012_10"``).

    Args:
        root: folder holding ``training/`` (and ``testing/`` for the test split).
        year: 2012 or 2015 (selects the folder names).
        split: ``train`` | ``val`` | ``all`` | ``test`` | a shipped list name | a path to a ``.txt`` list.
        gt: ``"occ"`` (all annotated pixels, the default) or ``"noc"`` (non-occluded only) for ``disp``.

    Raises:
        DataError: at construction, when ``root`` or a folder is missing, a listed sample has no file, or the
            split is unknown — naming the expected path and what was found.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        year: int,
        split: str = "train",
        gt: str = "occ",
        transform: Callable[[StereoSample], Any] | None = None,
    ) -> None:
        super().__init__(transform)
        if year not in KITTI_FOLDERS:
            raise DataError(f"KITTI year must be 2012 or 2015, got {year!r}")
        if gt not in ("occ", "noc"):
            raise DataError(f"KITTI gt must be 'occ' or 'noc', got {gt!r}")
        self.year = year
        self.dataset_name = f"kitti{year}"
        self.split = split
        self.gt = gt
        self.root = expand_home(root, "KITTI root")
        left_dir, right_dir, occ_dir, noc_dir = KITTI_FOLDERS[year]
        if not self.root.is_dir():
            raise DataError(
                f"KITTI {year} root {self.root} does not exist; expected the folder holding training/{left_dir} "
                f"(set data.root)"
            )
        has_truth = split != "test"
        sub = "training" if has_truth else "testing"
        if (self.root / sub).is_dir():
            folder = self.root / sub
        elif has_truth and (self.root / left_dir).is_dir():
            folder = self.root  # root points straight at training/
        else:
            raise DataError(
                f"KITTI {year}: expected {self.root / sub}/{left_dir}/ (split '{split}'), "
                f"found {describe_folder(self.root)} in {self.root}"
            )
        self.folder = folder
        stems = {name: _stems(folder / name) for name in KITTI_FOLDERS[year]}  # one scan per folder, not per name
        if not stems[left_dir]:
            raise DataError(
                f"KITTI {year}: expected *_10.png images in {folder / left_dir}, found "
                f"{describe_folder(folder / left_dir)} (root {self.root} holds {describe_folder(self.root)})"
            )
        every = sorted(stems[left_dir])
        listed = split_names(
            self.dataset_name, split, ("all", "test"), f"KITTI {year}", "names such as 000012_10", _SPLIT_ALIASES
        )
        names = every if listed is None else listed
        select_names(every, names, f"KITTI {year} split '{split}' in {folder / left_dir}")
        gt_dir = occ_dir if gt == "occ" else noc_dir
        for required in (right_dir, gt_dir) if has_truth else (right_dir,):
            missing = [n for n in names if n not in stems[required]]
            if missing:
                raise DataError(
                    f"KITTI {year}: {len(missing)} file(s) missing in {folder / required} (e.g. {missing[0]}.png); "
                    f"found {describe_folder(folder / required)}"
                )
        self.has_noc = has_truth and set(names) <= stems[noc_dir]
        self.has_occ = has_truth and set(names) <= stems[occ_dir]
        self.names = list(names)

    def files(self, index: int) -> dict[str, Path]:
        """The files of sample ``index`` (``left``, ``right`` and, where present, ``disp_occ``/``disp_noc``)."""
        present = {"left": True, "right": True, "disp_occ": self.has_occ, "disp_noc": self.has_noc}
        folders = dict(zip(present, KITTI_FOLDERS[self.year], strict=True))  # in the order of KITTI_FOLDERS
        return {key: self.folder / folders[key] / f"{self.names[index]}.png" for key, keep in present.items() if keep}

    def load(self, index: int) -> StereoSample:
        files = self.files(index)
        left = read_image(files["left"])
        right = read_image(files["right"])
        occ = read_kitti_disparity(files["disp_occ"]) if "disp_occ" in files else None
        noc = read_kitti_disparity(files["disp_noc"]) if "disp_noc" in files else None
        disp = occ if self.gt == "occ" else noc
        if disp is None:
            disp = np.full(left.shape[:2], np.nan, dtype=np.float32)
        noc_mask = None
        if occ is not None and noc is not None:
            if occ.shape != noc.shape:
                raise DataError(
                    f"KITTI {self.year} sample '{self.names[index]}': {files['disp_occ']} is "
                    f"{occ.shape[0]}x{occ.shape[1]} but {files['disp_noc']} is {noc.shape[0]}x{noc.shape[1]}"
                )
            noc_mask = ~(np.isfinite(occ) & ~np.isfinite(noc))
        sample = StereoSample(left=left, right=right, disp=disp, noc_mask=noc_mask, name=self.names[index])
        return sample.validate(source=", ".join(str(p) for p in files.values()))
