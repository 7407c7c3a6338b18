"""Compiled simulation core: the reference plant and controllers under numba (issue 5).

The same machine, true valves, trajectory, working modes and ARC/DRC/PID controllers as the
readable reference loop of :mod:`progvalve.sim`, compiled with numba into one kernel that
works on flat float arrays. Use it through ``progvalve.simulate(config, engine="fast")``.

* :mod:`.pack` turns a :class:`~progvalve.config.RunConfig`, the
  :class:`~progvalve.boom.BoomParams` and the five :class:`~progvalve.flowmap.FlowMap` into
  those arrays (numpy only); :mod:`.layout` names their entries.
* ``_flowmap``, ``_plant``, ``_control`` and ``_loop`` are the compiled ports of
  :mod:`progvalve.flowmap`, :mod:`progvalve.boom`/:mod:`progvalve.valves`,
  :mod:`progvalve.modes`/:mod:`progvalve.arc`/:mod:`progvalve.pid` and the sampling loop.
  They repeat the reference's floating-point operations in the same order, so both engines
  give the same numbers (``tests/progvalve/test_fast.py`` checks it).
* :mod:`.engine` drives a run and returns the usual :class:`~progvalve.sim.SimResult`.

numba is an optional dependency (``pip install 'progvalve[fast]'``); importing this package
does not import it. The compiled code is cached on disk (:mod:`._jit`), so only the first run
on a machine pays the compile.
"""

from progvalve.fast.engine import available, kernel_function, simulate_fast, warm_up
from progvalve.fast.pack import PackedRun, pack_run

__all__ = ["PackedRun", "available", "kernel_function", "pack_run", "simulate_fast", "warm_up"]
