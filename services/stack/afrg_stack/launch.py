"""Starting a cell's processes on loopback: the router, the services, and waiting for them.

One implementation for ``afrg up``, the experiments' loopback stack and ``afrg bench stack``.
Every process is a :class:`~afrg_shared.procs.ManagedProcess`, stopped by PID.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import zenoh

from afrg_shared.keys import CellKeys
from afrg_shared.procs import ManagedProcess, afrg_argv, wait_for


def start_router(endpoint: str, cell: str, log_dir: Path, timeout_s: float = 60.0) -> ManagedProcess:
    """``afrg router`` listening on ``endpoint``; raises ``RuntimeError`` if it does not come up."""
    router = ManagedProcess("router", afrg_argv("router", "--listen", endpoint, "--cell", cell), log_dir=log_dir)
    if not wait_for(lambda: "router listening" in router.output() or not router.alive(), timeout_s) \
            or not router.alive():
        output = router.output()[-1500:]
        router.stop()
        raise RuntimeError(f"the router did not start:\n{output}")
    return router


def wait_for_services(session: zenoh.Session, keys: CellKeys, wanted: Iterable[str],
                      procs: Sequence[ManagedProcess], timeout_s: float) -> set[str]:
    """Wait until every service in ``wanted`` holds its health token; returns the ones seen.

    Gives up early when one of ``procs`` exits, and raises ``RuntimeError`` with the output of
    the processes that died.
    """
    wanted = set(wanted)
    alive: set[str] = set()
    sub = session.liveliness().declare_subscriber(
        keys.health_all, lambda s: alive.add(str(s.key_expr).rsplit("/", 1)[-1]), history=True)
    try:
        ok = wait_for(lambda: wanted <= alive or any(not p.alive() for p in procs), timeout_s, 0.1)
    finally:
        sub.undeclare()
    if not ok or not wanted <= alive:
        dead = [p for p in procs if not p.alive()]
        detail = "\n".join(f"--- {p.name} (exit {p.popen.returncode}):\n{p.output()[-1500:]}" for p in dead)
        raise RuntimeError(f"services did not come up: missing {sorted(wanted - alive)}\n{detail}")
    return alive


def stop_all(procs: Sequence[ManagedProcess], session: zenoh.Session | None = None,
             timeout_s: float = 15.0) -> None:
    """Close ``session``, then stop ``procs`` in reverse start order (telemetry flushes on SIGTERM)."""
    if session is not None:
        session.close()
    for proc in reversed(procs):
        proc.stop(timeout_s=timeout_s)
