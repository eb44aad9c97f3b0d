"""acfnet.data — stereo datasets, file formats, the synthetic generator, transforms and loaders.

A dataset item before transforms is a :class:`StereoSample` (``left``/``right`` uint8 ``[H, W, 3]`` RGB,
``disp`` float32 ``[H, W]`` with NaN = unknown, optional ``disp_right`` and ``noc_mask``, ``name``).
:func:`build_dataset` applies the split's transform, giving dicts that :func:`collate` stacks into
``left``/``right`` ``[B, 3, H, W]``, ``disp`` ``[B, H, W]``, ``pad`` ``[B, 2]``, ``name``.

Every name below is imported on first use, so that ``acfnet.data.config`` (which the config loader, and so a
sweep's ``--dry-run``, reads) costs no torch or OpenCV import; the readers and datasets bring torch, numpy and
OpenCV (never Ray, MLflow or matplotlib; scikit-image only for Motorcycle).
"""

from acfnet.lazy import lazy_exports

__getattr__, __all__ = lazy_exports(__name__, {
    "build": ("build_dataset",),
    "config": ("DATASETS", "DataConfig", "SyntheticConfig"),
    "io": ("read_disparity", "read_image", "read_kitti_disparity", "read_middlebury_calib", "read_middlebury_disparity",
           "read_middlebury_nocc_mask", "read_pfm", "write_image", "write_kitti_disparity", "write_pfm"),
    "kitti": ("KittiDataset",),
    "loader": ("NamedErrorDataset", "make_loader"),
    "middlebury": ("MiddleburyDataset",),
    "motorcycle": ("MotorcycleDataset", "load_motorcycle"),
    "sample": ("StereoDataset", "StereoSample"),
    "sceneflow": ("SceneFlowDataset",),
    "synthetic": ("SyntheticStereoDataset", "generate_stereo_sample"),
    "transforms": ("IMAGENET_MEAN", "IMAGENET_STD", "EvalTransform", "RandomCrop", "TrainTransform", "collate", "unpad",
                   "unpad_each"),
})
