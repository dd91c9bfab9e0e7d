"""Scale-out over two estimator "hosts" (issue 19 item 2): two estimator processes in a group, in
network namespaces of their own, serve one grinding cell; the one serving it is killed mid-job.
The controller retracts within its watchdog (the estimates stop, then restart from an empty
stack on the other host), and the other host serves the next job without any restart.
"""

from __future__ import annotations

import datetime

import pytest
from conftest import CONTROLLER_SET
from prerequisites import missing_prerequisite
from netns_group import GROUP
from test_faults import ZENOH_LEASE_S, _assert_next_job_succeeds, _assert_safe_fault, _start_fault_job

from afrg_estimator.batching import CellAssignment
from afrg_shared.procs import wait_for

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def group_cell(request, stack_model, tmp_path_factory):
    from netns_cell import NetnsUnavailable, netns_available
    from netns_group import NetnsEstimatorGroup

    reason = netns_available()
    if reason:
        missing_prerequisite("multi-host and faults (network namespaces)", reason)
    cell = NetnsEstimatorGroup(stack_model, tmp_path_factory.mktemp("netns-group") / "logs",
                               controller_set=CONTROLLER_SET)
    request.addfinalizer(cell.close)
    try:
        cell.start()
    except NetnsUnavailable as exc:
        missing_prerequisite("multi-host and faults (network namespaces)", str(exc))
    return cell


def test_killing_the_serving_estimator_host_moves_the_cell_and_the_controller_retracts_meanwhile(group_cell):
    owners = CellAssignment("e1")
    owners.set_members({"e1", "e2"})
    serving = owners.owner(group_cell.cell)
    other = "e2" if serving == "e1" else "e1"
    procs = group_cell.procs
    # the root namespace reaches neither host: the members' logs say who serves the cell
    assert wait_for(lambda: all("members e1, e2" in procs[m].output() for m in ("e1", "e2")), 60.0, 0.1), \
        {m: procs[m].output()[-1500:] for m in ("e1", "e2")}
    assert wait_for(lambda: f"cell {group_cell.cell} is gone" in procs[other].output(), 10.0, 0.1)
    assert f"cell {group_cell.cell} is gone" not in procs[serving].output()
    before = procs[other].output().count(f"serving cell {group_cell.cell}")
    driver = _start_fault_job(group_cell, "scale-out")
    killed_at = datetime.datetime.now()
    group_cell.kill(serving)
    final = driver.final(timeout_s=120.0)
    _assert_safe_fault(final, f"estimator host {serving} killed")
    alone = f"group {GROUP}: members {other}"  # the whole line's end: "members e1" is also in "members e1, e2"

    def stamp(line: str) -> datetime.datetime:
        return datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")

    def alone_since_kill() -> list[str]:  # a member may log itself alone at start-up, before the other
        return [ln for ln in procs[other].output().splitlines()
                if ln.rstrip().endswith(alone) and stamp(ln) >= killed_at]

    assert wait_for(lambda: alone_since_kill(), 30.0, 0.1)
    # the survivor's log stamps when it saw the member go: by the killed process's links closing,
    # not at the end of Zenoh's 10 s lease (a host gone silent would take that long)
    line = alone_since_kill()[0]
    moved_s = (stamp(line) - killed_at).total_seconds()
    assert moved_s < ZENOH_LEASE_S, line
    print(f"cell moved to {other} {moved_s * 1e3:.0f} ms after the kill")
    assert procs[other].output().count(f"serving cell {group_cell.cell}") == before + 1  # it took the cell over
    assert not group_cell.dead(), group_cell.dead()
    _assert_next_job_succeeds(group_cell, "after-move", group_cell.pids())
