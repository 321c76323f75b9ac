"""Exception hierarchy: callers catch `PestLocError` (CLI turns it into one line)."""


class PestLocError(Exception):
    """Base class of every error pestloc raises on purpose."""


class CalibrationError(PestLocError):
    """A calibration cannot be computed, read, or used with these images."""


class InputError(PestLocError):
    """An image, file or argument given by the user cannot be used."""
