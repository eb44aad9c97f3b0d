"""The composer: outputs for every backbone × variant, eval mode, chunked inference, the memory-saving
training path, gradients, channels-last and bf16."""

from __future__ import annotations

import pytest
import torch

from acfnet.engine.step import EagerHeadStep, PlainStep, build_step
from acfnet.errors import ConfigError
from acfnet.models.config import ModelConfig
from acfnet.models.stereo import StereoModel, build_model, prepare_model
from acfnet.objective import AcfLoss, LossConfig

from .helpers import BACKBONES, VARIANTS, stereo_pair, tiny_config


def _expected_keys(variant: str) -> set[str]:
    return {"cost", "disp", "confidence_logit", "sigma"} if variant == "adaptive" else {"cost", "disp"}


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_output_shapes_and_keys(backbone: str, variant: str) -> None:
    """The brief's tiny config on a 64×128 input: training = all outputs, eval = the last one only."""
    cfg = ModelConfig(backbone=backbone, variant=variant, max_disp=32, feature_channels=4, agg_channels=4,
                      cenet_channels=4, spp_pools=(8, 4, 2, 1), res_blocks=(1, 1, 1, 1), gcnet_res_blocks=1)
    model = build_model(cfg)
    left, right, _ = stereo_pair(2, 64, 128)
    outputs = model(left, right)
    assert len(outputs) == (3 if backbone == "psmnet" else 1)
    for out in outputs:
        assert set(out) == _expected_keys(variant)
        assert out["cost"].shape == (2, 32, 64, 128)
        for key in set(out) - {"cost"}:
            assert out[key].shape == (2, 64, 128) and out[key].dtype == torch.float32
    if variant == "adaptive":
        sigma = outputs[-1]["sigma"]
        assert float(sigma.detach().min()) >= 1.0 and float(sigma.detach().max()) <= 2.0   # s = 1, eps = 1
    model.eval()
    with torch.no_grad():
        evaluated = model(left, right)
    assert len(evaluated) == 1 and set(evaluated[0]) == _expected_keys(variant)
    torch.testing.assert_close(evaluated[0]["disp"].shape, outputs[-1]["disp"].shape)


def test_eval_builds_only_the_last_full_resolution_volume() -> None:
    model = build_model(tiny_config(variant="adaptive")).eval()
    calls: list[int] = []
    for index, upsampler in enumerate(model.upsample):
        upsampler.register_forward_hook(lambda *_args, index=index: calls.append(index))
    left, right, _ = stereo_pair()
    with torch.no_grad():
        out = model(left, right, keep_cost=False)
    assert calls == [2]
    assert "cost" not in out[0] and set(out[0]) == {"disp", "confidence_logit", "sigma"}


def test_disparity_is_the_soft_argmin_of_the_cost() -> None:
    model = build_model(tiny_config(variant="uniform"))
    left, right, _ = stereo_pair()
    out = model(left, right)[-1]
    prob = torch.softmax(-out["cost"].double(), dim=1)
    expected = (prob * torch.arange(16, dtype=torch.float64).view(1, -1, 1, 1)).sum(1)
    torch.testing.assert_close(out["disp"].double(), expected, rtol=0, atol=1e-4)


@pytest.mark.parametrize(("backbone", "variant", "upsample", "align_corners"), [
    ("psmnet", "adaptive", "deconv", False),
    ("psmnet", "adaptive", "trilinear", True),
    ("psmnet", "baseline", "trilinear", False),
    ("gcnet", "adaptive", "deconv", False),
    ("gcnet", "uniform", "trilinear", False),
])
def test_chunked_inference_equals_one_pass(backbone: str, variant: str, upsample: str, align_corners: bool
                                           ) -> None:
    cfg = tiny_config(backbone=backbone, variant=variant, upsample=upsample, align_corners=align_corners)
    model = build_model(cfg).eval()
    left, right, _ = stereo_pair()
    with torch.no_grad():
        reference = model(left, right)[0]
        for rows in (1, 5, 8):   # one row, bands not aligned to the stride, aligned bands
            model.cfg.inference_chunk_rows = rows
            chunked = model(left, right)[0]
            assert set(chunked) == set(reference)
            for key in reference:
                torch.testing.assert_close(chunked[key], reference[key], rtol=1e-4, atol=1e-4,
                                           msg=f"{key}, rows={rows}")


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_eager_head_step_equals_the_plain_step(backbone: str, variant: str) -> None:
    """EagerHeadStep: same total, terms and gradient of every parameter as loss_fn(model(...)) + backward."""
    cfg = tiny_config(backbone=backbone, variant=variant)
    model = build_model(cfg)
    loss_fn = AcfLoss(LossConfig(), cfg)
    left, right, gt = stereo_pair()
    state = {k: v.clone() for k, v in model.state_dict().items()}

    total, terms = PlainStep(model, loss_fn)(left, right, gt)
    total.backward()
    plain = {n: p.grad.clone() for n, p in model.named_parameters()}
    plain_state = {k: v.clone() for k, v in model.state_dict().items()}

    model.load_state_dict(state)
    model.zero_grad(set_to_none=True)
    eager_total, eager_terms = EagerHeadStep(model, loss_fn)(left, right, gt)
    eager_total.backward()
    torch.testing.assert_close(eager_total, total, rtol=1e-5, atol=1e-6)
    assert set(eager_terms) == set(terms)
    for key in terms:
        torch.testing.assert_close(eager_terms[key], terms[key], rtol=1e-5, atol=1e-6)
    # The eager path computes the soft argmin and the loss in one fused pass (other float32 rounding than the
    # composed ops of the plain path): compare each gradient to 1e-5 of its own scale.
    for name, param in model.named_parameters():
        scale = float(plain[name].abs().max())
        torch.testing.assert_close(param.grad, plain[name], rtol=1e-4, atol=1e-5 * scale + 1e-12, msg=name)
    # BatchNorm running statistics were updated exactly once (no recomputation)
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, plain_state[key], msg=key)
    # the same through the step's forward (what DDP / torch.compile wrappers call)
    model.zero_grad(set_to_none=True)
    via_forward, _ = EagerHeadStep(model, loss_fn).forward(left, right, gt)
    assert via_forward.requires_grad


@pytest.mark.parametrize("backbone", BACKBONES)
def test_forward_returns_one_type_in_training_and_eval(backbone: str) -> None:
    """forward(left, right) → a list of output dicts: every output in training, the last one in eval."""
    cfg = tiny_config(backbone=backbone, variant="adaptive")
    model = build_model(cfg)
    left, right, _ = stereo_pair()
    outputs = model(left, right)
    assert isinstance(outputs, list) and len(outputs) == cfg.num_outputs
    assert all(set(out) == {"cost", "disp", "confidence_logit", "sigma"} for out in outputs)
    model.eval()
    with torch.no_grad():
        evaluated = model(left, right)
    assert isinstance(evaluated, list) and len(evaluated) == 1
    assert set(evaluated[0]) == {"cost", "disp", "confidence_logit", "sigma"}


def test_build_step_picks_the_eager_step_and_checks_sigma_source() -> None:
    """build_step: EagerHeadStep for a StereoModel + AcfLoss with memory_efficient, PlainStep otherwise; a model
    whose s/eps (its reported σ) differ from the loss's is refused."""
    cfg = tiny_config(variant="adaptive")
    loss_fn = AcfLoss(LossConfig(s=2.0, eps=0.5), cfg)
    model = build_model(cfg, s=2.0, eps=0.5)
    assert isinstance(build_step(model, loss_fn, memory_efficient=True), EagerHeadStep)
    assert type(build_step(model, loss_fn, memory_efficient=False)) is PlainStep
    assert type(build_step(model, lambda outputs, gt: (0, {}), memory_efficient=True)) is PlainStep
    with pytest.raises(ConfigError, match="build_model") as info:
        build_step(build_model(cfg), loss_fn, memory_efficient=True)
    assert info.value.key == "loss.s"


def test_gradients_reach_every_parameter_adaptive() -> None:
    cfg = tiny_config(variant="adaptive")
    model = build_model(cfg)
    left, right, gt = stereo_pair()
    # lambda_conf = 0: the CENet still trains, through σ in the focal loss (σ is not detached)
    loss_fn = AcfLoss(LossConfig(lambda_conf=0.0), cfg)
    total, _ = loss_fn(model(left, right), gt)
    total.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert float(param.grad.abs().max()) > 0, name


def test_no_valid_pixel_gives_zero_loss_and_zero_gradients() -> None:
    cfg = tiny_config(variant="adaptive")
    model = build_model(cfg)
    left, right, gt = stereo_pair()
    gt = torch.full_like(gt, float("nan"))
    total, _ = EagerHeadStep(model, AcfLoss(LossConfig(), cfg))(left, right, gt)
    total.backward()
    assert float(total.detach()) == 0.0
    for param in model.parameters():
        assert param.grad is None or float(param.grad.abs().max()) == 0.0


def test_channels_last_gives_the_same_result() -> None:
    model = build_model(tiny_config(variant="adaptive")).eval()
    left, right, _ = stereo_pair()
    with torch.no_grad():
        reference = model(left, right)[0]["disp"]
        model.cfg.channels_last = True
        prepared = prepare_model(model)
        assert isinstance(prepared, StereoModel)
        result = prepared(left, right)[0]["disp"]
    torch.testing.assert_close(result, reference, rtol=1e-4, atol=1e-4)
    assert model.cenet is not None and model.cenet[0].channels_last
    assert model.cenet[0].conv1.weight.is_contiguous(memory_format=torch.channels_last)


def test_channels_last_training_step_has_the_same_gradients() -> None:
    """channels_last 2D features, channels_last_3d volume (index_select build) and aggregation, channels_last
    CENets: same loss and every gradient as the contiguous model. In float64, so that the comparison is not
    limited by float32 rounding through two differently ordered networks."""
    cfg = tiny_config(variant="adaptive")
    left, right, gt = (t.double() for t in stereo_pair())
    grads = []
    for channels_last in (False, True):
        torch.manual_seed(0)
        model = build_model(tiny_config(variant="adaptive", channels_last=channels_last)).double()
        model = prepare_model(model)
        assert model.feature_extraction.firstconv[0][0].weight.is_contiguous(
            memory_format=torch.channels_last if channels_last else torch.contiguous_format)
        total, _ = EagerHeadStep(model, AcfLoss(LossConfig(), cfg))(left, right, gt)
        total.backward()
        grads.append((total.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}))
    torch.testing.assert_close(grads[1][0], grads[0][0], rtol=1e-10, atol=1e-12)
    for name, grad in grads[0][1].items():
        torch.testing.assert_close(grads[1][1][name].contiguous(), grad, rtol=1e-8, atol=1e-10, msg=name)


@pytest.mark.parametrize("device", [
    "cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))])
def test_bf16_step_is_close_to_fp32(device: str) -> None:
    """bf16 autocast (CPU, and CUDA where present): outputs fp32 (losses and soft argmin run in float32), total
    within 5 %."""
    from acfnet.precision import autocast

    cfg = tiny_config(variant="adaptive")
    model = build_model(cfg).to(device)
    loss_fn = AcfLoss(LossConfig(), cfg)
    left, right, gt = (t.to(device) for t in stereo_pair())
    state = {k: v.clone() for k, v in model.state_dict().items()}
    fp32_total, _ = EagerHeadStep(model, loss_fn)(left, right, gt)
    model.load_state_dict(state)
    with autocast("bf16", device):
        outputs = model(left, right)
        bf16_total, _ = loss_fn(outputs, gt)
    assert outputs[-1]["disp"].dtype == torch.float32 and bf16_total.dtype == torch.float32
    bf16_total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    bf16_value, fp32_value = float(bf16_total.detach()), float(fp32_total.detach())
    assert abs(bf16_value - fp32_value) <= 0.05 * abs(fp32_value)


def test_psmnet_input_size_must_be_a_multiple_of_16() -> None:
    model = build_model(tiny_config())
    with pytest.raises(ValueError, match="multiples of 16"):
        model(torch.zeros(1, 3, 36, 64), torch.zeros(1, 3, 36, 64))


def test_spp_pool_larger_than_features_is_named() -> None:
    model = build_model(tiny_config(spp_pools=(64, 8)))
    with pytest.raises(ValueError, match="spp_pools"):
        model(*stereo_pair()[:2])


def test_gcnet_odd_sizes() -> None:
    model = build_model(tiny_config(backbone="gcnet", variant="adaptive")).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 33, 47), torch.randn(1, 3, 33, 47))[0]
    assert out["cost"].shape == (1, 16, 33, 47) and out["sigma"].shape == (1, 33, 47)


def test_compile_without_a_cpu_compiler_warns_and_returns_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """``model.compile`` on a CPU without ``c++`` / ``g++`` on PATH: a RuntimeWarning naming the reason, and the
    uncompiled model itself comes back (nothing half-applied)."""
    import shutil

    monkeypatch.setattr(shutil, "which", lambda name: None)
    model = build_model(tiny_config(compile=True))
    with pytest.warns(RuntimeWarning, match="needs a C\\+\\+ compiler"):
        prepared = prepare_model(model, "cpu")
    assert prepared is model
