# PSMNet baseline (stacked hourglass): soft argmin + smooth L1 only, trilinear upsampling, trained with the
# same protocol as AcfNet. Paper (re-implemented PSMNet): Scene Flow EPE 1.101.
base: _base_sceneflow.yaml
model:
  variant: baseline
