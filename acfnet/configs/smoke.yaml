# Smoke settings shared by every sweep's --smoke run (sweeps/*.yaml: `smoke: {base: smoke.yaml}`): the tiny
# synthetic setting of _base_synthetic.yaml (64x128 generated pairs, D = 32, 8-channel PSMNet / GC-Net) with a
# one-CPU-thread budget: 400 steps of 2 pairs, 4 validations of 8 pairs, small enough for a laptop core yet
# long enough that the validation EPE drops clearly. Wall time of the smoke sweep and the orchestration's
# share of it (Ray start, scheduling, MLflow): docs/performance.md ("Orchestration").
# The sweep's own `overrides` (model.variant, loss.*) and grid point apply on top. Not for reporting results.
# On its own:  python -m acfnet train smoke model.variant=adaptive
base: _base_synthetic.yaml
model:
  gcnet_res_blocks: 1   # GC-Net (ablation sweep): 1 residual block of unary features instead of 8
train:
  epochs: null
  max_steps: 400
  batch_size: 2
  eval_every: 100
  checkpoint_every: 100
  lr_milestones: []
eval:
  max_samples: 8
  plots: false          # the sweep's report draws the learning curves
tracking:
  experiment: acfnet-smoke
