"""Middlebury 2014 stereo (MiddEval3 layout, any resolution F / H / Q, or the full-size scene archives).

``root`` is ``MiddEval3/`` (then ``training<res>/`` is used) or a folder of scene folders, each holding
``im0.png``, ``im1.png``, ``disp0GT.pfm`` (or ``disp0.pfm``; inf = unknown → NaN) and optionally
``disp1GT.pfm``, ``mask0nocc.png`` (255 = not occluded) and ``calib.txt``. Samples are named after their scene
folder (``Adirondack``). Evaluation only: the splits ``train``, ``val``, ``test`` and ``all`` all give every
scene with ground truth (layout: docs/datasets.md, "Middlebury 2014").
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from acfnet.data.io import read_image, read_middlebury_calib, read_middlebury_disparity, read_middlebury_nocc_mask
from acfnet.data.paths import expand_home
from acfnet.data.sample import StereoDataset, StereoSample, describe_folder, folder_names, select_names
from acfnet.data.split_files import split_names
from acfnet.errors import DataError

__all__ = ["MIDDLEBURY_RESOLUTIONS", "MiddleburyDataset"]

MIDDLEBURY_RESOLUTIONS = ("F", "H", "Q")
_DISP_LEFT = ("disp0GT.pfm", "disp0.pfm")
_DISP_RIGHT = ("disp1GT.pfm", "disp1.pfm")


def _first_existing(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / name for name in names if (folder / name).is_file()), None)


def _scene_dirs(folder: Path) -> list[Path]:
    return [folder / name for name in folder_names(folder, only="dirs") if (folder / name / "im0.png").is_file()]


class MiddleburyDataset(StereoDataset):
    """Middlebury 2014 scenes as :class:`StereoSample` (``noc_mask`` from ``mask0nocc.png`` when present).

    Args:
        root: ``MiddEval3/`` or a folder of scene folders.
        resolution: ``"F"``, ``"H"`` or ``"Q"`` — picks ``training<res>/`` under a MiddEval3 root.
        split: ``train`` | ``val`` | ``test`` | ``all`` (every scene with gt) or a path to a ``.txt`` list.
        load_right_disparity: read ``disp1GT.pfm`` / ``disp1.pfm`` into ``disp_right`` when present.
    """

    dataset_name = "middlebury"

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        resolution: str = "H",
        split: str = "all",
        load_right_disparity: bool = True,
        transform: Callable[[StereoSample], Any] | None = None,
    ) -> None:
        super().__init__(transform)
        if resolution not in MIDDLEBURY_RESOLUTIONS:
            raise DataError(f"Middlebury resolution must be one of F, H, Q; got {resolution!r}")
        self.root = expand_home(root, "Middlebury root")
        self.resolution = resolution
        self.load_right_disparity = load_right_disparity
        if not self.root.is_dir():
            raise DataError(
                f"Middlebury root {self.root} does not exist; expected MiddEval3/ (holding training{resolution}/) "
                "or a folder of scene folders with im0.png, im1.png, disp0GT.pfm; set data.root"
            )
        training = f"training{resolution}"
        for folder in (self.root, self.root / training, self.root / "MiddEval3" / training):
            scenes = _scene_dirs(folder)
            if scenes:
                break
        else:
            raise DataError(
                f"Middlebury: expected scene folders with im0.png in {self.root} or "
                f"{self.root / training}; found {describe_folder(self.root)}"
            )
        self.folder = folder
        scenes = [s for s in scenes if _first_existing(s, _DISP_LEFT) is not None]
        if not scenes:
            raise DataError(f"Middlebury: no scene in {folder} has ground truth ({' or '.join(_DISP_LEFT)})")
        for scene in scenes:
            if not (scene / "im1.png").is_file():
                raise DataError(f"Middlebury scene {scene}: right image {scene / 'im1.png'} is missing")
        listed = split_names("middlebury", split, ("train", "val", "test", "all"), "Middlebury", "scene names")
        if listed is not None:
            order = select_names([s.name for s in scenes], listed, f"Middlebury split '{split}' in {folder}")
            scenes = [scenes[i] for i in order]
        self._scenes = scenes
        self.names = [s.name for s in scenes]

    def files(self, index: int) -> dict[str, Path]:
        scene = self._scenes[index]
        files = {"left": scene / "im0.png", "right": scene / "im1.png", "disp": _first_existing(scene, _DISP_LEFT)}
        for key, names in (("disp_right", _DISP_RIGHT), ("noc_mask", ("mask0nocc.png",)), ("calib", ("calib.txt",))):
            if (path := _first_existing(scene, names)) is not None:
                files[key] = path
        return files  # type: ignore[return-value]  # disp exists: scenes without it were dropped when listed

    def calib(self, index: int) -> dict[str, Any]:
        """The parsed ``calib.txt`` of scene ``index`` (``ndisp``, ``doffs``, ``baseline``, …)."""
        files = self.files(index)
        if "calib" not in files:
            raise DataError(f"Middlebury scene {self._scenes[index]} has no calib.txt")
        return read_middlebury_calib(files["calib"])

    def load(self, index: int) -> StereoSample:
        files = self.files(index)
        with_right = self.load_right_disparity and "disp_right" in files
        sample = StereoSample(
            left=read_image(files["left"]),
            right=read_image(files["right"]),
            disp=read_middlebury_disparity(files["disp"]),
            disp_right=read_middlebury_disparity(files["disp_right"]) if with_right else None,
            noc_mask=read_middlebury_nocc_mask(files["noc_mask"]) if "noc_mask" in files else None,
            name=self.names[index],
        )
        return sample.validate(source=", ".join(str(p) for k, p in files.items() if k != "calib"))
