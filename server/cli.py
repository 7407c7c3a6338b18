"""``progvalve serve``: the service's subcommand of the ``progvalve`` command line.

The domain library's CLI (:mod:`progvalve.cli`) knows nothing of the service: it loads the
subcommands registered under the ``progvalve.cli`` entry-point group, and this module is
registered there (``pyproject.toml``). The web dependencies are imported only when the
command runs, so ``progvalve run`` works without them.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

SERVE_DESCRIPTION = (
    "Starts the service: the dashboard at the printed address, the REST API under /api "
    "(its documentation at /docs), the live stream of runs and the 3D scene, with an "
    "embedded SQLite store in the data directory and the shipped flow maps loaded. The "
    "other commands work through it with --url or PROGVALVE_URL. Settings beyond these "
    "options come from PROGVALVE_* environment variables."
)
SERVE_EXAMPLES = """\
examples:
  progvalve serve                                   # http://127.0.0.1:8000/, store in ./var
  progvalve serve --port 8080 --data-dir /srv/progvalve
  PROGVALVE_URL=http://127.0.0.1:8000 progvalve calibrate rig.csv --out cal   # through it"""


def add_serve_command(sub: Any) -> None:
    """Add ``serve [--host] [--port] [--data-dir]`` to the ``progvalve`` subparsers."""
    s = sub.add_parser(
        "serve",
        help="start the web service (dashboard, REST API, live stream, batches)",
        description=SERVE_DESCRIPTION,
        epilog=SERVE_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    s.add_argument("--port", type=int, default=None, help="port (default 8000)")
    s.add_argument(
        "--data-dir", default=None, help="store directory (default $PROGVALVE_DATA_DIR or ./var)"
    )
    s.set_defaults(func=_cmd_serve)


def _cmd_serve(args: argparse.Namespace) -> int:
    try:
        from progvalve_server.config import Settings, environment_problems
        from progvalve_server.db import UnsupportedDatabaseError, sqlite_path
        from progvalve_server.main import serve
    except ImportError as exc:
        print(
            f"error: the service needs its extra dependencies ({exc.name} is missing); "
            "install them with: pip install 'progvalve[server]'",
            file=sys.stderr,
        )
        return 2
    unknown = environment_problems(os.environ)
    for var in unknown:
        print(f"warning: {var.message()}", file=sys.stderr)
    secrets = [var.name for var in unknown if var.secret]
    if secrets:
        print(
            f"error: not starting: {', '.join(secrets)} looks like a secret that no setting "
            "reads, so the server would run without it; rename it (the API token is "
            "PROGVALVE_API_TOKEN) or unset it",
            file=sys.stderr,
        )
        return 2
    overrides: dict[str, Any] = {}
    for key in ("host", "port", "data_dir"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    settings = Settings(**overrides)
    try:
        sqlite_path(settings.resolved_database_url)
    except UnsupportedDatabaseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    serve(settings)  # uvicorn with one worker; prints the URL first
    return 0
