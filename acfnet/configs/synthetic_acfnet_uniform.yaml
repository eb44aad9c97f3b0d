# Tiny AcfNet (uniform, sigma 1.2) on synthetic data (the base of the sigma sweep).
base: _base_synthetic.yaml
model:
  variant: uniform
loss:
  sigma: 1.2
