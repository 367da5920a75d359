"""Errors raised by point cloud I/O; `str(error)` is a message meant for a user."""

from __future__ import annotations


class PointCloudError(ValueError):
    """Base class: the file or array cannot be used as a point cloud."""


class UnsupportedFormatError(PointCloudError):
    """The file extension or the requested format is not one that is supported."""


class CorruptFileError(PointCloudError):
    """The file is malformed, truncated, or its header does not match its body."""


class EmptyCloudError(PointCloudError):
    """The file holds no points (or no point with finite coordinates)."""


class LabelLengthError(PointCloudError):
    """A label array does not have exactly one entry per point."""


class ReadWarning(UserWarning):
    """A file was read, but part of it (such as a colour channel) could not be and was dropped."""
