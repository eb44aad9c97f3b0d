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

_EXPORTS = {
    "build_dataset": "acfnet.data.build",
    "DATASETS": "acfnet.data.config",
    "DataConfig": "acfnet.data.config",
    "SyntheticConfig": "acfnet.data.config",
    "read_disparity": "acfnet.data.io",
    "read_image": "acfnet.data.io",
    "read_kitti_disparity": "acfnet.data.io",
    "read_middlebury_calib": "acfnet.data.io",
    "read_middlebury_disparity": "acfnet.data.io",
    "read_middlebury_nocc_mask": "acfnet.data.io",
    "read_pfm": "acfnet.data.io",
    "write_image": "acfnet.data.io",
    "write_kitti_disparity": "acfnet.data.io",
    "write_pfm": "acfnet.data.io",
    "KittiDataset": "acfnet.data.kitti",
    "NamedErrorDataset": "acfnet.data.loader",
    "make_loader": "acfnet.data.loader",
    "MiddleburyDataset": "acfnet.data.middlebury",
    "MotorcycleDataset": "acfnet.data.motorcycle",
    "load_motorcycle": "acfnet.data.motorcycle",
    "StereoDataset": "acfnet.data.sample",
    "StereoSample": "acfnet.data.sample",
    "SceneFlowDataset": "acfnet.data.sceneflow",
    "SyntheticStereoDataset": "acfnet.data.synthetic",
    "generate_stereo_sample": "acfnet.data.synthetic",
    "IMAGENET_MEAN": "acfnet.data.transforms",
    "IMAGENET_STD": "acfnet.data.transforms",
    "EvalTransform": "acfnet.data.transforms",
    "RandomCrop": "acfnet.data.transforms",
    "TrainTransform": "acfnet.data.transforms",
    "collate": "acfnet.data.transforms",
    "unpad": "acfnet.data.transforms",
    "unpad_each": "acfnet.data.transforms",
}


__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
