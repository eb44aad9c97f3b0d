# Network ablation: PSMNet vs AcfNet uniform vs adaptive (paper Table 2), and GC-Net vs GC-Net* (appendix A).
# Run:   python -m orchestrate.sweep sweeps/ablation.yaml            (Scene Flow, the paper's setting)
#        python -m orchestrate.sweep sweeps/ablation.yaml --smoke    (same grid on acfnet/configs/smoke.yaml: synthetic, tiny, CPU)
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
  base: smoke.yaml          # acfnet/configs/smoke.yaml: synthetic data, tiny model, 1-CPU budget (shared)
  resources: {cpu: 1, gpu: 0}
  retries: 1
