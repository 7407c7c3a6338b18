"""``python -m progvalve.cli``: the ``progvalve`` command."""

from progvalve.cli import main

raise SystemExit(main())
