"""Evaluation commands (product features): window-level and full-frame accuracy of a pedlog model.

python -m pedlog.evaluation.windows [--model PATH] [--json]
python -m pedlog.evaluation.frames --kitti DIR [--pennfudan DIR] [--model PATH] [--hog] [--json]
"""
