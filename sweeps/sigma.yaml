# Fixed σ (uniform variant, s = 0): the paper's grid search that found σ = 1.2 (Ablation studies).
# Run:   python -m orchestrate.sweep sweeps/sigma.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/sigma.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/sigma.yaml --dry-run  (list the trials)
# Results: runs/sigma/report/summary.md, runs/sigma/report/*.png; MLflow: python -m orchestrate.ui sweeps/sigma.yaml
name: sigma
description: Uniform AcfNet with a fixed sigma (s = 0), EPE on Scene Flow (paper, "The variance of unimodal distribution").
base: sceneflow_acfnet_uniform.yaml
overrides:
  model.variant: uniform
  loss.s: 0
grid:
  loss.sigma: [0.8, 1.0, 1.2, 1.5, 2.0]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/sigma
mlflow: {experiment: acfnet-sigma}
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
    loss.sigma: [0.8, 1.2, 1.5, 2.0]
