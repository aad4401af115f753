"""Bytes <-> messages: the input log (read-only, bounded), decoding to frames, the output log, and reading outputs back."""
