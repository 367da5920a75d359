"""Point cloud I/O (no torch): one reader for every supported file, writers for results.

`read_point_cloud` returns a PointCloud (float64 xyz, optional uint8 rgb, named fields);
`inspect_point_cloud` validates a file from its header alone (what the service calls at
upload time); `write_point_cloud` writes labelled results; `read_labels`/`write_labels`
handle per-point label files.
"""

from model.io.cloud import CloudInfo, PointCloud
from model.io.colors import instance_colors
from model.io.dispatch import (
    READ_EXTENSIONS,
    READ_FORMATS,
    WRITE_EXTENSIONS,
    WRITE_FORMATS,
    detect_format,
    detect_write_format,
    inspect_point_cloud,
    iter_point_chunks,
    read_point_cloud,
    reads_ranges,
    write_point_cloud,
)
from model.io.errors import (
    CorruptFileError,
    EmptyCloudError,
    LabelLengthError,
    PointCloudError,
    ReadWarning,
    UnsupportedFormatError,
)
from model.io.intensity import INTENSITY_MODES, grey_from_intensity, intensity_grey
from model.io.labels import read_labels, write_labels

__all__ = [
    "INTENSITY_MODES",
    "READ_EXTENSIONS",
    "READ_FORMATS",
    "WRITE_EXTENSIONS",
    "WRITE_FORMATS",
    "CloudInfo",
    "CorruptFileError",
    "EmptyCloudError",
    "LabelLengthError",
    "PointCloud",
    "PointCloudError",
    "ReadWarning",
    "UnsupportedFormatError",
    "detect_format",
    "detect_write_format",
    "grey_from_intensity",
    "inspect_point_cloud",
    "instance_colors",
    "intensity_grey",
    "iter_point_chunks",
    "read_labels",
    "read_point_cloud",
    "reads_ranges",
    "write_labels",
    "write_point_cloud",
]
