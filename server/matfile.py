"""Series as MATLAB files: one column variable per series (SI units in the names)."""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np
import scipy.io
from numpy.typing import ArrayLike


def series_mat(series: Mapping[str, ArrayLike], **text: str) -> bytes:
    """A MATLAB 5 file (compressed) of ``series`` as column vectors plus ``text`` as strings."""
    variables: dict[str, object] = {
        name: np.asarray(values, dtype=float).reshape(-1, 1) for name, values in series.items()
    }
    variables.update(text)
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, do_compression=True, oned_as="column")
    return buf.getvalue()
