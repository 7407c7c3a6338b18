"""The rig profile (docs/model/rig.md) and the ideal profile's promise to stay bit for bit.

``data/ideal_golden.json`` holds, for a few ideal-profile runs, a SHA-256 over every series
that the engine logged before the rig profile existed, and the metrics as exact hex floats;
it was written by the engine of that time and is never regenerated.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from progvalve import simulate
from progvalve.sim import SERIES_NAMES

GOLDEN = json.loads((Path(__file__).parent / "data" / "ideal_golden.json").read_text())
GOLDEN_SERIES = SERIES_NAMES[: SERIES_NAMES.index("z3") + 1]
"""The series that existed before the rig profile."""
GOLDEN_METRICS = ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3")


def _digest(series: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for n in GOLDEN_SERIES:
        h.update(n.encode())
        h.update(np.ascontiguousarray(series[n], dtype=np.float64).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("case", sorted(GOLDEN))
def test_ideal_profile_is_bit_for_bit_the_engine_before_the_rig(case: str) -> None:
    g = GOLDEN[case]
    res = simulate(g["config"])
    assert res.status == g["status"]
    assert _digest(res.series) == g["sha256"]
    assert {k: float(res.metrics[k]).hex() for k in GOLDEN_METRICS} == g["metrics"]
