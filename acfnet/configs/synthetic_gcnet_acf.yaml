# Tiny GC-Net with adaptive filtering on synthetic data (one output).
base: _base_synthetic.yaml
model:
  backbone: gcnet
  variant: adaptive
  gcnet_res_blocks: 1
loss:
  level_weights: [1.0]
