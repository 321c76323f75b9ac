"""Learned segmentation: datasets (COCO, LabelMe), augmentation, Mask R-CNN training and export.

`data` and `augment` need only NumPy and OpenCV; `model`, `train` and
`export` need the ``torch`` extra. Inference (`pestloc.segmentation.maskrcnn`)
needs only ONNX Runtime.
"""
