# The paper's network ablation at CPU scale (docs/results.md): PSMNet baseline, AcfNet uniform (sigma 1.2,
# s = 0) and AcfNet adaptive (s 1, eps 1, alpha 5, lambda_conf 8, lambda_reg 0.1), three seeds each, on the
# synthetic generator (acfnet/configs/synthetic_study.yaml: 128x256 pairs, D = 64, half-width PSMNet, bf16).
# Run:   make study                                            (this sweep, then every trial evaluated)
#        python -m orchestrate.sweep sweeps/cpu_study.yaml     (the sweep alone: about 80 min on 2 cores)
#        python -m orchestrate.sweep sweeps/cpu_study.yaml --dry-run   (list the 9 trials)
# Results: runs/cpu_study/report/ (summary, learning curves), runs/cpu_study/study/ (evaluations);
# MLflow: python -m orchestrate.ui sweeps/cpu_study.yaml
name: cpu_study
description: PSMNet baseline vs AcfNet uniform vs adaptive, 3 seeds, synthetic 128x256, D = 64, on 2 CPU cores.
base: synthetic_study.yaml
zip:
  model.variant: [baseline, uniform, adaptive]
  loss.s: [1.0, 0.0, 1.0]     # s = 0 for uniform (a fixed sigma); the baseline has no focal loss
seeds: [0, 1, 2]
metric: {name: val/epe, mode: min}
resources: {cpu: 1, gpu: 0}   # two one-thread trials at a time on 2 cores (more samples/s than one two-thread trial)
retries: 1
checkpoint: {keep: 2, every: 250}
storage: ../runs/cpu_study
mlflow: {experiment: acfnet-cpu-study}
smoke:                        # the same grid and path with a tiny budget (the test suite runs it)
  overrides:
    train.max_steps: 4
    train.eval_every: 2
    train.checkpoint_every: 2
    data.synthetic.height: 64
    data.synthetic.width: 128
    data.crop: [64, 128]
    model.spp_pools: [16, 8, 4, 2]
    eval.max_samples: 2
  seeds: [0]
