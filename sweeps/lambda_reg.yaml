# Weight of the disparity regression loss λ_reg (paper Fig. 4c).
# Run:   python -m orchestrate.sweep sweeps/lambda_reg.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/lambda_reg.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
  grid:
    loss.lambda_reg: [0.0, 0.1, 1.0]
