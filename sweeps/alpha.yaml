# Stereo focal loss vs cross entropy at σ = 1.2 (paper Table 1: α = 0 → 0.965, α = 5 → 0.920 EPE).
# Run:   python -m orchestrate.sweep sweeps/alpha.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/alpha.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/alpha.yaml --dry-run  (list the trials)
# Results: runs/alpha/report/summary.md, runs/alpha/report/*.png; MLflow: python -m orchestrate.ui sweeps/alpha.yaml
name: alpha
description: Uniform AcfNet at sigma = 1.2, cross entropy (alpha = 0) against stereo focal loss (alpha = 5), paper Table 1.
base: sceneflow_acfnet_uniform.yaml
overrides:
  model.variant: uniform
  loss.s: 0
  loss.sigma: 1.2
grid:
  loss.alpha: [0.0, 5.0]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/alpha
mlflow: {experiment: acfnet-alpha}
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
