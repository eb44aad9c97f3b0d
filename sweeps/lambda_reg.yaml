# Weight of the disparity regression loss λ_reg (paper Fig. 4c).
# Run:   python -m orchestrate.sweep sweeps/lambda_reg.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/lambda_reg.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/lambda_reg.yaml --dry-run  (list the trials)
# Results: runs/lambda_reg/report/summary.md, runs/lambda_reg/report/*.png; MLflow: python -m orchestrate.ui sweeps/lambda_reg.yaml
name: lambda_reg
description: Adaptive AcfNet, EPE against lambda_reg (paper Fig. 4c; s = 1, eps = 1, lambda_conf = 8).
base: sceneflow_acfnet_adaptive.yaml
overrides:
  model.variant: adaptive
  loss.lambda_conf: 8.0
grid:
  loss.lambda_reg: [0.0, 0.05, 0.1, 0.5, 1.0]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/lambda_reg
mlflow: {experiment: acfnet-lambda_reg}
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
    loss.lambda_reg: [0.0, 0.1, 1.0]
