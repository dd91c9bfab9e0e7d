"""Key expressions of the AFRG Zenoh contract (SPEC §2), built from a cell name.

Every key lives under ``afrg/<cell>/`` so one Zenoh network can carry many cells. This module
is the only place key strings are spelled; services ask a :class:`CellKeys` for them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: Bumped when a key's meaning or payload changes incompatibly.
KEYSPACE_VERSION = 1

_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_GLOB = re.compile(r"^[A-Za-z0-9_\-*]{1,64}$")


def validate_name(kind: str, name: str) -> str:
    """Return ``name`` if it is a legal single key chunk, else raise ``ValueError``."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{kind} {name!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return name


def cell_pattern(cells: str) -> str:
    """The Zenoh key chunk matching the cells ``cells`` names: a name, or a glob with ``*``.

    Raises
    ------
    ValueError
        ``cells`` is not 1-64 characters of ``[A-Za-z0-9_-*]``.
    """
    if not isinstance(cells, str) or not _GLOB.match(cells):
        raise ValueError(f"cells {cells!r} must be a cell name or a glob of [A-Za-z0-9_-] and '*'")
    if cells == "*":
        return "*"
    return re.sub(r"\*+", "$*", cells)  # a wildcard inside a chunk is $* in a key expression


def cells_key(pattern: str, key: str) -> str:
    """``key`` (one cell's, from :class:`CellKeys`) for every cell ``pattern`` (a
    :func:`cell_pattern`) matches: ``cells_key("cell$*", CellKeys().audio_psd)`` is
    ``afrg/cell$*/audio/psd``."""
    return f"afrg/{pattern}/{key.split('/', 2)[2]}"


def cell_of(key: str) -> str:
    """The cell of a concrete key ``afrg/<cell>/...``."""
    return key.split("/", 2)[1]


def estimator_group(group: str) -> str:
    """Liveliness tokens of the estimator processes that split cells as ``group`` (one per process)."""
    return f"afrg/_estimators/{validate_name('estimator group', group)}/*"


def estimator_member(group: str, member: str) -> str:
    """The liveliness token of one estimator process of ``group``."""
    return estimator_group(group)[:-1] + validate_name("estimator member", member)


@dataclass(frozen=True)
class CellKeys:
    """All key expressions of one robot cell."""

    cell: str = "cell0"

    def __post_init__(self) -> None:
        validate_name("cell name", self.cell)

    @property
    def root(self) -> str:
        return f"afrg/{self.cell}"

    @property
    def all(self) -> str:
        """Everything of this cell (what the telemetry bridge subscribes to)."""
        return f"{self.root}/**"

    @property
    def audio_raw(self) -> str:
        return f"{self.root}/audio/raw"

    @property
    def audio_psd(self) -> str:
        return f"{self.root}/audio/psd"

    @property
    def tool_free_speed(self) -> str:
        return f"{self.root}/tool/free_speed"

    @property
    def tool_disc(self) -> str:
        """The disc-life tracker's state (:class:`~afrg_shared.messages.DiscState`)."""
        return f"{self.root}/tool/disc"

    @property
    def tool_disc_control(self) -> str:
        """Queryable of the disc-life tracker: payload ``replaced`` resets it (``afrg disc
        replaced``), ``status`` leaves it; the reply is its :class:`DiscState`."""
        return f"{self.root}/tool/disc/control"

    @property
    def force_estimate(self) -> str:
        return f"{self.root}/force/estimate"

    @property
    def estimator_model(self) -> str:
        """Queryable of the estimator serving this cell: a :class:`~afrg_shared.messages.ModelSwap`
        request loads another model file between two frames (hot swap, ``afrg estimator swap``), or
        with an empty path reports the model in use; the reply is a ``ModelSwap`` too."""
        return f"{self.root}/estimator/model"

    @property
    def force_measured(self) -> str:
        return f"{self.root}/force/measured"

    @property
    def force_arm(self) -> str:
        """The arm's own TCP wrench estimate (:class:`~afrg_shared.messages.ArmWrench`)."""
        return f"{self.root}/force/arm"

    @property
    def robot_state(self) -> str:
        return f"{self.root}/robot/state"

    @property
    def robot_command(self) -> str:
        return f"{self.root}/robot/command"

    @property
    def process_truth(self) -> str:
        return f"{self.root}/process/truth"

    @property
    def job_control(self) -> str:
        """Queryable for job start/stop/status requests."""
        return f"{self.root}/job/control"

    @property
    def job_events(self) -> str:
        """Job progress and result events."""
        return f"{self.root}/job/events"

    @property
    def health_all(self) -> str:
        return f"{self.root}/health/*"

    def health(self, service: str) -> str:
        """Liveliness token of one service."""
        return f"{self.root}/health/{validate_name('service name', service)}"

    def stats(self, service: str) -> str:
        """Queryable returning one service's message counters (msgpack map)."""
        return f"{self.health(service)}/stats"
