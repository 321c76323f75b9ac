"""Exception hierarchy: callers catch `PestLocError` (CLI turns it into one line)."""


class PestLocError(Exception):
    """Base class of every error pestloc raises on purpose."""


class CalibrationError(PestLocError):
    """A calibration cannot be computed, read, or used with these images."""


class NoImageSizeError(CalibrationError):
    """A calibration file (OpenCV's stereo_calib writes such) gives no image size."""


class InputError(PestLocError):
    """An image, file or argument given by the user cannot be used."""
