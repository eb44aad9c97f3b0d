# Tiny AcfNet (adaptive) on synthetic data: python -m acfnet train synthetic_acfnet_adaptive
base: _base_synthetic.yaml
model:
  variant: adaptive
