"""What a reviewer sees: the output messages, rerun, exports and `pedlog info`'s summary."""
