# Shared by every paper config: the optimisation of "Implementation details" (AcfNet, AAAI 2020).
# RMSprop with standard settings, lr 1e-3, batch 3 (paper: 3 GPUs x 1; here per process, see docs/training.md).
# Loss hyper-parameters are the paper's best / docs/conventions.md defaults: alpha 5, lambda_conf 8, lambda_reg 0.1,
# s 1, eps 1 (sigma in [1, 2]), uniform sigma 1.2, level weights 0.5 / 0.7 / 1.0.
model:
  backbone: psmnet
  max_disp: 192
  channels_last: true    # channels_last_3d: faster 3D convs on CPU (AVX-512/AMX) and with cuDNN; same results
loss:
  sigma: 1.2
  s: 1.0
  eps: 1.0
  alpha: 5.0
  lambda_conf: 8.0
  lambda_reg: 0.1
  level_weights: [0.5, 0.7, 1.0]
train:
  optimizer: rmsprop
  lr: 1.0e-3
  batch_size: 3
  precision: fp32
  seed: 0
  checkpoint_every: 2000
  keep_last: 3
  eval_every: 0          # validate at the end only (set e.g. 10000 for periodic validation)
  log_every: 50
  best_metric: epe
eval:
  split: val
  plots: true
tracking:
  experiment: acfnet
