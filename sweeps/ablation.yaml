# Network ablation: PSMNet vs AcfNet uniform vs adaptive (paper Table 2), and GC-Net vs GC-Net* (appendix A).
# Run:   python -m orchestrate.sweep sweeps/ablation.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/ablation.yaml --smoke    (same grid, synthetic data, tiny model, CPU)
#        python -m orchestrate.sweep sweeps/ablation.yaml --dry-run  (list the trials)
# Results: runs/ablation/report/summary.md, runs/ablation/report/*.png; MLflow: python -m orchestrate.ui sweeps/ablation.yaml
name: ablation
description: PSMNet baseline, AcfNet (uniform, sigma 1.2), AcfNet (adaptive), GC-Net and GC-Net with the adaptive filtering.
base: sceneflow_acfnet_adaptive.yaml
zip:
  model.backbone: [psmnet, psmnet, psmnet, gcnet, gcnet]
  model.variant: [baseline, uniform, adaptive, baseline, adaptive]
seeds: [0]
metric: {name: val/epe, mode: min}
resources: {cpu: 4, gpu: 1}
retries: 2
checkpoint: {keep: 2, every: 5000}
storage: ../runs/ablation
mlflow: {experiment: acfnet-ablation}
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
