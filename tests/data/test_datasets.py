"""Scene Flow, KITTI and Middlebury loaders, end to end on generated files in the official layouts."""

from __future__ import annotations

import functools
import json
import shutil
import warnings

import cv2
import numpy as np
import pytest

from acfnet.data.io import write_image, write_kitti_disparity, write_pfm
from acfnet.data.kitti import KittiDataset
from acfnet.data.middlebury import MiddleburyDataset
from acfnet.data.sceneflow import SceneFlowDataset
from acfnet.data.split_files import available_splits, read_split_file
from acfnet.data.synthetic import generate_stereo_sample, write_sceneflow_layout
from acfnet.errors import DataError

from .conftest import (
    GEN,
    KITTI_TEST,
    KITTI_TRAIN,
    SCENEFLOW_TEST,
    SCENEFLOW_TRAIN,
    lr_consistency_occlusion,
    warp_right_to_left,
)

Kitti2015Dataset = functools.partial(KittiDataset, year=2015)
Kitti2012Dataset = functools.partial(KittiDataset, year=2012)

H, W = GEN["height"], GEN["width"]


# ------------------------------------------------------------------------------------------- Scene Flow
def test_sceneflow_splits_counts_and_names(sceneflow_root):
    train = SceneFlowDataset(sceneflow_root, split="train")
    test = SceneFlowDataset(sceneflow_root, split="test")
    assert len(train) == SCENEFLOW_TRAIN and len(test) == SCENEFLOW_TEST
    assert train.subset_counts == {"flyingthings3d/TRAIN": 6, "monkaa": 2, "driving": 2}
    assert "TRAIN/A/0000/0006" in train.names and "TRAIN/B/0000/0006" in train.names
    assert "monkaa/synthetic_scene_00/0000" in train.names
    assert "driving/15mm_focallength/scene_forwards/fast/0001" in train.names
    assert test.names[0] == "TEST/A/0000/0006" and len(set(train.names)) == len(train.names)
    assert len(SceneFlowDataset(sceneflow_root, split="val")) == SCENEFLOW_TEST
    assert len(SceneFlowDataset(sceneflow_root, split="flyingthings3d_train")) == 6
    assert len(SceneFlowDataset(sceneflow_root, split="monkaa")) == 2
    assert len(SceneFlowDataset(sceneflow_root, split="driving")) == 2


def test_sceneflow_values_match_the_generator(sceneflow_root):
    train = SceneFlowDataset(sceneflow_root, split="train")
    index = train.names.index("TRAIN/B/0000/0006")  # generated pair i = 1 (round robin A, B, C, Monkaa, Driving)
    sample = train[index]
    reference = generate_stereo_sample(1, stream=0, **GEN)
    assert sample.name == "TRAIN/B/0000/0006"
    np.testing.assert_array_equal(sample.left, reference.left)
    np.testing.assert_array_equal(sample.right, reference.right)
    np.testing.assert_array_equal(sample.disp, reference.disp)  # PFM is lossless
    np.testing.assert_array_equal(sample.disp_right, reference.disp_right)
    assert sample.noc_mask is None  # Scene Flow ships no mask: it comes from the left-right check


def test_sceneflow_loaded_files_are_photo_and_lr_consistent(sceneflow_root):
    test = SceneFlowDataset(sceneflow_root, split="test")
    generated = {}  # sample name -> generator index, from the writer's manifest
    manifest = json.loads((sceneflow_root / "synthetic_manifest.json").read_text())
    for i, name in enumerate(manifest["names"]["test"]):
        generated[name] = i
    assert sorted(generated) == sorted(test.names)
    for index in range(len(test)):
        sample = test[index]
        reference = generate_stereo_sample(generated[sample.name], stream=2, **GEN)
        np.testing.assert_array_equal(sample.left, reference.left)
        occluded = lr_consistency_occlusion(sample.disp, sample.disp_right)
        assert (occluded == ~reference.noc_mask).mean() >= 0.99
        error = np.abs(warp_right_to_left(sample.right, sample.disp) - sample.left).mean(axis=2)
        assert error[~occluded].mean() < 2.5


def test_sceneflow_merged_layout_and_finalpass(tmp_path):
    write_sceneflow_layout(tmp_path, 5, 1, pass_name="finalpass", merged=True, **GEN)
    assert (tmp_path / "frames_finalpass" / "TRAIN").is_dir() and (tmp_path / "disparity" / "TRAIN").is_dir()
    dataset = SceneFlowDataset(tmp_path, split="train", pass_name="finalpass")
    assert len(dataset) == 5 and dataset.subset_counts == {"flyingthings3d/TRAIN": 3, "monkaa": 1, "driving": 1}
    with pytest.raises(DataError, match="frames_cleanpass"):
        SceneFlowDataset(tmp_path, split="train", pass_name="cleanpass")
    without_right = SceneFlowDataset(tmp_path, split="test", pass_name="finalpass", load_right_disparity=False)
    assert without_right[0].disp_right is None


def test_sceneflow_split_list(tmp_path, sceneflow_root):
    listing = tmp_path / "mine.txt"
    listing.write_text("# two pairs\nTEST/B/0000/0006\nmonkaa/synthetic_scene_00/0000\n")
    dataset = SceneFlowDataset(sceneflow_root, split=str(listing))
    assert dataset.names == ["TEST/B/0000/0006", "monkaa/synthetic_scene_00/0000"]
    listing.write_text("TEST/Z/0000/0006\n")
    with pytest.raises(DataError, match="TEST/Z/0000/0006"):
        SceneFlowDataset(sceneflow_root, split=str(listing))


def test_sceneflow_layout_errors(tmp_path, sceneflow_root):
    with pytest.raises(DataError, match=f"{tmp_path / 'missing'} does not exist"):
        SceneFlowDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"expected .*frames_cleanpass.*found in .*: an empty folder"):
        SceneFlowDataset(tmp_path / "empty", split="test")
    with pytest.raises(DataError, match="unknown split 'bogus'"):
        SceneFlowDataset(sceneflow_root, split="bogus")
    with pytest.raises(DataError, match="pass must be"):
        SceneFlowDataset(sceneflow_root, pass_name="dirtypass")
    # A left image without its disparity map is named.
    broken = tmp_path / "broken"
    shutil.copytree(sceneflow_root, broken)
    victim = broken / "FlyingThings3D/disparity/TEST/B/0000/left/0006.pfm"
    victim.unlink()
    with pytest.raises(DataError, match=r"0006\.pfm"):
        SceneFlowDataset(broken, split="test")


def test_sceneflow_train_without_monkaa_warns(tmp_path):
    write_sceneflow_layout(tmp_path, 3, 1, **GEN)  # round robin: FlyingThings3D A, B, C only
    with pytest.warns(UserWarning) as record:
        dataset = SceneFlowDataset(tmp_path, split="train")
    messages = [str(w.message) for w in record]
    assert any("no Monkaa pairs" in m for m in messages) and any("no Driving pairs" in m for m in messages)
    assert len(dataset) == 3
    with pytest.raises(DataError, match="no monkaa pairs"):
        SceneFlowDataset(tmp_path, split="monkaa")


def test_sceneflow_corrupt_and_mismatched_files(tmp_path, sceneflow_root):
    root = tmp_path / "sf"
    shutil.copytree(sceneflow_root, root)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dataset = SceneFlowDataset(root, split="test")
    files = dataset.files(0)
    data = open(files["disp"], "rb").read()
    open(files["disp"], "wb").write(data[: len(data) // 2])
    with pytest.raises(DataError, match=f"{files['disp']}.*truncated"):
        dataset[0]
    files = dataset.files(1)
    write_pfm(files["disp"], np.zeros((H, W + 1), np.float32))  # wrong size
    with pytest.raises(DataError, match=r"disp is 48x97 but the images are 48x96"):
        dataset[1]
    files = dataset.files(2)
    write_image(files["right"], np.zeros((H - 1, W, 3), np.uint8))
    with pytest.raises(DataError, match="right image is 47x96"):
        dataset[2]
    files = dataset.files(3)
    open(files["left"], "wb").write(b"")
    with pytest.raises(DataError, match="empty"):
        dataset[3]


# ------------------------------------------------------------------------------------------------ KITTI
def test_kitti_counts_shapes_and_sparse_values(kitti_root):
    dataset = Kitti2015Dataset(kitti_root, split="all")
    assert len(dataset) == KITTI_TRAIN and dataset.names[0] == "000000_10"
    sample = dataset[2]
    reference = generate_stereo_sample(2, stream=0, **GEN)
    np.testing.assert_array_equal(sample.left, reference.left)
    np.testing.assert_array_equal(sample.right, reference.right)
    known = np.isfinite(sample.disp)
    assert 0.2 < known.mean() < 0.4  # ~30 % density, like LiDAR
    assert np.abs(sample.disp[known] - reference.disp[known]).max() <= 1 / 512 + 1e-6
    # noc_mask is False exactly on known-but-occluded pixels.
    occluded_known = known & ~reference.noc_mask
    np.testing.assert_array_equal(~sample.noc_mask, occluded_known)
    noc = Kitti2015Dataset(kitti_root, split="all", gt="noc")[2]
    np.testing.assert_array_equal(np.isfinite(noc.disp), known & reference.noc_mask)


def test_kitti_test_split_and_split_lists(kitti_root):
    test = Kitti2015Dataset(kitti_root, split="test")
    assert len(test) == KITTI_TEST and np.isnan(test[0].disp).all() and test[0].noc_mask is None
    listed = Kitti2015Dataset(kitti_root, split=str(kitti_root / "splits" / "val.txt"))
    assert listed.names == ["000005_10"]
    training_only = Kitti2015Dataset(kitti_root / "training", split="all")  # root may point at training/
    assert len(training_only) == KITTI_TRAIN
    # The shipped PSMNet split names 200 pairs: a 6-pair folder is reported as missing files.
    with pytest.raises(DataError, match=r"split 'train'.*154 listed sample\(s\) not found.*000006_10"):
        Kitti2015Dataset(kitti_root, split="train")
    with pytest.raises(DataError, match=r"unknown split 'nope'.*psmnet_train"):
        Kitti2015Dataset(kitti_root, split="nope")


def test_kitti_layout_errors(tmp_path, kitti_root):
    with pytest.raises(DataError, match=f"{tmp_path / 'x'} does not exist"):
        Kitti2015Dataset(tmp_path / "x")
    with pytest.raises(DataError, match=r"expected .*training/colored_0"):
        Kitti2012Dataset(kitti_root, split="all")  # a 2015 layout is not a 2012 layout
    broken = tmp_path / "k"
    shutil.copytree(kitti_root, broken)
    (broken / "training/disp_occ_0/000003_10.png").unlink()
    with pytest.raises(DataError, match=r"missing in .*disp_occ_0 \(e\.g\. 000003_10\.png\)"):
        Kitti2015Dataset(broken, split="all")
    shutil.rmtree(broken / "training/image_3")
    with pytest.raises(DataError, match=r"image_3.*no such folder"):
        Kitti2015Dataset(broken, split="all")


def test_kitti_scans_each_folder_once(kitti_root, monkeypatch):
    """Building the dataset lists each folder once, not once per sample (KITTI has 200 pairs per split)."""
    from acfnet.data import kitti

    scans: list[str] = []
    real_stems = kitti._stems

    def counted_stems(folder):
        scans.append(folder.name)
        return real_stems(folder)

    monkeypatch.setattr(kitti, "_stems", counted_stems)
    dataset = Kitti2015Dataset(kitti_root, split="all")
    assert len(dataset) == KITTI_TRAIN > 2 and dataset.has_occ and dataset.has_noc
    assert sorted(scans) == sorted(["image_2", "image_3", "disp_occ_0", "disp_noc_0"])


def test_unreadable_dataset_folder_is_a_data_error(kitti_root, monkeypatch):
    """A folder that exists but cannot be listed (permissions) fails like a missing one, naming it."""
    import os

    real_scandir = os.scandir

    def scandir(path):
        if str(path).endswith("image_3"):
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.raises(DataError, match=r"missing in .*image_3"):
        Kitti2015Dataset(kitti_root, split="all")


def test_kitti2012_folder_names(tmp_path):
    folder = tmp_path / "training"
    sample = generate_stereo_sample(0, **GEN)
    for sub, image in (("colored_0", sample.left), ("colored_1", sample.right)):
        write_image(folder / sub / "000000_10.png", image)
    write_kitti_disparity(folder / "disp_occ" / "000000_10.png", sample.disp)
    write_kitti_disparity(folder / "disp_noc" / "000000_10.png", np.where(sample.noc_mask, sample.disp, np.nan))
    write_image(folder / "colored_0" / "000000_11.png", sample.left)  # the second frame is ignored
    dataset = Kitti2012Dataset(tmp_path, split="all")
    assert dataset.names == ["000000_10"]
    loaded = dataset[0]
    np.testing.assert_array_equal(loaded.noc_mask, sample.noc_mask)
    # Truncated gt names the file.
    path = folder / "disp_occ" / "000000_10.png"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match=f"{path}"):
        dataset[0]


def test_shipped_kitti_split_lists():
    assert available_splits("kitti2015") == ["psmnet_train", "psmnet_val"]
    from acfnet.data.split_files import SPLITS_DIR

    for year, total, val in ((2015, 200, 40), (2012, 194, 34)):
        train_names = read_split_file(SPLITS_DIR / f"kitti{year}_psmnet_train.txt")
        val_names = read_split_file(SPLITS_DIR / f"kitti{year}_psmnet_val.txt")
        assert len(train_names) == 160 and len(val_names) == val
        assert train_names + val_names == [f"{i:06d}_10" for i in range(total)]


def test_split_file_errors(tmp_path):
    path = tmp_path / "s.txt"
    path.write_text("a\nb\na\n")
    with pytest.raises(DataError, match="listed twice"):
        read_split_file(path)
    path.write_text("# nothing\n")
    with pytest.raises(DataError, match="names no samples"):
        read_split_file(path)


# ------------------------------------------------------------------------------------------- Middlebury
def _write_middlebury_scene(folder, index, *, with_mask=True, full_release=False):
    sample = generate_stereo_sample(index, **GEN)
    write_image(folder / "im0.png", sample.left)
    write_image(folder / "im1.png", sample.right)
    disp = sample.disp.copy()
    disp[:2] = np.inf  # unknown
    write_pfm(folder / ("disp0.pfm" if full_release else "disp0GT.pfm"), disp)
    if with_mask:
        mask = np.where(sample.noc_mask, 255, 128).astype(np.uint8)
        mask[:2] = 0
        cv2.imwrite(str(folder / "mask0nocc.png"), mask)
    (folder / "calib.txt").write_text(f"cam0=[100 0 48; 0 100 24; 0 0 1]\nndisp={GEN['max_disp']}\nwidth={W}\n")
    return sample


def test_middlebury_layout(tmp_path):
    root = tmp_path / "MiddEval3"
    scene = _write_middlebury_scene(root / "trainingQ" / "Adirondack", 0)
    _write_middlebury_scene(root / "trainingQ" / "Motorcycle", 1, with_mask=False, full_release=True)
    dataset = MiddleburyDataset(root, resolution="Q")
    assert dataset.names == ["Adirondack", "Motorcycle"]
    sample = dataset[0]
    assert np.isnan(sample.disp[:2]).all() and np.isfinite(sample.disp[2:]).all()
    np.testing.assert_array_equal(sample.noc_mask[2:], scene.noc_mask[2:])
    assert not sample.noc_mask[:2].any()
    assert dataset[1].noc_mask is None
    assert dataset.calib(0)["ndisp"] == GEN["max_disp"]
    assert MiddleburyDataset(root / "trainingQ").names == ["Adirondack", "Motorcycle"]
    with pytest.raises(DataError, match=r"trainingH"):
        MiddleburyDataset(root, resolution="H")
    listing = tmp_path / "one.txt"
    listing.write_text("Motorcycle\n")
    assert MiddleburyDataset(root, resolution="Q", split=str(listing)).names == ["Motorcycle"]
    with pytest.raises(DataError, match="does not exist"):
        MiddleburyDataset(tmp_path / "nope")
    with pytest.raises(DataError, match=r"Middlebury: unknown split 'nope'; use one of train, val, test, all or"):
        MiddleburyDataset(root, resolution="Q", split="nope")


def test_unknown_split_names_the_known_ones(sceneflow_root, kitti_root):
    """split_files.split_names words the error for every dataset: its rules, aliases and shipped lists."""
    with pytest.raises(DataError, match=r"Scene Flow: unknown split 'x'; use one of train, test, val, .*, driving or"):
        SceneFlowDataset(sceneflow_root, split="x")
    with pytest.raises(DataError, match=r"KITTI 2015: unknown split 'x'; use one of all, test, train, val, psmnet"):
        Kitti2015Dataset(kitti_root, split="x")
    with pytest.raises(DataError, match="data split given as a path"):
        Kitti2015Dataset(kitti_root, split="missing/list.txt")


NO_SUCH_USER = "~acfnet-no-such-user-7f3a"


@pytest.mark.parametrize(
    ("make", "what"),
    [
        (lambda: KittiDataset(f"{NO_SUCH_USER}/kitti", year=2015), "KITTI root"),
        (lambda: MiddleburyDataset(f"{NO_SUCH_USER}/MiddEval3"), "Middlebury root"),
        (lambda: SceneFlowDataset(f"{NO_SUCH_USER}/sceneflow"), "Scene Flow root"),
    ],
)
def test_a_root_whose_tilde_names_no_user_is_a_data_error(make, what):
    """``Path.expanduser`` raises a bare RuntimeError for ``~user`` with no home; the readers name the root."""
    with pytest.raises(DataError, match=rf"{what} '{NO_SUCH_USER}/.*no home directory"):
        make()


def test_a_split_list_whose_tilde_names_no_user_is_a_data_error(kitti_root):
    with pytest.raises(DataError, match=rf"split list '{NO_SUCH_USER}/train.txt'.*no home directory"):
        KittiDataset(kitti_root, year=2015, split=f"{NO_SUCH_USER}/train.txt")
