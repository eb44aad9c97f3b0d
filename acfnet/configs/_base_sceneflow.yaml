# Scene Flow from scratch: 10 epochs, constant lr 1e-3 (paper), random crop 256x512, cleanpass.
# Train = FlyingThings3D TRAIN + Monkaa + Driving (35,454 pairs); val/test = FlyingThings3D TEST (4,370).
# Point data.root at your copy:  python -m acfnet train sceneflow_acfnet_adaptive data.root=/data/sceneflow
base: _base_paper.yaml
data:
  dataset: sceneflow
  root: data/sceneflow
  sceneflow_pass: cleanpass
  crop: [256, 512]
  num_workers: 4
train:
  epochs: 10
  lr_milestones: []
