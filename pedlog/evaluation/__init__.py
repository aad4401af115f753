"""Evaluation commands (product features): window-level, full-frame, range and tracking accuracy of a pedlog model.

python -m pedlog.evaluation.windows [--model PATH] [--json]
python -m pedlog.evaluation.frames --kitti DIR [--pennfudan DIR] [--model PATH] [--hog] [--json]
python -m pedlog.evaluation.range_eval --kitti DIR [--json]
python -m pedlog.evaluation.simulate

The label readers, the matching and the miss-rate curves they share are in `common`; the data they draw windows from
is in `pedlog.datasets`. Nothing here imports `pedlog.training` (training imports evaluation's metrics).
"""
