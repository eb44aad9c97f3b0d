"""Scene Flow (Mayer et al. 2016): FlyingThings3D, Monkaa and Driving, in the official download layout.

Each subset's archives extract to ``frames_cleanpass/`` (or ``frames_finalpass/``) and ``disparity/``, in one
folder per subset (``root/FlyingThings3D/frames_cleanpass/TRAIN/A/0000/left/0006.png``, names matched
case-insensitively) or merged into one tree (``root/frames_cleanpass/TRAIN/…``). Layouts, names and splits:
docs/datasets.md, "Scene Flow". Disparity PFMs are positive, dense ``float32``; a 0.0 is a valid value.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from acfnet.data.io import read_disparity, read_image
from acfnet.data.paths import expand_home
from acfnet.data.sample import StereoDataset, StereoSample, describe_folder, folder_names, select_names
from acfnet.data.split_files import split_names
from acfnet.errors import DataError

__all__ = ["SCENEFLOW_PASSES", "SCENEFLOW_SPLITS", "SceneFlowDataset"]

SCENEFLOW_PASSES = ("cleanpass", "finalpass")
_IMAGE_SUFFIXES = (".png", ".webp")
_FT3D_PARTS = ("TRAIN", "TEST")
_DRIVING_FOCALS = ("15mm_focallength", "35mm_focallength")
_NOT_MONKAA = {*_FT3D_PARTS, *_DRIVING_FOCALS}  # the top folders of frames_<pass>/ that are no Monkaa scene


#: One pair: its name and its files (``left``, ``right``, ``disp`` and, where present, ``disp_right``).
_Entry = tuple[str, dict[str, str]]
_SPLIT_SUBSETS: dict[str, list[tuple[str, str]]] = {
    "train": [("flyingthings3d", "TRAIN"), ("monkaa", ""), ("driving", "")],
    "test": [("flyingthings3d", "TEST")],
    "val": [("flyingthings3d", "TEST")],
    "flyingthings3d_train": [("flyingthings3d", "TRAIN")],
    "flyingthings3d_test": [("flyingthings3d", "TEST")],
    "monkaa": [("monkaa", "")],
    "driving": [("driving", "")],
}
SCENEFLOW_SPLITS = tuple(_SPLIT_SUBSETS)
_ALL_SUBSETS = [("flyingthings3d", "TRAIN"), ("flyingthings3d", "TEST"), ("monkaa", ""), ("driving", "")]


class SceneFlowDataset(StereoDataset):
    """Scene Flow stereo pairs of one split, as :class:`StereoSample` with ``disp`` and ``disp_right``.

    Args:
        root: the Scene Flow folder (see the module docstring for the accepted layouts).
        split: ``train`` | ``test`` | ``val`` | ``flyingthings3d_train`` | ``flyingthings3d_test`` |
            ``monkaa`` | ``driving`` | a path to a ``.txt`` list of sample names.
        pass_name: ``"cleanpass"`` (default, as in the paper) or ``"finalpass"``.
        load_right_disparity: also read ``disparity/…/right/*.pfm`` into ``disp_right``.

    Raises:
        DataError: at construction, naming the expected folder and what was found there.
    """

    dataset_name = "sceneflow"

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        split: str = "train",
        pass_name: str = "cleanpass",
        load_right_disparity: bool = True,
        transform: Callable[[StereoSample], Any] | None = None,
    ) -> None:
        super().__init__(transform)
        if pass_name not in SCENEFLOW_PASSES:
            raise DataError(f"Scene Flow pass must be one of {SCENEFLOW_PASSES}, got {pass_name!r}")
        self.root = expand_home(root, "Scene Flow root")
        self.split = split
        self.pass_name = pass_name
        self.load_right_disparity = load_right_disparity
        if not self.root.is_dir():
            raise DataError(
                f"Scene Flow root {self.root} does not exist; expected a folder holding frames_{pass_name}/ "
                "and disparity/ (directly or under FlyingThings3D/, Monkaa/, Driving/); set data.root"
            )
        self._frames = f"frames_{pass_name}"
        example = "sample names such as TEST/A/0000/0006"
        listed = split_names("sceneflow", split, SCENEFLOW_SPLITS, "Scene Flow", example)
        wanted = _SPLIT_SUBSETS.get(split, _ALL_SUBSETS)
        scanned = {f"{subset}{'/' + part if part else ''}": self._scan(subset, part) for subset, part in wanted}
        found = {key: len(subset_entries) for key, subset_entries in scanned.items()}
        self._check_found(split, found)
        entries = [entry for subset_entries in scanned.values() for entry in subset_entries]
        if listed is not None:
            order = select_names([e[0] for e in entries], listed, f"Scene Flow split list '{split}'")
            entries = [entries[i] for i in order]
        self._entries = entries
        self.names = [e[0] for e in entries]
        self.subset_counts = found

    # ----------------------------------------------------------------------------------------- discovery
    def _subset_base(self, subset: str) -> Path | None:
        """The folder holding ``frames_<pass>/`` and ``disparity/`` of ``subset``, or None."""
        candidates = [self.root / name for name in folder_names(self.root, only="dirs") if name.lower() == subset]
        candidates.append(self.root)
        for base in candidates:
            frames = base / self._frames
            if not (frames.is_dir() and (base / "disparity").is_dir()):
                continue
            top = set(folder_names(frames, only="dirs"))
            if subset == "flyingthings3d" and top & set(_FT3D_PARTS):
                return base
            if subset == "driving" and top & set(_DRIVING_FOCALS):
                return base
            if subset == "monkaa" and top - _NOT_MONKAA:
                return base
        return None

    def _sequences(self, subset: str, frames: Path, part: str) -> list[tuple[str, ...]]:
        """Relative sequence folders (as path parts) that contain ``left/`` images."""
        if subset == "monkaa":
            return [(scene,) for scene in folder_names(frames, only="dirs") if scene not in _NOT_MONKAA]
        sequences = [(part,)] if subset == "flyingthings3d" else [(focal,) for focal in _DRIVING_FOCALS]
        for _ in range(2):  # FlyingThings3D: part/letter/sequence; Driving: focal/direction/speed
            sequences = [(*rel, name) for rel in sequences for name in folder_names(frames.joinpath(*rel), only="dirs")]
        return sequences

    def _scan(self, subset: str, part: str) -> list[_Entry]:
        base = self._subset_base(subset)
        if base is None:
            return []
        frames, disparity = base / self._frames, base / "disparity"
        entries: list[_Entry] = []
        missing: list[Path] = []
        for rel in self._sequences(subset, frames, part):
            image_dir = frames.joinpath(*rel)
            disp_dir = disparity.joinpath(*rel)
            lefts = [n for n in folder_names(image_dir / "left") if n.endswith(_IMAGE_SUFFIXES)]
            rights = set(folder_names(image_dir / "right"))
            disp_lefts = set(folder_names(disp_dir / "left"))
            disp_rights = set(folder_names(disp_dir / "right"))
            prefix = "/".join(rel) if subset == "flyingthings3d" else f"{subset}/{'/'.join(rel)}"
            for image_name in lefts:
                stem = image_name.rsplit(".", 1)[0]
                pfm = f"{stem}.pfm"
                if image_name not in rights:
                    missing.append(image_dir / "right" / image_name)
                    continue
                if pfm not in disp_lefts:
                    missing.append(disp_dir / "left" / pfm)
                    continue
                files = {
                    "left": str(image_dir / "left" / image_name),
                    "right": str(image_dir / "right" / image_name),
                    "disp": str(disp_dir / "left" / pfm),
                }
                if pfm in disp_rights:
                    files["disp_right"] = str(disp_dir / "right" / pfm)
                entries.append((f"{prefix}/{stem}", files))
        if missing:
            shown = ", ".join(str(p) for p in missing[:3])
            raise DataError(
                f"Scene Flow {subset}{' ' + part if part else ''}: {len(missing)} left image(s) have no "
                f"matching right image or disparity; first missing: {shown}"
            )
        return entries

    def _check_found(self, split: str, found: dict[str, int]) -> None:
        layout = (
            f"expected {self.root}/[FlyingThings3D/]{self._frames}/TRAIN|TEST/A|B|C/<seq>/left/*.png with "
            f"disparity/ beside {self._frames}/; found in {self.root}: {describe_folder(self.root)}"
        )
        part = dict(_SPLIT_SUBSETS.get(split, [])).get("flyingthings3d")  # the FlyingThings3D part it needs
        if part and not found.get(f"flyingthings3d/{part}"):
            raise DataError(f"Scene Flow split '{split}': no FlyingThings3D {part} pairs; {layout}")
        for subset in ("monkaa", "driving"):
            if split == subset and not found.get(subset):
                raise DataError(
                    f"Scene Flow split '{split}': no {subset} pairs; expected {self.root}/"
                    f"{subset.capitalize()}/{self._frames}/… and …/disparity/…; found in {self.root}: "
                    f"{describe_folder(self.root)}"
                )
            if split == "train" and not found.get(subset):
                warnings.warn(
                    f"Scene Flow 'train' in {self.root}: no {subset.capitalize()} pairs found, training on the "
                    "other subsets only (the paper trains on FlyingThings3D TRAIN + Monkaa + Driving, 35,454 "
                    "pairs)",
                    UserWarning,
                    stacklevel=3,
                )
        if sum(found.values()) == 0:
            raise DataError(f"Scene Flow split '{split}': no pairs found; {layout}")

    # --------------------------------------------------------------------------------------------- loading
    def files(self, index: int) -> dict[str, str]:
        """The files of sample ``index``: ``left``, ``right``, ``disp`` and (if present) ``disp_right``."""
        return dict(self._entries[index][1])

    def load(self, index: int) -> StereoSample:
        files = self.files(index)
        with_right = self.load_right_disparity and "disp_right" in files
        sample = StereoSample(
            left=read_image(files["left"]),
            right=read_image(files["right"]),
            disp=read_disparity(files["disp"]),
            disp_right=read_disparity(files["disp_right"]) if with_right else None,
            name=self.names[index],
        )
        return sample.validate(source=", ".join(files.values()))
