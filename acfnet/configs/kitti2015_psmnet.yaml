# PSMNet (baseline) fine-tuned on KITTI 2015 from the official Scene Flow weights, with AcfNet's protocol: the
# comparison for kitti2015_acfnet_adaptive. First convert the released file (its name is the default below):
#   python -m acfnet convert-psmnet pretrained_sceneflow.tar psmnet_sceneflow.pt
# The weights were trained with trilinear cost upsampling and align_corners=True (PyTorch 0.4); the model keeps
# them, or the imported weights would start from a function they were not trained for (train warns then).
base: _base_kitti.yaml
model:
  variant: baseline
  upsample: trilinear
  align_corners: true
data:
  dataset: kitti2015
  root: data/kitti2015
train:
  init_checkpoint: psmnet_sceneflow.pt
