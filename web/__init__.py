"""The dashboard's static files (``index.html``, ``app.js``, ``js/``, ``style.css``, ``vendor/``).

Not Python code: this file makes ``web/`` the package ``progvalve_server.web``, so that the
wheel ships the dashboard as package data and the service finds it with
:mod:`importlib.resources`, installed or in a checkout (``pyproject.toml``).
"""
