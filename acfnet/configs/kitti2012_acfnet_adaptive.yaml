# AcfNet fine-tuned on KITTI 2012; metrics Out-Noc / Out-All at 2-5 px, per-image mean
# (paper, KITTI 2012 test server: 3px Out-Noc 1.17 %, Out-All 1.54 %).
base: _base_kitti.yaml
data:
  dataset: kitti2012
  root: data/kitti2012
