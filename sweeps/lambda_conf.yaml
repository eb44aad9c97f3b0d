# Weight of the confidence loss λ_conf (paper Fig. 4b: best 8.0).
# Run:   python -m orchestrate.sweep sweeps/lambda_conf.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/lambda_conf.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
  grid:
    loss.lambda_conf: [1.0, 8.0, 16.0]
