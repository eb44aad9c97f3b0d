# KITTI fine-tuning (paper): 600 epochs from the Scene Flow model, lr 1e-3 divided by 3 at epochs 100 and 300.
# init_checkpoint is the best checkpoint of `python -m acfnet train sceneflow_acfnet_adaptive` (relative to the
# working directory); override with train.init_checkpoint=PATH. Point data.root at your copy. For its test-server
# submissions the paper pre-trained 20 Scene Flow epochs (train.epochs=20 in the Scene Flow run).
base: _base_paper.yaml
model:
  variant: adaptive
data:
  crop: [256, 512]
  kitti_gt: occ
  num_workers: 4
train:
  epochs: 600
  lr_milestones: [100, 300]
  lr_gamma: 0.3333333333333333
  init_checkpoint: runs/sceneflow_acfnet_adaptive/checkpoints/best.pt
  checkpoint_every: 5000
