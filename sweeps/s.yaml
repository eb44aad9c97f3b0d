# Sensitivity s of the adaptive σ = s(1 − f) + ε, ε = 1 (paper Fig. 4a: s from 0.5 to 3, best s = 1).
# Run:   python -m orchestrate.sweep sweeps/s.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/s.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
  grid:
    loss.s: [0.5, 1.0, 3.0]
