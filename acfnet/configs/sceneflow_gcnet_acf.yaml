# GC-Net with adaptive unimodal cost volume filtering (appendix, "GC-Net*"). Paper: Scene Flow EPE 0.822.
base: sceneflow_gcnet.yaml
model:
  variant: adaptive
