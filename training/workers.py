"""What every process of the project's fork pools (scan synthesis, sample caching) does first."""
from __future__ import annotations

import signal


def default_signals() -> None:
    """SIGTERM and SIGHUP back to the system's default in a forked pool worker: the process ends when
    the pool's ``terminate()`` (its ``with`` block's exit) signals it. A worker inherits the Python
    handler ``ngif`` installs (``app.cli``), which runs only when the interpreter gets control, so a
    worker held in C code ignored the signal, and the pool's exit waited on it until the test's
    timeout (CI, twice in a day, in ``ngif synth``'s pool after its scans were all made)."""
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, signal.SIG_DFL)
