"""pedlog's errors and exit codes. The CLI turns each error into one line on stderr and a non-zero exit."""

from __future__ import annotations

# The exit statuses of `pedlog` and `pedlog batch`, defined once (see pedlog.cli's docstring for what each means).
EXIT_OK = 0
EXIT_ERROR = 1  # an error: nothing written (batch: some log failed)
EXIT_USAGE = 2  # the command line is wrong
EXIT_DAMAGED = 3  # done, but an input log was damaged: its readable part was processed
EXIT_INTERRUPTED = 130  # Ctrl-C (128 + SIGINT, as shells report it)


class PedlogError(Exception):
    """Base of every error pedlog raises on purpose; `exit_code` is what the CLI returns."""

    exit_code = EXIT_ERROR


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

    exit_code = EXIT_USAGE


class DecodeError(InputError):
    """One message could not be turned into a frame (corrupt JPEG, wrong data length, unknown encoding).

    The pipeline skips that frame, counts it with this message as the reason, and goes on.
    """
