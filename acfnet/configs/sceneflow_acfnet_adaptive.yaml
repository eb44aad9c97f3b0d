# AcfNet (adaptive): PSMNet backbone, CENet per output, sigma = s(1 - f) + eps (Eq. 5) with s = 1, eps = 1.
# Paper (adaptive vs uniform table): Scene Flow EPE 0.867 ALL / 2.736 OCC / 0.495 NOC (re-implemented PSMNet 1.101).
base: _base_sceneflow.yaml
model:
  variant: adaptive
