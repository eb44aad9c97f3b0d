# GC-Net baseline (appendix): one output, soft argmin + smooth L1. Paper: Scene Flow EPE 0.871.
# Paper: batch 24 on 8 V100 = 3 per process x 8 processes (train.batch_size is per process).
base: _base_sceneflow.yaml
model:
  backbone: gcnet
  variant: baseline
loss:
  level_weights: [1.0]
