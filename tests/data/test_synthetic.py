"""The synthetic generator: exact rendering, bounds, occlusion masks, determinism, the command line."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.data.synthetic import SyntheticStereoDataset, generate_stereo_sample, main
from acfnet.errors import DataError

from .conftest import lr_consistency_occlusion, warp_right_to_left

SMALL = {"height": 64, "width": 128, "max_disp": 32}


def test_sample_types_and_bounds():
    sample = generate_stereo_sample(3, seed=1, **SMALL)
    assert sample.left.shape == (64, 128, 3) and sample.left.dtype == np.uint8
    assert sample.right.shape == (64, 128, 3) and sample.right.dtype == np.uint8
    for disp in (sample.disp, sample.disp_right):
        assert disp.dtype == np.float32 and disp.shape == (64, 128)
        assert np.isfinite(disp).all() and disp.min() >= 0 and disp.max() <= 31
    assert sample.noc_mask.dtype == np.bool_ and 0.0 < sample.noc_mask.mean() < 1.0
    sample.validate()


@settings(max_examples=12, deadline=None)
@given(
    index=st.integers(0, 10_000),
    seed=st.integers(0, 1000),
    max_disp=st.sampled_from([4, 8, 24, 64, 192]),
    height=st.integers(16, 48),
    width=st.integers(16, 96),
)
def test_ground_truth_always_in_range(index, seed, max_disp, height, width):
    sample = generate_stereo_sample(index, seed=seed, height=height, width=width, max_disp=max_disp)
    for disp in (sample.disp, sample.disp_right):
        assert np.isfinite(disp).all()
        assert disp.min() >= 0.0 and disp.max() <= max_disp - 1


def test_deterministic_per_index_seed_and_stream():
    a = generate_stereo_sample(5, seed=2, **SMALL)
    b = generate_stereo_sample(5, seed=2, **SMALL)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.disp, b.disp)
    np.testing.assert_array_equal(a.noc_mask, b.noc_mask)
    for other in (
        generate_stereo_sample(6, seed=2, **SMALL),
        generate_stereo_sample(5, seed=3, **SMALL),
        generate_stereo_sample(5, seed=2, stream=1, **SMALL),
    ):
        assert not np.array_equal(a.left, other.left)


@pytest.mark.parametrize("index", range(6))
def test_right_image_warped_by_left_gt_reproduces_left(index):
    sample = generate_stereo_sample(index, seed=11, height=96, width=192, max_disp=48)
    warped = warp_right_to_left(sample.right, sample.disp)
    error = np.abs(warped - sample.left.astype(np.float32)).mean(axis=2)
    noc = sample.noc_mask
    assert error[noc].mean() < 2.0  # intensity levels of 255: interpolation of band-limited textures + rounding
    assert np.median(error[noc]) <= 1.0
    # The occluded pixels are where the views genuinely differ (a control that the test can fail).
    if (~noc).sum() > 200:
        assert error[~noc].mean() > error[noc].mean()


@pytest.mark.parametrize("index", range(8))
def test_left_right_check_recovers_the_occlusion_mask(index):
    sample = generate_stereo_sample(index, seed=5, height=96, width=192, max_disp=48)
    occluded_lr = lr_consistency_occlusion(sample.disp, sample.disp_right)
    agreement = (occluded_lr == ~sample.noc_mask).mean()
    assert agreement >= 0.99


def test_scenes_are_varied():
    fractions, ranges = [], []
    for index in range(12):
        sample = generate_stereo_sample(index, seed=0, **SMALL)
        fractions.append(1.0 - sample.noc_mask.mean())
        ranges.append(sample.disp.max() - sample.disp.min())
    assert max(fractions) > 0.03  # real occlusions happen
    assert np.std(fractions) > 0.005
    assert max(ranges) > 10  # slanted planes and layers span the disparity range


def test_textureless_and_textured_layers_exist():
    textureless = textured = 0
    for index in range(20):
        sample = generate_stereo_sample(index, seed=0, **SMALL)
        # 3x3 patches with zero variance in the left image mark constant-colour regions.
        gray = sample.left.astype(np.float32).mean(axis=2)
        local = np.abs(np.diff(gray, axis=1))
        textureless += (local == 0).mean() > 0.2
        textured += (local > 2).mean() > 0.2
    assert textureless >= 1 and textured >= 5


def test_dataset_wraps_the_generator():
    dataset = SyntheticStereoDataset(3, split="val", seed=4, **SMALL)
    assert len(dataset) == 3 and dataset.names == ["val/000000", "val/000001", "val/000002"]
    sample = dataset[1]
    reference = generate_stereo_sample(1, seed=4, stream=1, **SMALL)
    np.testing.assert_array_equal(sample.left, reference.left)
    assert sample.name == "val/000001"
    with pytest.raises(IndexError):
        dataset[3]


@pytest.mark.parametrize(
    "kwargs",
    [{"height": 4}, {"max_disp": 1}, {"seed": -1}, {"min_shapes": 5, "max_shapes": 2}],
    ids=["tiny", "max-disp", "seed", "shapes"],
)
def test_invalid_parameters_fail_at_construction(kwargs):
    with pytest.raises(DataError):
        SyntheticStereoDataset(2, **{**SMALL, **kwargs})


def test_generation_speed_256x512():
    generate_stereo_sample(0)  # warm-up
    start = time.perf_counter()
    for index in range(1, 4):
        generate_stereo_sample(index, height=256, width=512, max_disp=64)
    per_sample = (time.perf_counter() - start) / 3
    # Target 0.2 s on one free core (measured ~0.05 s); the bound is loose because the CI CPU is shared.
    assert per_sample < 1.0


def test_command_line_writes_both_layouts(tmp_path, capsys):
    args = ["--num", "3", "--num-test", "1", "--height", "32", "--width", "64", "--max-disp", "16"]
    assert main(["write", "--layout", "sceneflow", "--out", str(tmp_path / "sf"), *args]) == 0
    assert main(["write", "--layout", "kitti", "--out", str(tmp_path / "kt"), *args]) == 0
    assert "wrote 3 training and 1 test pairs" in capsys.readouterr().out
    assert (tmp_path / "sf/FlyingThings3D/frames_cleanpass/TRAIN/A/0000/left/0006.png").is_file()
    assert (tmp_path / "sf/FlyingThings3D/disparity/TRAIN/A/0000/right/0006.pfm").is_file()
    assert (tmp_path / "sf/FlyingThings3D/frames_cleanpass/TEST/A/0000/right/0006.png").is_file()
    assert (tmp_path / "kt/training/disp_noc_0/000002_10.png").is_file()
    assert (tmp_path / "kt/testing/image_3/000000_10.png").is_file()
    assert main(["write", "--layout", "kitti", "--out", str(tmp_path / "x"), "--num", "1", "--density", "0"]) == 2


def test_command_line_bench(capsys):
    assert main(["bench", "--num", "1", "--height", "32", "--width", "64", "--max-disp", "16"]) == 0
    assert "ms per sample" in capsys.readouterr().out
