"""progvalve: adaptive robust control of programmable valves on a simulated boom.

The domain library: flow maps, true valves, the boom, the reference trajectory, the two-level
ARC controller and the simulation loop, one set of kernels compiled by numba
(:mod:`progvalve.jit`). It depends on numpy, scipy and numba (matplotlib is used lazily by
:mod:`progvalve.plots`) and never imports web code.

Reference: S. Liu and B. Yao, "Adaptive Robust Control of Programmable Valves with Manufacturer
Supplied Flow Mapping Only".
"""

from progvalve.boom import BoomParams
from progvalve.config import Adaptation, Gains, RunConfig, Uncertainty
from progvalve.errors import ConfigError, FlowMapError, ProgvalveError, SimulationError
from progvalve.flowmap import FlowMap, load_default_flowmap, parse_flowmap_csv
from progvalve.modes import Mode
from progvalve.sim import SERIES_NAMES, SimResult, simulate
from progvalve.trajectory import Trajectory, TrajectoryParams
from progvalve.valves import ValveDeviation

__version__ = "0.1.0"

__all__ = [
    "SERIES_NAMES",
    "Adaptation",
    "BoomParams",
    "ConfigError",
    "FlowMap",
    "FlowMapError",
    "Gains",
    "Mode",
    "ProgvalveError",
    "RunConfig",
    "SimResult",
    "SimulationError",
    "Trajectory",
    "TrajectoryParams",
    "Uncertainty",
    "ValveDeviation",
    "__version__",
    "load_default_flowmap",
    "parse_flowmap_csv",
    "simulate",
]
