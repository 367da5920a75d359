"""The `auto` method: the region-transformer for clouds with colour, region-growing without.

Chosen on the robustness suite's validation scans (docs/accuracy.md, "The default method:
auto"; not by k-fold over rooms): with colour the region-transformer led or matched region
growing in every family of variants but rotated scans (-0.018, inside one standard error),
and it now leads or matches both baselines in every family (+0.002 rotated).
Without colour (or with one constant colour, such as an unset RGB field) the
region-transformer's geometry-only file is level with region growing on the real scans and
the uniformly sampled generated scenes (-0.003 ARI) but far below it on the laser-like
generated halls (0.574 against 0.959; model/weights/README.md), so such a cloud goes to
region-growing. `auto` takes no method options: name a method to set them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from model.geometry.features import has_colour
from model.methods import SegmentResult, method_in_given_frame, register

WITH_COLOUR = "region-transformer"
WITHOUT_COLOUR = "region-growing"


def chosen_method(rgb: np.ndarray | None) -> str:
    """Return the method `auto` runs for a cloud with colours `rgb`."""
    return WITH_COLOUR if has_colour(rgb) else WITHOUT_COLOUR


@register("auto", defaults={"voxel_size": "auto"})
def auto(xyz: np.ndarray, rgb: np.ndarray | None, **kwargs: Any) -> SegmentResult:
    """Return the labels of `chosen_method(rgb)` on `xyz`, with stats["method"] naming it."""
    from model.growth.options import own_options, parse_options

    parse_options("auto", own_options(kwargs))  # no options: a clear error instead of a wrong guess
    method = chosen_method(rgb)
    # `register` has put the cloud in its own frame already (or a tiler put it in the frame
    # of the whole cloud): run the chosen method where it lies.
    result = method_in_given_frame(method)(xyz, rgb, **kwargs)
    result.stats["method"] = method
    return result
