"""Errors a user can fix: each message says what is wrong, where, and how to fix it."""

from __future__ import annotations


class PlenodepthError(Exception):
    """A user-facing error. The CLI prints its message on one line and exits non-zero."""


class CalibrationError(PlenodepthError):
    """A calibration file or white image that cannot be used."""


class CaptureError(PlenodepthError):
    """A capture folder that is missing parts or whose parts disagree."""


class ModelError(PlenodepthError):
    """Model weights that are missing or do not fit the input."""
