"""pedlog's errors. The CLI turns each into one line on stderr and a non-zero exit; nothing else lives here."""

from __future__ import annotations


class PedlogError(Exception):
    """Base of every error pedlog raises on purpose; `exit_code` is what the CLI returns."""

    exit_code = 1


class InputError(PedlogError):
    """The input log (or a file given with it) is unreadable, malformed or unsupported."""


class CalibrationError(InputError):
    """A camera channel has no usable intrinsics or mounting."""


class ModelError(PedlogError):
    """The detector model is missing, not ONNX, or does not follow pedlog's model contract."""


class OutputError(PedlogError):
    """The output cannot be written (exists without --force, unwritable folder, disk full)."""


class UsageError(PedlogError):
    """The command line itself is wrong."""

    exit_code = 2


class DecodeError(InputError):
    """One message could not be turned into a frame (corrupt JPEG, wrong data length, unknown encoding).

    The pipeline skips that frame, counts it with this message as the reason, and goes on.
    """
