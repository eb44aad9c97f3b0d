# Tiny models on the generated dataset (acfnet.data.synthetic): trains on 2 CPU cores in a few minutes.
# Measured (AcfNet adaptive, 2 shared cores): validation EPE 5.3 px at init, 3.35 px after 400 steps.
# Same code path as the paper configs; only sizes and the schedule differ. Not for reporting results.
base: _base_paper.yaml
model:
  max_disp: 32
  feature_channels: 8
  agg_channels: 8
  cenet_channels: 8
  spp_pools: [16, 8, 4, 2]   # the 1/4-resolution features of 64x128 are 16x32
  res_blocks: [1, 1, 1, 1]
data:
  dataset: synthetic
  crop: [64, 128]
  num_workers: 0
  synthetic:
    height: 64
    width: 128
    num_train: 200
    num_val: 8
    num_test: 8
train:
  max_steps: 600         # a few minutes on a CPU (docs/performance.md, "Figures behind design choices")
  batch_size: 4
  checkpoint_every: 150
  eval_every: 150
  log_every: 10
eval:
  plots: true
tracking:
  experiment: acfnet-synthetic
