"""make_loader: batches in the documented layout, errors that name the sample, reproducible seeds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acfnet.data.loader import NamedErrorDataset, make_loader
from acfnet.data.synthetic import SyntheticStereoDataset
from acfnet.data.transforms import TrainTransform
from acfnet.errors import DataError

SMALL = {"height": 32, "width": 64, "max_disp": 16}


class _Failing(SyntheticStereoDataset):
    """Sample 3 fails the way a corrupt file would."""

    def load(self, index):
        if index == 3:
            raise ValueError("simulated decode failure")
        return super().load(index)


def test_batches_have_the_documented_layout():
    dataset = SyntheticStereoDataset(5, transform=TrainTransform((16, 32)), **SMALL)
    loader = make_loader(dataset, batch_size=2, shuffle=False, num_workers=0, seed=0, drop_last=True)
    batches = list(loader)
    assert len(batches) == 2
    batch = batches[0]
    assert batch["left"].shape == (2, 3, 16, 32) and batch["left"].dtype == torch.float32
    assert batch["disp"].shape == (2, 16, 32) and batch["disp_right"].shape == (2, 16, 32)
    assert batch["noc_mask"].dtype == torch.bool and batch["pad"].tolist() == [[0, 0], [0, 0]]
    assert batch["name"] == ["train/000000", "train/000001"]


@pytest.mark.parametrize("num_workers", [0, 2])
def test_worker_errors_name_dataset_index_and_sample(num_workers):
    dataset = _Failing(6, transform=TrainTransform((16, 32)), **SMALL)
    loader = make_loader(dataset, batch_size=2, shuffle=False, num_workers=num_workers, seed=0)
    with pytest.raises(DataError) as info:
        list(loader)
    message = str(info.value)
    assert "synthetic[3] (sample 'train/000003')" in message
    assert "ValueError: simulated decode failure" in message


def test_wrapper_forwards_attributes_and_index_errors():
    dataset = SyntheticStereoDataset(2, **SMALL)
    wrapped = NamedErrorDataset(dataset)
    assert wrapped.names == dataset.names and wrapped.sample_name(1) == "train/000001" and len(wrapped) == 2
    with pytest.raises(IndexError):
        wrapped[2]


def _crops(seed: int, num_workers: int) -> list[list[float]]:
    dataset = SyntheticStereoDataset(4, transform=TrainTransform((16, 16)), **SMALL)
    loader = make_loader(dataset, batch_size=2, shuffle=True, num_workers=num_workers, seed=seed)
    return [batch["disp"][:, 0, 0].tolist() + batch["name"] for batch in loader]


def test_same_seed_same_order_and_crops():
    first, second = _crops(3, 2), _crops(3, 2)
    assert first == second
    assert _crops(4, 2) != first


def test_bad_arguments():
    with pytest.raises(DataError, match="batch_size"):
        make_loader(SyntheticStereoDataset(1, **SMALL), batch_size=0, shuffle=False, num_workers=0, seed=0)
    with pytest.raises(DataError, match="num_workers"):
        make_loader(SyntheticStereoDataset(1, **SMALL), batch_size=1, shuffle=False, num_workers=-1, seed=0)


def test_numpy_is_seeded_in_workers():
    class _NumpyDraw(SyntheticStereoDataset):
        def __getitem__(self, index):
            return {
                "left": torch.zeros(3, 1, 1),
                "right": torch.zeros(3, 1, 1),
                "disp": torch.full((1, 1), float(np.random.random())),  # noqa: NPY002 - the legacy global RNG is under test
                "pad": torch.zeros(2, dtype=torch.int64),
                "name": str(index),
            }

    def draws(seed):
        loader = make_loader(_NumpyDraw(4, **SMALL), batch_size=1, shuffle=False, num_workers=2, seed=seed)
        return [float(b["disp"]) for b in loader]

    assert draws(1) == draws(1) and draws(1) != draws(2)
