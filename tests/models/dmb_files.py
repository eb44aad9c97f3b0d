"""Files in the authors' AcfNet layout (DenseMatchingBenchmark) with random tensors, for the import tests."""

from __future__ import annotations

import re
from collections import OrderedDict
from pathlib import Path

import torch

#: the authors' state dict at D = 192 (name, shape, dtype), written from their scene_flow_adaptive model.
TSV = Path(__file__).resolve().parent / "data" / "dmb_acfnet_adaptive_state_dict.tsv"
SMALL_POOLS = (8, 4, 2, 1)   # pools have no tensors; 8 fits the 8×16 feature map of a 32×64 input
#: the nine convolutions with a bias before a BatchNorm (416 values).
BIASES_BEFORE_BN = [
    "backbone.layer2.0.downsample.0.bias", "backbone.layer3.0.downsample.0.bias",
    *(f"cost_processor.aggregator.{n}.0.bias" for n in ("dres0.0", "dres0.1", "dres1.0", "dres1.1",
                                                         "classif1.0", "classif2.0", "classif3.0")),
]


def dmb_layout(max_disp: int = 192) -> list[tuple[str, list[int], str]]:
    """The tsv's rows, with the D-dependent shapes (CENet width D//3, soft-argmin weight) at ``max_disp``."""
    rows = []
    for line in TSV.read_text().splitlines():
        name, shape, dtype = line.split("\t")
        dims = [int(v) for v in re.findall(r"\d+", shape)]
        if name.startswith("cmn."):
            dims = [{192: max_disp, 64: max_disp // 3}.get(v, v) for v in dims]
        elif name.startswith("disp_predictor."):
            dims = [max_disp if v == 192 else v for v in dims]
        rows.append((name, dims, dtype))
    return rows


def random_dmb_state(max_disp: int = 192, seed: int = 0) -> OrderedDict[str, torch.Tensor]:
    """Random tensors in the authors' layout: plausible BN statistics, He-scaled convs, large pre-BN biases."""
    gen = torch.Generator().manual_seed(seed)
    state: OrderedDict[str, torch.Tensor] = OrderedDict()
    for name, shape, dtype in dmb_layout(max_disp):
        if dtype == "int64":
            tensor = torch.tensor(1234, dtype=torch.int64)
        elif name == "disp_predictor.disp_regression.weight":
            tensor = torch.arange(max_disp, dtype=torch.float32).view(shape)
        elif name.endswith("running_var"):
            tensor = torch.rand(shape, generator=gen) + 0.5
        elif name in BIASES_BEFORE_BN:
            tensor = torch.randn(shape, generator=gen)        # large: a wrong fold would show
        elif name.endswith(("running_mean", ".bias")):
            tensor = 0.1 * torch.randn(shape, generator=gen)
        elif len(shape) == 1:
            tensor = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        else:
            fan_in = 1
            for v in shape[1:]:
                fan_in *= v
            tensor = torch.randn(shape, generator=gen) * (1.0 / fan_in) ** 0.5
        state[name] = tensor
    return state


def mmcv_payload(state: dict[str, torch.Tensor], prefix: str = "") -> dict:
    """What mmcv 1.3.5's ``save_checkpoint`` writes: meta (plain values), state dict, optimizer state."""
    param = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.RMSprop([param], lr=0.001)
    param.grad = torch.ones(3)
    optimizer.step()
    meta = {"epoch": 10, "iter": 123450, "mmcv_version": "1.3.5", "time": "Mon Mar  2 10:11:12 2020"}
    return {"meta": meta, "state_dict": OrderedDict((prefix + k, v) for k, v in state.items()),
            "optimizer": optimizer.state_dict()}


