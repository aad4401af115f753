"""Training of pedlog's multi-task pedestrian network (needs the ``train`` extra: torch).

Nothing here is imported by the runtime package; the product only loads the exported ONNX file.
"""
