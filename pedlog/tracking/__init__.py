"""Per-camera tracks over time: association (tracker) and range smoothing per track (filterpy)."""
