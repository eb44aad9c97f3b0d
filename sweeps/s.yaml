# Sensitivity s of the adaptive σ = s(1 − f) + ε, ε = 1 (paper Fig. 4a: s from 0.5 to 3, best s = 1).
# Run:   python -m orchestrate.sweep sweeps/s.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/s.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/s.yaml --dry-run  (list the trials)
# Results: runs/s/report/summary.md, runs/s/report/*.png; MLflow: python -m orchestrate.ui sweeps/s.yaml
name: s
description: Adaptive AcfNet, sigma = s (1 - f) + eps with eps = 1; EPE against s (paper Fig. 4a).
base: sceneflow_acfnet_adaptive.yaml
overrides:
  model.variant: adaptive
  loss.eps: 1.0
grid:
  loss.s: [0.5, 1.0, 1.5, 2.0, 3.0]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/s
mlflow: {experiment: acfnet-s}
smoke:
  resources: {cpu: 1, gpu: 0}
  retries: 1
  overrides:
    data.dataset: synthetic
    data.root: null
    data.crop: [32, 64]
    data.num_workers: 0
    data.synthetic.height: 32
    data.synthetic.width: 64
    data.synthetic.num_train: 8
    data.synthetic.num_val: 2
    data.synthetic.num_test: 2
    model.max_disp: 16
    model.feature_channels: 4
    model.agg_channels: 4
    model.cenet_channels: 8
    model.spp_pools: [8, 4, 2, 1]
    model.res_blocks: [1, 1, 1, 1]
    model.gcnet_res_blocks: 1
    train.epochs: null
    train.max_steps: 30
    train.batch_size: 1
    train.eval_every: 10
    train.checkpoint_every: 10
    train.log_every: 1
    train.lr_milestones: []
    eval.max_samples: 2
    eval.plots: false
  grid:
    loss.s: [0.5, 1.0, 3.0]
