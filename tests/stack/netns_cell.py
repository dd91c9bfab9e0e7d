"""Two "hosts" on one machine: network namespaces linked by a veth pair, the cell split across them.

:class:`NetnsCell` creates two namespaces with unique names, a veth pair between them
(``10.250.0.1/30`` on the cell side, ``10.250.0.2/30`` on the estimator side, ``lo`` up in both;
nothing in the root namespace routes to them), and starts the services inside with
``ip netns exec NS argv...``. That command execs into ``argv``, so each
:class:`~afrg_shared.procs.ManagedProcess` PID is the service's own and every process is stopped
by that PID. :meth:`NetnsCell.close` stops them and deletes both namespaces (which also removes
the veth pair); it runs even when start-up fails half way.

The cell's services are peers listening on the cell namespace's veth address; the estimator,
across the link, is a Zenoh client of the router, as docs/multihost.md recommends for a service on
another host: Zenoh re-opens a client's link to its router after any partition, while the direct
peer links the router introduces are opened once and, after a partition the two ends noticed at
different times, may never be again.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

from afrg_shared.procs import ManagedProcess, afrg_argv, wait_for

CELL_IP = "10.250.0.1"
ESTIMATOR_IP = "10.250.0.2"
ROUTER_PORT = 7447  # a fresh namespace has every port free
DRIVER = Path(__file__).with_name("netns_driver.py")


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, no iproute2)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def netns_available() -> str | None:
    """None when ``ip netns`` works here, else the reason it does not."""
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return None


class NetnsCell:
    """The cell in one namespace, the estimator in another (see module docstring)."""

    def __init__(self, model_path: Path, log_dir: Path, *, cell: str = "cell0", rate_hz: float = 100.0,
                 seed: int = 3, controller_set: tuple[str, ...] = ()) -> None:
        reason = netns_available()
        if reason:
            raise NetnsUnavailable(reason)
        self.model_path = Path(model_path)
        self.log_dir = Path(log_dir)
        self.cell = cell
        self.rate_hz = rate_hz
        self.seed = seed
        self.controller_set = tuple(controller_set)
        token = secrets.token_hex(3)
        self.cell_ns = f"afrg-{token}-cell"
        self.est_ns = f"afrg-{token}-est"
        self.cell_if = f"afc{token}"  # interface names: at most 15 characters
        self.est_if = f"afe{token}"
        self.router_endpoint = f"tcp/{CELL_IP}:{ROUTER_PORT}"
        self.procs: dict[str, ManagedProcess] = {}
        self.retired: list[ManagedProcess] = []
        self._created: list[str] = []
        #: extra environment of the services, e.g. {"RUST_LOG": "zenoh_transport=debug"} to debug links
        self.env: dict[str, str] = {}

    # ------------------------------------------------------------------ network

    def create_network(self) -> None:
        for ns in (self.cell_ns, self.est_ns):
            self.add_namespace(ns)
        self.add_veth((self.cell_ns, self.cell_if, CELL_IP), (self.est_ns, self.est_if, ESTIMATOR_IP))

    def add_namespace(self, ns: str) -> None:
        """Create network namespace ``ns`` (deleted again by :meth:`close`)."""
        result = _ip("netns", "add", ns, check=False)
        if result.returncode != 0:
            raise NetnsUnavailable(f"ip netns add {ns} failed: {result.stderr.strip()}")
        self._created.append(ns)

    @staticmethod
    def add_veth(*ends: tuple[str, str, str]) -> None:
        """A veth pair between two namespaces: ``(namespace, device, address)`` per end, each a /30
        address with the device and loopback up."""
        (ns_a, dev_a, _), (ns_b, dev_b, _) = ends
        _ip("link", "add", dev_a, "type", "veth", "peer", "name", dev_b)
        for ns, dev, addr in ends:
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")

    def set_link(self, up: bool) -> None:
        """Bring the estimator's end of the veth pair down (a partition) or up again."""
        _ip("-n", self.est_ns, "link", "set", self.est_if, "up" if up else "down")

    # ------------------------------------------------------------------ processes

    def _common(self, listen_ip: str | None) -> list[str]:
        """The options of a service in the cell's namespace (``listen_ip``: a peer listening there)
        or, ``None``, across the link: a Zenoh client of the router (docs/multihost.md)."""
        where = ["--listen", f"tcp/{listen_ip}:0"] if listen_ip else ["--zenoh-mode", "client"]
        return ["--connect", self.router_endpoint, "--cell", self.cell, *where,
                "--set", 'time.mode="lockstep"', "--set", f"time.control_rate_hz={self.rate_hz}"]

    def _start(self, name: str, ns: str, argv: list[str], log_name: str | None = None) -> ManagedProcess:
        proc = ManagedProcess(log_name or name, ["ip", "netns", "exec", ns, *argv], log_dir=self.log_dir,
                              env=self.env)
        self.procs[name] = proc
        return proc

    def estimator_argv(self) -> list[str]:
        return afrg_argv("estimator", *self._common(None), "--kind", "psdregnet",
                         "--model", str(self.model_path))

    def start(self) -> None:
        """Network, router, then the services (the estimator in its own namespace)."""
        self.create_network()
        router = self._start("router", self.cell_ns,
                             afrg_argv("router", "--listen", self.router_endpoint, "--cell", self.cell))
        if not wait_for(lambda: "router listening" in router.output() or not router.alive(), 60.0, 0.1) \
                or not router.alive():
            raise RuntimeError(f"the router did not start:\n{router.output()[-2000:]}")
        common = self._common(CELL_IP)
        self._start("robot_sim", self.cell_ns,
                    afrg_argv("robot-sim", *common, "--set", f"robot_sim.scenario.seed={self.seed}"))
        self._start("audio", self.cell_ns, afrg_argv("audio", "--source", "sim", *common))
        overrides = [arg for item in ('controller.feedback="acoustic"', *self.controller_set) for arg in ("--set", item)]
        self._start("controller", self.cell_ns, afrg_argv("controller", *common, *overrides))
        self._start("estimator", self.est_ns, self.estimator_argv())

    def kill_estimator(self) -> int:
        """SIGKILL the estimator by its PID (no clean shutdown); returns that PID."""
        proc = self.procs.pop("estimator")
        pid = proc.pid
        proc.kill()
        proc.stop()  # closes the log
        self.retired.append(proc)
        return pid

    def restart_estimator(self) -> ManagedProcess:
        """Start a new estimator process in its namespace (after :meth:`kill_estimator`)."""
        if "estimator" in self.procs:
            raise RuntimeError("the estimator is still running")
        restarts = sum(p.name.startswith("estimator") for p in self.retired)
        return self._start("estimator", self.est_ns, self.estimator_argv(), log_name=f"estimator-{restarts + 1}")

    def pids(self) -> dict[str, int]:
        return {name: p.pid for name, p in self.procs.items()}

    def dead(self) -> dict[str, str]:
        """Services that exited, with the tail of their logs."""
        return {name: p.output()[-2000:] for name, p in self.procs.items() if not p.alive()}

    # ------------------------------------------------------------------ jobs

    def driver(self, job_id: str, **options) -> "DriverRun":
        """Start the job driver in the cell's namespace for one job (options: netns_driver flags)."""
        argv = [sys.executable, str(DRIVER), "--connect", self.router_endpoint, "--listen", f"tcp/{CELL_IP}:0",
                "--cell", self.cell, "--job-id", job_id, "--rate-hz", str(self.rate_hz)]
        for name, value in options.items():
            argv += [f"--{name.replace('_', '-')}", str(value)]
        proc = ManagedProcess(f"driver-{job_id}", ["ip", "netns", "exec", self.cell_ns, *argv],
                              log_dir=self.log_dir)
        self.retired.append(proc)
        return DriverRun(proc)

    # ------------------------------------------------------------------ teardown

    def close(self) -> None:
        for proc in reversed(list(self.procs.values()) + self.retired):
            try:
                proc.stop(timeout_s=10.0)
            except Exception:  # keep tearing down: the namespaces must go whatever happened
                pass
        self.procs.clear()
        for ns in reversed(self._created):
            _ip("netns", "del", ns, check=False)  # also removes the veth pair
        self._created.clear()
        if _ip("link", "show", "dev", self.cell_if, check=False).returncode == 0:
            _ip("link", "del", self.cell_if, check=False)  # set-up failed before it moved into a namespace

    def __enter__(self) -> "NetnsCell":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DriverRun:
    """The JSON lines of one driver process, read from its log."""

    def __init__(self, proc: ManagedProcess) -> None:
        self.proc = proc

    def lines(self) -> list[dict]:
        out = []
        for line in self.proc.output().splitlines():
            line = line.strip()
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # a line still being written
        return out

    def find(self, predicate) -> dict | None:
        return next((rec for rec in self.lines() if predicate(rec)), None)

    def wait(self, predicate, timeout_s: float) -> dict | None:
        """The first line matching ``predicate``, polling the log until ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec = self.find(predicate)
            if rec is not None or time.monotonic() > deadline:
                return rec
            if not self.proc.alive():
                return self.find(predicate)
            time.sleep(0.01)

    def final(self, timeout_s: float) -> dict:
        """The driver's final record; fails with the driver's log when there is none.

        Returns as soon as the line is written: after a partition the driver's session close
        can wait ~10 s for links that are gone.
        """
        rec = self.wait(lambda r: r.get("event") == "final", timeout_s)
        if rec is None:
            raise AssertionError(f"the job driver gave no final status:\n{self.proc.output()[-3000:]}")
        return rec
