"""Training of pedlog's multi-task pedestrian network (needs the ``train`` extra: torch).

Nothing here is imported by the runtime package; the product only loads the exported ONNX file. The imports run one
way: train -> export -> validation (validation windows, score calibration) -> model (the network, scoring windows);
the data comes from `pedlog.datasets`, the metrics from `pedlog.evaluation`.
"""
