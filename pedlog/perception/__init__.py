"""From a frame to pedestrians with head, feet and range: the model contract, the detector, and the camera geometry."""
