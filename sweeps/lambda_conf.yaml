# Weight of the confidence loss λ_conf (paper Fig. 4b: best 8.0).
# Run:   python -m orchestrate.sweep sweeps/lambda_conf.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/lambda_conf.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/lambda_conf.yaml --dry-run  (list the trials)
# Results: runs/lambda_conf/report/summary.md, runs/lambda_conf/report/*.png; MLflow: python -m orchestrate.ui sweeps/lambda_conf.yaml
name: lambda_conf
description: Adaptive AcfNet, EPE against lambda_conf (paper Fig. 4b; s = 1, eps = 1).
base: sceneflow_acfnet_adaptive.yaml
overrides:
  model.variant: adaptive
  loss.s: 1.0
  loss.eps: 1.0
grid:
  loss.lambda_conf: [1.0, 2.0, 4.0, 8.0, 16.0]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/lambda_conf
mlflow: {experiment: acfnet-lambda_conf}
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
    loss.lambda_conf: [1.0, 8.0, 16.0]
