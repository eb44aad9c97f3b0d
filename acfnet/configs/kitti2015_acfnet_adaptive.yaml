# AcfNet fine-tuned on KITTI 2015 (train/val lists of acfnet/data/splits); metrics D1-all / D1-noc
# pixel-pooled over the split (paper, KITTI 2015 test server: D1-all 1.89 % ALL, 1.72 % NOC).
base: _base_kitti.yaml
data:
  dataset: kitti2015
  root: data/kitti2015
