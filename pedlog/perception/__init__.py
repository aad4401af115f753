"""From a frame to pedestrians with head, feet and range: model contract, box math, detector, camera geometry, mounting."""
