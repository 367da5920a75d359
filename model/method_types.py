"""What every segmentation method shares: its result, its progress callback, its cancellation.

The lowest layer of the method code (numpy only): the registry (`model.methods`) and the
tiling engine (`model.large.tiling`) both build on these names, and `model.methods` re-exports
them, so `from model.methods import SegmentResult` is the usual spelling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class SegmentationCancelled(Exception):  # noqa: N818 (contract name)
    """Raised by a method when its progress callback asked it to stop."""


# (fraction of working points labelled, info such as {"regions": 12}) -> True to cancel
ProgressFn = Callable[[float, dict], bool | None]


@dataclass
class SegmentResult:
    """Labels for the points a method was given (int32, 0..K-1) and run statistics."""

    labels: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


MethodFn = Callable[..., SegmentResult]
