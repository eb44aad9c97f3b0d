# Tiny PSMNet baseline on synthetic data: the comparison for the synthetic AcfNet runs.
base: _base_synthetic.yaml
model:
  variant: baseline
