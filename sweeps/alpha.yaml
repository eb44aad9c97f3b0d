# Stereo focal loss vs cross entropy at σ = 1.2 (paper Table 1: α = 0 → 0.965, α = 5 → 0.920 EPE).
# Run:   python -m orchestrate.sweep sweeps/alpha.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/alpha.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
