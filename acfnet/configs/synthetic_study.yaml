# The CPU-scale study's training config (sweeps/cpu_study.yaml, docs/results.md): PSMNet / AcfNet at half the
# official widths on 128x256 generated pairs, D = 64, bf16 autocast on CPU. The budget (1,000 steps of 2 pairs,
# lr 1e-3, then 1e-4 for the last 250) was chosen from measured learning curves: docs/results.md, "Budget".
# On its own:  python -m acfnet train synthetic_study model.variant=adaptive
base: _base_paper.yaml
model:
  max_disp: 64                 # the generator's ground truth lies in [0, 63]; Motorcycle's in [7.2, 59.9]
  feature_channels: 16         # half of PSMNet's 32
  agg_channels: 16             # half of PSMNet's 32
  cenet_channels: 24           # half of the paper's 48
  spp_pools: [32, 16, 8, 4]    # the official 64/32/16/8 scaled to the 1/4-resolution features of 128x256
data:
  dataset: synthetic
  crop: [128, 256]
  num_workers: 0
  synthetic:
    height: 128
    width: 256
    num_train: 500             # 4 passes in 1,000 steps of 2 (an epoch = 250 steps: the lr milestone below)
    num_val: 16                # validation every 100 steps: the learning curves
    num_test: 64               # held out: the study's test table (python -m acfnet evaluate --split test)
train:
  max_steps: 1000
  lr_milestones: [3]           # lr x 0.1 after 3 epochs (step 750): the constant-lr pilot's validation EPE
  lr_gamma: 0.1                #   jumped by up to 4 px between evaluations 100 steps apart
  batch_size: 2
  precision: bf16
  checkpoint_every: 250
  eval_every: 100
  log_every: 10
eval:
  plots: false                 # evaluate --out draws the plots of the test split
tracking:
  experiment: acfnet-synthetic-study
