"""DataConfig validation and build_dataset for every dataset kind."""

from __future__ import annotations

import dataclasses
import typing

import numpy as np
import pytest
import torch

from acfnet.data import DataConfig, SyntheticConfig, build_dataset, make_loader
from acfnet.errors import ConfigError, DataError

TINY = SyntheticConfig(height=32, width=64, num_train=3, num_val=2, num_test=1, max_disp=16)


def _cfg(**kwargs) -> DataConfig:
    return DataConfig(**{"crop": (16, 32), "synthetic": dataclasses.replace(TINY), **kwargs})


def test_defaults_validate_and_fields_are_typed_plain_dataclasses():
    DataConfig().validate()
    hints = typing.get_type_hints(DataConfig)
    assert hints["crop"] == tuple[int, int] and hints["synthetic"] is SyntheticConfig
    assert hints["root"] == (str | None) and hints["max_disp"] == (int | None)
    for f in dataclasses.fields(DataConfig):
        assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"dataset": "cityscapes"}, "data.dataset"),
        ({"dataset": "kitti2015"}, "data.root"),
        ({"sceneflow_pass": "dirty"}, "data.sceneflow_pass"),
        ({"kitti_gt": "all"}, "data.kitti_gt"),
        ({"middlebury_resolution": "X"}, "data.middlebury_resolution"),
        ({"crop": (16,)}, "data.crop"),
        ({"crop": (20, 32)}, "data.crop"),
        ({"crop": (64, 64)}, "data.crop"),  # larger than the 32x64 synthetic images
        ({"num_workers": -1}, "data.num_workers"),
        ({"num_workers": True}, "data.num_workers"),
        ({"max_disp": 1}, "data.max_disp"),
        ({"train_split": "bogus"}, "data.train_split"),
        ({"val_split": ""}, "data.val_split"),
        ({"synthetic": SyntheticConfig(height=4)}, "data.synthetic.height"),
        ({"synthetic": SyntheticConfig(num_train=0)}, "data.synthetic.num_train"),
        ({"synthetic": SyntheticConfig(min_shapes=3, max_shapes=1)}, "data.synthetic.max_shapes"),
    ],
)
def test_bad_values_name_the_key(changes, key):
    with pytest.raises(ConfigError) as info:
        _cfg(**changes).validate()
    assert info.value.key == key
    assert str(info.value).startswith(key)


def test_prefix_is_used():
    with pytest.raises(ConfigError) as info:
        _cfg(num_workers=-2).validate(prefix="eval.data")
    assert info.value.key == "eval.data.num_workers"


def test_crop_error_suggests_a_fix():
    with pytest.raises(ConfigError, match=r"try \[32, 512\]"):
        DataConfig(crop=(20, 500)).validate()


def test_build_synthetic_roles():
    cfg = _cfg()
    train, val, test = (build_dataset(cfg, role) for role in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (3, 2, 1)
    item = train[0]
    assert item["left"].shape == (3, 16, 32) and item["pad"].tolist() == [0, 0]
    assert val[0]["left"].shape == (3, 32, 64)
    assert float(torch.nan_to_num(item["disp"], nan=0).max()) <= 15  # data.synthetic.max_disp = 16
    assert val[0]["name"] == "val/000000" and test[0]["name"] == "test/000000"
    with pytest.raises(ConfigError, match="split"):
        build_dataset(cfg, "holdout")


def test_synthetic_max_disp_falls_back_to_data_then_model():
    synthetic = dataclasses.replace(TINY, max_disp=None, num_train=8)
    from_model = build_dataset(_cfg(synthetic=synthetic), "val", max_disp=8)
    assert max(float(torch.nan_to_num(from_model[i]["disp"]).max()) for i in range(2)) <= 7
    from_data = build_dataset(_cfg(synthetic=synthetic, max_disp=12), "val", max_disp=8)
    assert from_data.max_disp == 12


def test_build_real_datasets_and_missing_roots(tmp_path, sceneflow_root, kitti_root):
    sceneflow = build_dataset(_cfg(dataset="sceneflow", root=str(sceneflow_root)), "test")
    assert len(sceneflow) == 4 and sceneflow[0]["left"].shape == (3, 48, 96)
    assert "disp_right" in sceneflow[0]
    kitti = build_dataset(
        _cfg(dataset="kitti2015", root=str(kitti_root), val_split=str(kitti_root / "splits/val.txt")), "val"
    )
    assert kitti.names == ["000005_10"] and kitti[0]["noc_mask"].shape == (48, 96)
    for kind, expected in (
        ("sceneflow", "Scene Flow root"),
        ("kitti2015", "KITTI 2015 root"),
        ("kitti2012", "KITTI 2012 root"),
        ("middlebury", "Middlebury root"),
    ):
        missing = tmp_path / "absent"
        with pytest.raises(DataError, match=f"{expected} {missing} does not exist"):
            build_dataset(_cfg(dataset=kind, root=str(missing)), "train")


def test_build_passes_each_dataset_option(tmp_path, sceneflow_root, kitti_root):
    """The data.* options of each dataset reach its constructor (pass, right disparity, gt map, resolution)."""
    sceneflow = build_dataset(
        _cfg(dataset="sceneflow", root=str(sceneflow_root), load_right_disparity=False, test_split="driving"), "test"
    )
    assert sceneflow.pass_name == "cleanpass" and not sceneflow.load_right_disparity
    assert sceneflow.names[0].startswith("driving/") and "disp_right" not in sceneflow[0]
    with pytest.raises(DataError, match="frames_finalpass"):
        build_dataset(_cfg(dataset="sceneflow", root=str(sceneflow_root), sceneflow_pass="finalpass"), "test")
    kitti = build_dataset(_cfg(dataset="kitti2015", root=str(kitti_root), kitti_gt="noc", train_split="all"), "train")
    assert kitti.gt == "noc" and kitti.year == 2015 and len(kitti) == len(kitti.names) > 1
    (tmp_path / "trainingQ").mkdir()
    with pytest.raises(DataError, match="trainingQ"):
        build_dataset(_cfg(dataset="middlebury", root=str(tmp_path), middlebury_resolution="Q"), "val")


def test_build_motorcycle():
    pytest.importorskip("skimage", reason="scikit-image is not installed")
    dataset = build_dataset(_cfg(dataset="motorcycle"), "test")
    assert len(dataset) == 1 and dataset[0]["pad"].tolist() == [12, 11]


def test_end_to_end_loader_from_config(kitti_root):
    cfg = _cfg(dataset="kitti2015", root=str(kitti_root), train_split="all")
    loader = make_loader(build_dataset(cfg, "train"), batch_size=3, shuffle=True, num_workers=0, seed=0)
    batch = next(iter(loader))
    assert batch["left"].shape == (3, 3, 16, 32) and batch["disp"].shape == (3, 16, 32)
    known = torch.isfinite(batch["disp"])
    assert 0 < known.float().mean() < 0.5 and np.all(batch["disp"][known].numpy() >= 0)
