"""Two estimator "hosts" for one cell: :class:`~netns_cell.NetnsCell` plus a third namespace.

The second estimator namespace hangs off the cell's namespace by its own veth pair
(``10.250.0.5/30`` on the cell side, ``10.250.0.6/30`` on the estimator side). Each estimator is
a Zenoh client of the router (as the first one in :class:`~netns_cell.NetnsCell`): the two hosts
need no route to each other, the second one only one to the router's address. Both estimators run in one ``estimator.group``: the cell is
served by the one rendezvous hashing picks among the live members, and by the other once that
one is gone.
"""

from __future__ import annotations

from netns_cell import NetnsCell, _ip

from afrg_shared.procs import afrg_argv

CELL_IP2 = "10.250.0.5"
ESTIMATOR2_IP = "10.250.0.6"
GROUP = "netns"


class NetnsEstimatorGroup(NetnsCell):
    """The cell in one namespace, estimator members ``e1`` and ``e2`` in one namespace each."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.est2_ns = self.est_ns + "2"
        self.cell_if2, self.est_if2 = self.cell_if + "b", self.est_if + "b"

    def create_network(self) -> None:
        super().create_network()
        self.add_namespace(self.est2_ns)
        self.add_veth((self.cell_ns, self.cell_if2, CELL_IP2), (self.est2_ns, self.est_if2, ESTIMATOR2_IP))
        # the router listens on the first link's address: the second host reaches it through its own link
        _ip("-n", self.est2_ns, "route", "add", "10.250.0.0/30", "via", CELL_IP2)

    def member_argv(self, member: str) -> list[str]:
        return afrg_argv("estimator", *self._common(None), "--kind", "psdregnet",
                         "--model", str(self.model_path), "--cell", f"home-{member}", "--cells", self.cell,
                         "--set", f'estimator.group="{GROUP}"', "--set", f'estimator.member="{member}"')

    def estimator_argv(self) -> list[str]:
        return self.member_argv("e1")  # what NetnsCell.start runs in est_ns

    def start(self) -> None:
        super().start()
        self.procs["e1"] = self.procs.pop("estimator")
        self._start("e2", self.est2_ns, self.member_argv("e2"))

    def kill(self, member: str) -> int:
        """SIGKILL one member by its PID; returns that PID."""
        proc = self.procs.pop(member)
        pid = proc.pid
        proc.kill()
        proc.stop()
        self.retired.append(proc)
        return pid
