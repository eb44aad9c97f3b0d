"""FastDeconvUpsample == nn.ConvTranspose3d(1, 1, 8, stride=4, padding=2, bias=False); TrilinearUpsample ==
F.interpolate(trilinear). Forward, backward, bands, dtypes, state dicts."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from acfnet.bench.upsample import run_case
from acfnet.models.upsample import (
    FastDeconvUpsample,
    TrilinearUpsample,
    axis_taps,
    window_matrix,
    window_matrix_index,
)
from tests.models.upsample_bands import UpsampledBand, iter_bands

SHAPES = [(2, 1, 3, 5, 7), (1, 1, 1, 1, 1), (1, 1, 2, 1, 3), (3, 1, 4, 6, 2), (1, 1, 5, 8, 9)]


def reference(x: torch.Tensor, weight: torch.Tensor, stride: int = 4) -> torch.Tensor:
    return F.conv_transpose3d(x, weight, stride=stride, padding=stride // 2)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max abs difference relative to the max magnitude of b."""
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-300)).item()


def forward_and_grads(module: FastDeconvUpsample, x: torch.Tensor, grad: torch.Tensor, **kwargs):
    x = x.detach().clone().requires_grad_()
    module.zero_grad(set_to_none=True)
    out = module(x, **kwargs)
    out.backward(grad)
    return out.detach(), x.grad, module.weight.grad.clone()


def reference_and_grads(weight: torch.Tensor, x: torch.Tensor, grad: torch.Tensor):
    x = x.detach().clone().requires_grad_()
    w = weight.detach().clone().requires_grad_()
    out = reference(x, w)
    out.backward(grad)
    return out.detach(), x.grad, w.grad


@pytest.fixture
def module64() -> FastDeconvUpsample:
    torch.manual_seed(1)
    module = FastDeconvUpsample().double()
    with torch.no_grad():
        module.weight.normal_()
    return module


# --- exactness --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
def test_float64_forward_backward_match_conv_transpose(module64: FastDeconvUpsample, shape):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(shape, dtype=torch.float64, generator=gen)
    grad = torch.randn(shape[0], 1, 4 * shape[2], 4 * shape[3], 4 * shape[4], dtype=torch.float64, generator=gen)
    out, gx, gw = forward_and_grads(module64, x, grad)
    ref, rgx, rgw = reference_and_grads(module64.weight, x, grad)
    assert out.shape == ref.shape and out.is_contiguous()
    assert rel_err(out, ref) < 1e-12
    assert rel_err(gx, rgx) < 1e-12
    assert rel_err(gw, rgw) < 1e-12


@pytest.mark.parametrize("shape", SHAPES[:3])
def test_float32_forward_backward_match_conv_transpose(shape):
    torch.manual_seed(3)
    module = FastDeconvUpsample()
    x = torch.randn(shape)
    grad = torch.randn(shape[0], 1, 4 * shape[2], 4 * shape[3], 4 * shape[4])
    out, gx, gw = forward_and_grads(module, x, grad)
    ref, rgx, rgw = reference_and_grads(module.weight.double(), x.double(), grad.double())
    assert out.dtype == torch.float32
    assert rel_err(out, ref) < 1e-5
    assert rel_err(gx, rgx) < 1e-5
    assert rel_err(gw, rgw) < 1e-5


def test_axis_taps_give_two_taps_per_phase_and_use_every_kernel_index_once():
    """Per axis: output phase r reads window offsets t with kernel index j = s(1 − t) + r + s/2 (conventions: stride s,
    kernel 2s, padding s/2); each phase has exactly two taps and the 2s kernel indices are each used once."""
    for s in (2, 4, 6):
        taps = axis_taps(s)
        used = [j for row in taps for j in row if j >= 0]
        assert all(sum(j >= 0 for j in row) == 2 for row in taps)
        assert sorted(used) == list(range(2 * s))
    assert axis_taps(4) == [[6, 2, -1], [7, 3, -1], [-1, 4, 0], [-1, 5, 1]]


@pytest.mark.parametrize("chunk", [1, 2, 3, 4])
def test_window_matrix_holds_each_weight_entry_in_the_documented_place(chunk):
    """Entry ((t1, t2, u), (r1, r2, e, r3)) is w[j1, j2, j3] (axes permuted to the memory order), j = taps[r][t]
    with t3 = u − e; every output column has 8 taps; every weight entry appears chunk times (once per e)."""
    s = 4
    weight = torch.arange(1, 513, dtype=torch.float64).reshape(1, 1, 8, 8, 8)
    taps = axis_taps(s)
    for axes in [(0, 1, 2), (1, 2, 0)]:
        matrix = window_matrix(weight, s, chunk, axes).reshape(3, 3, chunk + 2, s, s, chunk, s)
        permuted = weight[0, 0].permute(*axes)
        assert ((matrix != 0).sum(dim=(0, 1, 2)) == 8).all()
        values, counts = matrix[matrix != 0].unique(return_counts=True)
        assert values.tolist() == list(range(1, 513)) and (counts == chunk).all()
        entries = [(1, 1, 1, 0, 0, 0, 0), (0, 2, min(3, chunk + 1), 1, 3, 1 % chunk, 2), (2, 0, 2, 3, 0, 0, 3)]
        for t1, t2, u, r1, r2, e, r3 in entries:
            t3 = u - e
            j = [taps[r1][t1], taps[r2][t2], taps[r3][t3] if 0 <= t3 <= 2 else -1]
            expected = permuted[j[0], j[1], j[2]] if min(j) >= 0 else 0.0
            assert matrix[t1, t2, u, r1, r2, e, r3] == expected
    assert window_matrix_index(s, chunk).shape == (9 * (chunk + 2), s**3 * chunk)


def test_stride_2_generalisation_matches():
    torch.manual_seed(4)
    module = FastDeconvUpsample(stride=2).double()
    assert module.weight.shape == (1, 1, 4, 4, 4)
    x = torch.randn(2, 1, 3, 4, 5, dtype=torch.float64)
    assert rel_err(module(x), reference(x, module.weight, stride=2)) < 1e-12


@settings(max_examples=25, deadline=None)
@given(batch=st.integers(1, 2), d=st.integers(1, 5), h=st.integers(1, 6), w=st.integers(1, 6),
       chunk_rows=st.one_of(st.none(), st.integers(1, 30)), seed=st.integers(0, 2**16))
def test_property_random_shapes_and_bands_match(batch, d, h, w, chunk_rows, seed):
    gen = torch.Generator().manual_seed(seed)
    module = FastDeconvUpsample().double()
    with torch.no_grad():
        module.weight.copy_(torch.randn(1, 1, 8, 8, 8, dtype=torch.float64, generator=gen))
    x = torch.randn(batch, 1, d, h, w, dtype=torch.float64, generator=gen)
    out = module(x, chunk_rows=chunk_rows)
    assert out.shape == (batch, 1, 4 * d, 4 * h, 4 * w)
    assert rel_err(out, reference(x, module.weight)) < 1e-12


def test_gradcheck_float64_tiny():
    torch.manual_seed(5)
    module = FastDeconvUpsample().double()
    x = torch.randn(1, 1, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    weight = module.weight.detach().clone().requires_grad_()

    def apply(x_in, w_in, chunk_rows):
        return torch.func.functional_call(module, {"weight": w_in}, (x_in,), {"chunk_rows": chunk_rows})

    # fast_mode: random projections of the Jacobian (the full one has 524 × 768 entries).
    assert torch.autograd.gradcheck(lambda a, b: apply(a, b, None), (x, weight), fast_mode=True)
    assert torch.autograd.gradcheck(lambda a, b: apply(a, b, 4), (x, weight), fast_mode=True)  # 3 bands
    # Full Jacobian w.r.t. the input on an even smaller volume, across a band boundary.
    x_small = torch.randn(1, 1, 1, 2, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: apply(a, module.weight, 4), (x_small,))


# --- bands ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("chunk_rows", [1, 4, 5, 8, 13, 1000])
def test_chunked_equals_unchunked_forward_and_backward(module64: FastDeconvUpsample, chunk_rows):
    x = torch.randn(2, 1, 3, 5, 4, dtype=torch.float64)
    grad = torch.randn(2, 1, 12, 20, 16, dtype=torch.float64)
    whole = forward_and_grads(module64, x, grad)
    banded = forward_and_grads(module64, x, grad, chunk_rows=chunk_rows)
    for a, b in zip(whole, banded):
        assert rel_err(b, a) < 1e-12
    with torch.no_grad():
        assert rel_err(module64(x, chunk_rows=chunk_rows), whole[0]) < 1e-12


def test_auto_bands_are_used_and_exact(module64: FastDeconvUpsample):
    """A tiny auto_band_bytes forces one input row per band in the default call: still exact."""
    x = torch.randn(1, 1, 3, 7, 5, dtype=torch.float64)
    ref = reference(x, module64.weight)
    module64.auto_band_bytes = 1
    assert module64._rows_per_band(x, None, torch.float64) == 1
    assert rel_err(module64(x), ref) < 1e-12
    module64.auto_band_bytes = 16 * 2**20
    assert module64._rows_per_band(x, None, torch.float64) >= 7
    assert module64._rows_per_band(x, 9, torch.float64) == 3


@pytest.mark.parametrize("upsampler", [FastDeconvUpsample().double(), TrilinearUpsample(True),
                                       TrilinearUpsample(False)], ids=["deconv", "tri-ac", "tri"])
@pytest.mark.parametrize("chunk_rows,halo", [(6, 0), (6, 1), (4, 3), (7, 2), (100, 1)])
def test_iter_bands_tile_the_volume_with_halo(upsampler, chunk_rows, halo):
    x = torch.randn(2, 1, 3, 5, 4, dtype=torch.float64)
    full = upsampler(x)
    bands = list(iter_bands(upsampler, x, chunk_rows, halo=halo))
    assert all(isinstance(b, UpsampledBand) for b in bands)
    covered = [r for b in bands for r in range(b.rows.start, b.rows.stop)]
    assert covered == list(range(full.shape[3]))  # tile [0, H) without overlap, in order
    for b in bands:
        lo, hi = max(b.rows.start - halo, 0), min(b.rows.stop + halo, full.shape[3])
        assert b.output.shape == (2, 1, full.shape[2], hi - lo, full.shape[4])
        assert rel_err(b.output, full[:, :, :, lo:hi, :]) < 1e-12
        assert rel_err(b.output[:, :, :, b.core, :], full[:, :, :, b.rows, :]) < 1e-12


def test_bandwise_3x3_head_equals_full_volume_head(module64: FastDeconvUpsample):
    """The consumer pattern: a CENet-like Conv2d(D -> 3, 3×3, padding 1) run per band with halo=1."""
    torch.manual_seed(6)
    x = torch.randn(1, 1, 2, 4, 3, dtype=torch.float64)
    head = nn.Conv2d(8, 3, 3, padding=1).double()
    full = head(module64(x).squeeze(1))
    parts = [head(b.output.squeeze(1))[:, :, b.core, :] for b in iter_bands(module64, x, 5, halo=1)]
    assert rel_err(torch.cat(parts, dim=2), full) < 1e-12


def test_bands_are_differentiable(module64: FastDeconvUpsample):
    x = torch.randn(1, 1, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    total = sum((b.output[:, :, :, b.core, :] ** 2).sum() for b in iter_bands(module64, x, 5, halo=1))
    (gx,) = torch.autograd.grad(total, x)
    (rx,) = torch.autograd.grad((reference(x, module64.weight) ** 2).sum(), x)
    assert rel_err(gx, rx) < 1e-12


# --- parameters, state dicts ------------------------------------------------------------------------------


def test_same_parameter_init_and_state_dict_as_conv_transpose():
    torch.manual_seed(7)
    conv = nn.ConvTranspose3d(1, 1, 8, stride=4, padding=2, bias=False)
    torch.manual_seed(7)
    fast = FastDeconvUpsample()
    assert [n for n, _ in fast.named_parameters()] == ["weight"]
    assert list(fast.state_dict()) == list(conv.state_dict()) == ["weight"]
    assert torch.equal(fast.weight, conv.weight)  # same RNG use: same default init
    bound = 1 / 512**0.5
    assert fast.weight.abs().max() <= bound


def test_state_dict_interchange_both_ways():
    torch.manual_seed(8)
    conv = nn.ConvTranspose3d(1, 1, 8, stride=4, padding=2, bias=False)
    fast = FastDeconvUpsample()
    fast.load_state_dict(conv.state_dict())
    x = torch.randn(1, 1, 2, 3, 4)
    assert rel_err(fast(x), conv(x).detach()) < 1e-5
    with torch.no_grad():
        fast.weight.normal_()
    conv.load_state_dict(fast.state_dict())
    assert torch.equal(conv.weight, fast.weight)


def test_trilinear_has_no_parameters():
    assert list(TrilinearUpsample(True).state_dict()) == []


# --- dtypes, autocast, memory format ----------------------------------------------------------------------


def test_bf16_autocast_within_one_bf16_rounding_of_fp32():
    """Under autocast(bf16) the output is bf16 like nn.ConvTranspose3d's, computed in fp32 and rounded once:
    |out − fp32| ≤ 2⁻⁸·|fp32| elementwise (bf16 unit roundoff). Gradients stay within 2e-2 relative."""
    torch.manual_seed(9)
    module = FastDeconvUpsample()
    x = torch.randn(2, 1, 3, 4, 5, requires_grad=True)
    exact = reference(x.detach().double(), module.weight.detach().double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module(x)
        ref_bf16 = nn.functional.conv_transpose3d(x, module.weight, stride=4, padding=2)
    assert out.dtype == ref_bf16.dtype == torch.bfloat16
    assert ((out.double() - exact).abs() <= 2**-8 * exact.abs() + 1e-7).all()
    grad = torch.randn_like(exact)
    out.backward(grad.to(torch.bfloat16))
    _, rgx, rgw = reference_and_grads(module.weight.double(), x.double(), grad)
    assert x.grad.dtype == torch.float32 and module.weight.grad.dtype == torch.float32
    assert rel_err(x.grad, rgx) < 2e-2 and rel_err(module.weight.grad, rgw) < 2e-2


def test_bf16_module_and_input_without_autocast():
    torch.manual_seed(10)
    module = FastDeconvUpsample()
    x = torch.randn(1, 1, 2, 3, 4)
    exact = reference(x.double(), module.weight.detach().double())
    module_bf16 = module.to(torch.bfloat16)
    out = module_bf16(x.to(torch.bfloat16))
    assert out.dtype == torch.bfloat16
    assert rel_err(out, exact) < 3e-2  # inputs and weights themselves rounded to bf16


def test_fp64_under_autocast_stays_fp64(module64: FastDeconvUpsample):
    x = torch.randn(1, 1, 2, 2, 2, dtype=torch.float64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module64(x)
    assert out.dtype == torch.float64 and rel_err(out, reference(x, module64.weight)) < 1e-12


def test_channels_last_3d_input(module64: FastDeconvUpsample):
    x = torch.randn(2, 1, 3, 4, 5, dtype=torch.float64).contiguous(memory_format=torch.channels_last_3d)
    grad = torch.randn(2, 1, 12, 16, 20, dtype=torch.float64)
    out, gx, gw = forward_and_grads(module64, x, grad)
    ref, rgx, rgw = reference_and_grads(module64.weight, x, grad)
    assert out.is_contiguous()
    assert rel_err(out, ref) < 1e-12 and rel_err(gx, rgx) < 1e-12 and rel_err(gw, rgw) < 1e-12


def test_non_contiguous_output_gradient(module64: FastDeconvUpsample):
    """Gradients arriving as expanded / permuted views (e.g. from .sum() or a transpose) work."""
    x = torch.randn(1, 1, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    (gx,) = torch.autograd.grad(module64(x).transpose(3, 4).sum(), x)
    (rx,) = torch.autograd.grad(reference(x, module64.weight).sum(), x)
    assert rel_err(gx, rx) < 1e-12


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_conv_transpose():
    torch.manual_seed(11)
    module = FastDeconvUpsample().cuda()
    x = torch.randn(2, 1, 3, 5, 7, device="cuda", requires_grad=True)
    out = module(x)
    ref = reference(x, module.weight)
    assert rel_err(out, ref) < 1e-5
    with torch.autocast("cuda", dtype=torch.bfloat16):
        assert module(x).dtype == torch.bfloat16


# --- errors -----------------------------------------------------------------------------------------------


def test_errors_name_the_layout_and_fix():
    module = FastDeconvUpsample()
    with pytest.raises(ValueError, match=r"\[B, 1, d, h, w\]"):
        module(torch.randn(1, 4, 4, 4))
    with pytest.raises(ValueError, match=r"\[B, 1, d, h, w\]"):
        module(torch.randn(1, 2, 4, 4, 4))
    with pytest.raises(ValueError, match="size=None"):
        module(torch.randn(1, 1, 2, 2, 2), size=(8, 8, 9))
    with pytest.raises(ValueError, match="chunk_rows"):
        module(torch.randn(1, 1, 2, 2, 2), chunk_rows=0)
    with pytest.raises(TypeError, match=r"\.to\(torch\.float64\)"):
        module(torch.randn(1, 1, 2, 2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="even"):
        FastDeconvUpsample(stride=3)
    with pytest.raises(ValueError, match="halo"):
        next(iter_bands(module, torch.randn(1, 1, 2, 2, 2), 4, halo=-1))
    with pytest.raises(ValueError, match="size must be"):
        TrilinearUpsample(False)(torch.randn(1, 1, 2, 2, 2), size=(8, 8))


def test_explicit_matching_size_is_accepted(module64: FastDeconvUpsample):
    x = torch.randn(1, 1, 2, 3, 4, dtype=torch.float64)
    assert module64(x, size=(8, 12, 16)).shape == (1, 1, 8, 12, 16)


# --- trilinear --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("align_corners", [True, False])
@pytest.mark.parametrize("size", [None, (12, 20, 28), (9, 17, 30)])
def test_trilinear_matches_interpolate(align_corners, size):
    x = torch.randn(2, 1, 3, 5, 7, dtype=torch.float64)
    up = TrilinearUpsample(align_corners)
    ref = F.interpolate(x, size=size or (12, 20, 28), mode="trilinear", align_corners=align_corners)
    out = up(x, size=size, chunk_rows=3)
    assert out.is_contiguous() and torch.equal(out, ref)
    band_rows = torch.cat([b.output[:, :, :, b.core, :] for b in iter_bands(up, x, 3, halo=1, size=size)], 3)
    assert rel_err(band_rows, ref) < 1e-12


def test_trilinear_bands_bf16_input_keep_dtype():
    x = torch.randn(1, 1, 2, 3, 4).to(torch.bfloat16)
    up = TrilinearUpsample(False)
    full = up(x)
    band = next(iter_bands(up, x, 4))
    assert band.output.dtype == full.dtype == torch.bfloat16
    assert rel_err(band.output, full[:, :, :, :4, :]) < 1e-2


# --- benchmark plumbing -----------------------------------------------------------------------------------


@pytest.mark.parametrize("impl", ["FastDeconvUpsample", "ConvTranspose3d"])
def test_bench_one_runs_tiny(impl):
    row = run_case({"impl": impl, "shape": [1, 1, 2, 3, 4], "precision": "bf16", "backward": True, "repeat": 1})
    assert row["best_s"] > 0 and row["median_s"] >= row["best_s"] and row["peak_rss_growth_mib"] >= 0


@pytest.mark.parametrize("shape", [(2, 1, 4, 3, 5), (1, 1, 3, 2, 2), (1, 1, 5, 3, 1), (2, 1, 6, 4, 3)])
@pytest.mark.parametrize("chunk_rows", [None, 4, 7])
def test_channels_last_output_is_the_same_function_in_the_other_layout(module64: FastDeconvUpsample, shape,
                                                                       chunk_rows):
    """use_channels_last(): squeeze(1) of the output is a channels_last [B, D, H, W] (D innermost) with the
    values and gradients of ConvTranspose3d, for D chunk lengths 4, 3, 5 → 1, 6 → 3 of the innermost axis."""
    gen = torch.Generator().manual_seed(13)
    x = torch.randn(shape, dtype=torch.float64, generator=gen)
    grad = torch.randn(shape[0], 1, *(4 * n for n in shape[2:]), dtype=torch.float64, generator=gen)
    ref, rgx, rgw = reference_and_grads(module64.weight, x, grad)
    module64.use_channels_last()
    out, gx, gw = forward_and_grads(module64, x, grad, chunk_rows=chunk_rows)
    assert out.squeeze(1).is_contiguous(memory_format=torch.channels_last) and out.stride(2) == 1
    assert rel_err(out, ref) < 1e-12 and rel_err(gx, rgx) < 1e-12 and rel_err(gw, rgw) < 1e-12
    bands = list(iter_bands(module64, x, 5, halo=1))
    assert rel_err(torch.cat([b.output[:, :, :, b.core] for b in bands], 3), ref) < 1e-12


def test_first_call_under_inference_mode_does_not_break_training_later():
    """The cached window-matrix index built during an inference_mode evaluation is a normal tensor."""
    from acfnet.models import upsample

    upsample._WINDOW_INDEX.clear()
    module = FastDeconvUpsample()
    x = torch.randn(1, 1, 4, 2, 3)
    with torch.inference_mode():
        module(x)
    out = module(x.requires_grad_())
    out.sum().backward()
    assert x.grad is not None and module.weight.grad is not None
