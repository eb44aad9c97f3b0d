"""``ModelConfig``: the typed description of a stereo network (backbone × variant × widths × runtime options).

The field names are fixed: sweep files and YAML configs refer to them as ``model.<field>``. Plain data (a YAML
section, a checkpoint's record) becomes a ``ModelConfig`` through the schema layer
(``acfnet.config.from_dict(ModelConfig, data, prefix="model")``) and back with ``acfnet.config.to_dict``; the field
types hold the bounds and choices. ``validate()`` raises :class:`acfnet.errors.ConfigError` naming the dotted key
and what would be valid; ``build_model`` calls it, so a bad config fails at construction, never at step 10,000.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from annotated_types import MinLen

from acfnet.errors import ConfigError
from acfnet.schema import PositiveInt, check_fields

Backbone = Literal["psmnet", "gcnet"]
Variant = Literal["baseline", "uniform", "adaptive"]
UpsampleMode = Literal["auto", "deconv", "trilinear"]
CompileMode = Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"]
#: what PSMNet's third hourglass adds to its up-convolution (``presqu``): official PSMNet / the authors' AcfNet.
Hourglass3Presqu = Literal["pre1", "pre2"]


@dataclass
class ModelConfig:
    """Architecture and runtime options of a :class:`acfnet.models.stereo.StereoModel`.

    Architecture (the defaults are the paper's AcfNet, Table B, with the official PSMNet widths):

    - ``backbone``: ``"psmnet"`` (stacked hourglass, three cumulative outputs) or ``"gcnet"`` (GC-Net,
      Kendall et al. 2017, one output; paper appendix A).
    - ``variant``: ``"baseline"`` (soft argmin + smooth L1 only, as PSMNet / GC-Net), ``"uniform"`` (stereo
      focal loss with a fixed σ, no CENet) or ``"adaptive"`` (CENet predicts σ per pixel, Eq. 5).
    - ``max_disp``: ``D``, the number of full-resolution disparity candidates ``0 … D-1``. PSMNet needs a
      multiple of 16 (``D/4`` goes through two stride-2 levels of the hourglass), GC-Net a multiple of 4.
    - ``feature_channels``: width of the 2D features fed to the cost volume (PSMNet 32: residual layers use
      ``c, 2c, 4c, 4c``; GC-Net 32). The concatenation volume has ``2·feature_channels`` channels.
    - ``agg_channels``: base width of the 3D aggregation (PSMNet 32, hourglass inner width ``2·agg``;
      GC-Net 32 at 1/2, ``2·agg`` at 1/4 … 1/16, ``4·agg`` at 1/32).
    - ``cenet_channels``: hidden width of the CENet (paper 48; the authors' code ``D // 3``, 64 at D = 192).
    - ``cenet_bias``: whether the CENet's last 1×1 convolution has a bias (ours true; the authors' code false).
    - ``hourglass3_presqu``: the skip tensor of the third hourglass, ``dres4(out2, presqu, post2)``:
      ``"pre1"`` (official PSMNet, whose weights we import) or ``"pre2"`` (the authors' AcfNet code, DMB's
      ``AcfAggregator``). PSMNet backbone only; no tensor depends on it.
    - ``spp_pools``: PSMNet SPP branch average-pool sizes at 1/4 resolution (official 64/32/16/8). The
      feature map (``H/4 × W/4``) must be at least the largest pool; scale them down for small inputs.
    - ``res_blocks``: number of residual blocks of PSMNet's conv1_x … conv4_x (official 3, 16, 3, 3).
    - ``gcnet_res_blocks``: residual blocks of GC-Net's unary features (8, i.e. layers 2–17).
    - ``upsample``: cost volume upsampling to ``[D, H, W]``. ``"auto"``: PSMNet uniform/adaptive use the
      learned ``ConvTranspose3d(1→1, kernel 8, stride 4, padding 2, no bias)`` (paper), PSMNet baseline
      trilinear interpolation (PSMNet); GC-Net always its own learned final 3D transposed convolution
      (layer 38 of Kendall et al.). ``"deconv"`` / ``"trilinear"`` force one.
    - ``align_corners``: for every interpolation of the model (trilinear upsampling and PSMNet's bilinear
      SPP upsampling). PSMNet's released weights were trained with the old ``align_corners=True`` behaviour.

    Runtime (``channels_last``, ``inference_chunk_rows``, ``compile``, ``compile_mode``, ``cudnn_benchmark``):
    no effect on the parameters or the result, so checkpoints move freely between settings; what each does:
    docs/model.md, "Config fields".
    """

    backbone: Backbone = "psmnet"
    variant: Variant = "adaptive"
    max_disp: PositiveInt = 192
    feature_channels: PositiveInt = 32
    agg_channels: PositiveInt = 32
    cenet_channels: PositiveInt = 48
    cenet_bias: bool = True
    hourglass3_presqu: Hourglass3Presqu = "pre1"
    spp_pools: Annotated[tuple[PositiveInt, ...], MinLen(1)] = (64, 32, 16, 8)
    res_blocks: tuple[PositiveInt, PositiveInt, PositiveInt, PositiveInt] = (3, 16, 3, 3)
    gcnet_res_blocks: PositiveInt = 8
    upsample: UpsampleMode = "auto"
    align_corners: bool = False
    channels_last: bool = False
    inference_chunk_rows: PositiveInt | None = None
    compile: bool = False
    compile_mode: CompileMode = "default"
    cudnn_benchmark: bool = True

    def __post_init__(self) -> None:
        # YAML / JSON give lists; the architecture fields are tuples (hashable, comparable).
        self.spp_pools = tuple(self.spp_pools)
        self.res_blocks = tuple(self.res_blocks)  # type: ignore[assignment]

    # ------------------------------------------------------------------ derived values
    @property
    def upsample_mode(self) -> str:
        """The effective upsampling mode: ``"deconv"`` or ``"trilinear"`` (``"auto"`` resolved)."""
        if self.upsample != "auto":
            return self.upsample
        return "trilinear" if self.backbone == "psmnet" and self.variant == "baseline" else "deconv"

    @property
    def num_outputs(self) -> int:
        """Outputs in training mode: 3 for PSMNet's stacked hourglass, 1 for GC-Net."""
        return 3 if self.backbone == "psmnet" else 1

    @property
    def spp_min_side(self) -> int:
        """PSMNet's smallest input side in pixels: its SPP average-pools the 1/4-resolution features, so the
        largest of ``spp_pools`` must fit them (config validation and ``predict`` both check it)."""
        return 4 * max(self.spp_pools)

    @property
    def has_cenet(self) -> bool:
        """Whether the model carries a CENet per output (adaptive variant only)."""
        return self.variant == "adaptive"

    # ------------------------------------------------------------------ validation
    def validate(self, prefix: str = "model") -> None:
        """Raise ConfigError(``prefix.field``, message) for the first invalid field."""
        check_fields(self, prefix)
        if self.max_disp % 4 != 0:
            raise ConfigError(f"{prefix}.max_disp", f"must be divisible by 4 (the cost volume has max_disp/4 "
                              f"candidates), got {self.max_disp}; e.g. {max(4, self.max_disp // 4 * 4)}")
        if self.backbone == "psmnet" and self.max_disp % 16 != 0:
            raise ConfigError(f"{prefix}.max_disp", f"PSMNet needs a multiple of 16 (max_disp/4 goes through two "
                              f"stride-2 hourglass levels), got {self.max_disp}; e.g. "
                              f"{max(16, self.max_disp // 16 * 16)}")
