"""Exception hierarchy of unbend.

Every error unbend raises on purpose derives from :class:`UnbendError`, so a
caller can catch the package's failures without catching programming errors.
The subclasses also derive from the matching built-in exception
(``ValueError``, ``RuntimeError``) so generic handlers keep working.
"""
from __future__ import annotations

__all__ = [
    "UnbendError",
    "CalibrationError",
    "ImageError",
    "OpenCLError",
    "NoPlatformError",
    "ConvergenceError",
]


class UnbendError(Exception):
    """Base class of every error raised deliberately by unbend."""


class CalibrationError(UnbendError, ValueError):
    """A calibration (a file or an in-memory model) is invalid.

    The message names the file (when there is one) and the offending field,
    e.g. ``"cal.json: forward.radial[1]: expected a finite number, got 'x'"``.
    """


class ImageError(UnbendError, ValueError):
    """An input image is unusable: unreadable, wrong size, dtype or channels."""


class OpenCLError(UnbendError, RuntimeError):
    """OpenCL failed: no usable device, a build failure, an allocation failure."""


class NoPlatformError(OpenCLError):
    """No OpenCL platform is installed; the message says how to install one."""


class ConvergenceError(UnbendError, RuntimeError):
    """An iterative computation did not converge where it had to."""
