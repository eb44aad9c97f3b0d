# Fixed σ (uniform variant, s = 0): the paper's grid search that found σ = 1.2 (Ablation studies).
# Run:   python -m orchestrate.sweep sweeps/sigma.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/sigma.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
  grid:
    loss.sigma: [0.8, 1.2, 1.5, 2.0]
