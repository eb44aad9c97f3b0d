# AcfNet (uniform): fixed sigma for every pixel (s = 0, sigma = eps); the paper's best sigma is 1.2
# (grid search). No CENet, no confidence loss. Paper: Scene Flow EPE 0.920.
base: _base_sceneflow.yaml
model:
  variant: uniform
loss:
  sigma: 1.2
