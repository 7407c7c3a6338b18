"""The catalogue flow maps shipped with progvalve (CSV, docs/model/flowmaps.md).

Not Python code: this file makes ``data/flowmaps/`` the package ``progvalve.data``, so that the
wheel ships the maps as package data and :func:`progvalve.flowmap.default_flowmap_paths` finds
them with :mod:`importlib.resources`, installed or in a checkout (``pyproject.toml``).
"""
