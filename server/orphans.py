"""Child processes that end when the service process dies (standard library only).

The simulation pool's workers are children of the service process. If that process is killed
(``kill -9``, an out-of-memory kill), a worker busy with a long run would go on with it.
:func:`watch_parent`, run in each child at start, polls the parent's pid and exits the child
once it changes (the child was re-parented). An idle worker also exits as soon as its pipe to
the service closes. The module imports nothing heavy.
"""

from __future__ import annotations

import os
import threading
import time

PARENT_POLL_S = 0.5
"""How often a child looks at its parent's pid."""


def parent_gone(parent_pid: int) -> bool:
    """True once this process no longer has ``parent_pid`` as its parent."""
    return os.getppid() != parent_pid


def watch_parent(poll_s: float = PARENT_POLL_S) -> None:
    """Start a daemon thread that ends this process when its parent process dies."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if parent_gone(parent):
                os._exit(0)

    threading.Thread(target=watch, name="progvalve-parent-watch", daemon=True).start()
