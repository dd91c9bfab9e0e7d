"""``afrg estimator``: PSD frames in, force estimates out, over Zenoh (thin adapter).

Serves one cell (``--cell``) or many (``estimator.cells``, ``--cells 'cell*'`` or a list): it
subscribes ``afrg/<cell>/audio/psd`` of every matching cell and publishes one ``ForceEstimate``
per frame on that cell's ``afrg/<cell>/force/estimate``, with the frame's tick and time and the
estimator's name. The work is :mod:`afrg_estimator.batching`: one 40-frame stack per cell, one
forward pass per batch of the frames that arrived within ``estimator.batch_deadline_periods``
control periods; one cell is the same code with batches of one.

Frames whose band (``f_start_hz``, ``df_hz``, bin count) is not the one the model was trained on
(an encoder with other settings) are counted as invalid, logged once per burst, and answered
with an invalid estimate; a payload that is no PSD frame is counted invalid and not answered.
Every estimate carries the core's confidence and reason; one whose confidence is below
``estimator.min_confidence`` is published with ``valid = False`` (docs/estimator.md,
"Confidence"), so the controller's watchdog retracts.

Besides its own token (``afrg/<cell>/health/estimator``, ``--cell``) the service declares that
token for every cell it serves, named ones from the start and the cells a glob matches from
their first frame or their audio service's token, and answers their ``.../stats``. A cell
whose audio token goes away is no longer waited for and its stack is dropped; a glob-found
cell's token is withdrawn with it.

Hot swap: a :class:`~afrg_shared.messages.ModelSwap` query on ``afrg/<cell>/estimator/model`` (of a
served cell; ``afrg estimator swap``) loads another model file, checks its encoder settings against
the running model's and warms it up beside the running one, then switches every cell to it
between two batches, each cell keeping its 40-frame stack: no frame is dropped and no estimate
goes invalid for the swap. A refused model (another encoder, a file that does not load) leaves
the running one. Every ``ForceEstimate`` names its model (``model``: short SHA-256 of the file).

Scale-out: processes with the same ``estimator.group`` split the cells between them, each
serving those that rendezvous hashing over the group's live members (their liveliness tokens)
gives it; when a member goes, the others take its cells over (docs/estimator.md, "Scale-out").
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import msgpack
import zenoh

from afrg_shared.config import ConfigError, RuntimeSettings, section, setting
from afrg_shared.keys import CellKeys, cell_of, cell_pattern, cells_key, estimator_group, estimator_member, validate_name
from afrg_shared.messages import Message, ModelSwap, PsdFrame
from afrg_shared.runtime import Service, TypedPublisher

from .batching import CellAssignment, CellEstimators, FrameBatcher, Outcome, SwapRefused
from .confidence import DEFAULT_MIN_CONFIDENCE

ESTIMATOR_KINDS = ("psdregnet", "baseline")


@dataclass(frozen=True)
class EstimatorSettings:
    """The ``[estimator]`` section."""

    model_path: str = setting("", help="model file written by `afrg train` (empty: the shipped model)")
    kind: str = setting("psdregnet", choices=ESTIMATOR_KINDS)
    intra_op_threads: int = setting(1, lo=1, hi=64)
    warmup_runs: int = setting(20, lo=0, hi=10_000)
    min_confidence: float = setting(DEFAULT_MIN_CONFIDENCE, lo=0.0, hi=1.0,
                                    help="an estimate less confident than this is published invalid (0: never)")
    cells: tuple[str, ...] = setting(default_factory=tuple,
                                     help="cells to serve: names or globs such as 'cell*' (empty: this service's cell)")
    batch_deadline_periods: float = setting(0.25, lo=0.0, hi=10.0,
                                            help="a batch waits at most this many control periods for the frames "
                                                 "of the cells it expects")
    max_batch: int = setting(64, lo=1, hi=256, help="frames per forward pass at most")
    group: str = setting("", help="scale-out: the estimator processes of one group split the cells between them "
                                  "(liveliness, rendezvous hashing; empty: serve every matching cell)")
    member: str = setting("", help="this process's name in its group (empty: made from the host and PID)")

    def __post_init__(self) -> None:
        for name, value in (("group", self.group), ("member", self.member)):
            if value:
                try:
                    validate_name(f"estimator.{name}", value)
                except ValueError as exc:
                    raise ConfigError(str(exc)) from None
        for i, cells in enumerate(self.cells):
            try:
                cell_pattern(cells)
            except ValueError as exc:
                raise ConfigError(f"estimator.cells[{i}]: {exc}") from None


@dataclass(frozen=True)
class EstimatorConfig(RuntimeSettings):
    estimator: EstimatorSettings = section(EstimatorSettings)

    @property
    def served(self) -> tuple[str, ...]:
        """The names and globs of the cells this estimator serves."""
        return self.estimator.cells or (self.cell,)

    @property
    def deadline_s(self) -> float:
        return self.estimator.batch_deadline_periods / self.time.control_rate_hz


def build_estimators(settings: EstimatorSettings) -> tuple[CellEstimators, str]:
    """Load the model file and make the per-cell estimators (threads set, warmed up); returns
    them and the model file's path."""
    import torch

    from .core import set_intra_op_threads
    from .modelfile import ModelFileError, default_model_path, load_model

    model_path = settings.model_path or default_model_path()
    if not model_path:
        raise ModelFileError("estimator.model_path is empty and no shipped model is installed (--model PATH)")
    set_intra_op_threads(settings.intra_op_threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already fixed by earlier parallel work in this process
    bundle = load_model(Path(model_path))
    if bundle.free_speed is not None:  # the frames carry no mark of their encoding: say what it needs
        logging.getLogger("afrg.estimator").warning(
            "%s was trained on frames relative to the tool's free speed (nominal %.2f Hz): the audio service "
            "must run with audio.free_speed.measure = correct = true and nominal_hz = %.2f (afrg up --free-speed), "
            "or every estimate is biased", model_path, bundle.free_speed.get("nominal_hz", float("nan")),
            bundle.free_speed.get("nominal_hz", float("nan")))
    return CellEstimators.from_bundle(settings.kind, bundle, settings.min_confidence,
                                      settings.warmup_runs), str(model_path)


class CellPresence:
    """The health tokens and stats answers of the served cells other than the service's own."""

    def __init__(self, svc: Service, estimators: CellEstimators) -> None:
        self.svc = svc
        self.estimators = estimators
        self.tokens: dict[str, object] = {}
        self.pinned: set[str] = set()  # named in estimator.cells: served whether or not they are there

    def appear(self, cell: str) -> None:
        if cell != self.svc.settings.cell and cell not in self.tokens:
            self.tokens[cell] = self.svc.session.liveliness().declare_token(CellKeys(cell).health(self.svc.name))
            self.svc.log.info("serving cell %s", cell)

    def vanish(self, cell: str, *, moved: bool = False) -> None:
        """The cell is gone (or, ``moved``, another member of the group serves it now)."""
        token = self.tokens.pop(cell, None) if moved or cell not in self.pinned else None
        if token is not None:
            token.undeclare()
            self.svc.log.info("cell %s is gone", cell)

    def close(self) -> None:
        for token in self.tokens.values():
            token.undeclare()
        self.tokens.clear()

    def cells(self) -> dict[str, dict]:
        return {cell: {"estimates": st.seq, "valid": st.valid, "unusable": st.unusable}
                for cell, st in list(self.estimators.cells.items())}

    def on_stats_query(self, query: zenoh.Query) -> None:
        asked = zenoh.KeyExpr(str(query.key_expr))
        for cell in sorted(self.tokens):
            key = CellKeys(cell).stats(self.svc.name)
            if asked.intersects(zenoh.KeyExpr(key)):
                query.reply(key, msgpack.packb({**self.svc.stats(), "cell": cell}, use_bin_type=True))


#: how long a swap may wait for the batcher's thread to reach the gap between two batches
SWAP_TIMEOUT_S = 10.0


def swap_model(estimators: CellEstimators, batcher: FrameBatcher, request: ModelSwap, seq: int) -> ModelSwap:
    """Answer one :class:`ModelSwap` request: report the model in use (empty ``model_path``), or
    load, check and warm up the named file here and switch to it between two batches."""
    from .modelfile import ModelFileError, load_model

    current = estimators.model
    if not request.model_path:  # status: the model in use and its file
        path = str(estimators.bundle.path) if estimators.bundle is not None and estimators.bundle.path else ""
        return ModelSwap(seq=seq, t=request.t, model_path=path[:4096], ok=True, model=current, previous=current)
    try:
        prepared = estimators.prepare_swap(load_model(Path(request.model_path)))
        previous = batcher.call(lambda: estimators.apply_swap(prepared)).result(timeout=SWAP_TIMEOUT_S)
    except (ModelFileError, SwapRefused) as exc:
        return ModelSwap(seq=seq, t=request.t, model_path=request.model_path, ok=False, model=current,
                         previous=current, reason=f"refused, still running {current}: {exc}"[:1024])
    except Exception as exc:  # the batcher's thread did not take it in time, or it failed there
        return ModelSwap(seq=seq, t=request.t, model_path=request.model_path, ok=False, model=estimators.model,
                         previous=current, reason=f"the swap failed: {exc!r}"[:1024])
    return ModelSwap(seq=seq, t=request.t, model_path=request.model_path, ok=True, model=estimators.model,
                     previous=previous)


def answer_swap(svc: Service, estimators: CellEstimators, batcher: FrameBatcher, request: ModelSwap,
                reply: Callable[[ModelSwap], None]) -> None:
    """Do one swap request (:func:`swap_model`), log it and reply."""
    answer = swap_model(estimators, batcher, request, seq=estimators.swaps + 1)
    svc.log.info("model swap to %s: %s", request.model_path or "(status)",
                 f"now {answer.model} (was {answer.previous})" if answer.ok else answer.reason)
    reply(answer)


def main(config: EstimatorConfig) -> int:
    """Run the estimator service until SIGTERM/SIGINT."""
    estimators, model_path = build_estimators(config.estimator)
    with Service("estimator", config) as svc:
        publishers: dict[str, TypedPublisher] = {}  # the batcher's thread alone uses them
        events: queue.SimpleQueue = queue.SimpleQueue()  # (appear?, cell) or members for the main thread
        seen: set[str] = set()
        presence = CellPresence(svc, estimators)
        group = config.estimator.group
        me = (config.estimator.member or f"{socket.gethostname()}-{os.getpid()}") if group else None
        if me is not None:
            me = "".join(c if c.isalnum() or c in "_-" else "-" for c in me)[:64]
        assignment = CellAssignment(me)
        ignored = {"frames": 0}  # frames of cells another member of the group serves
        declared: list = []  # liveliness subscribers and the group token, undeclared at the end

        def publish(outcome: Outcome) -> None:
            keys = CellKeys(outcome.cell)
            if outcome.problem:
                svc.count(keys.audio_psd, "invalid")
                svc.burst_log.warning(f"band:{outcome.cell}", f"{keys.audio_psd}: {outcome.problem}")
            pub = publishers.get(outcome.cell)
            if pub is None:
                pub = publishers[outcome.cell] = svc.loop_publisher(keys.force_estimate)
            pub.put(outcome.estimate)

        def on_failure(items: list, exc: BaseException) -> None:
            for cell, _ in items:
                svc.count(CellKeys(cell).audio_psd, "dropped")
            svc.burst_log.warning(f"batch:{type(exc).__name__}", f"dropped {len(items)} frame(s): "
                                  f"estimating or publishing failed: {exc!r}", exc_info=exc)

        batcher = FrameBatcher(estimators, publish, deadline_s=config.deadline_s,
                               max_batch=config.estimator.max_batch, on_failure=on_failure)

        def on_message(key: str, msg: Message) -> None:
            if not isinstance(msg, PsdFrame):
                svc.count(key, "invalid")
                svc.burst_log.warning(f"kind:{key}", f"dropped a {msg.KIND} on {key}: not a PSD frame")
                return
            cell = cell_of(key)
            if cell not in seen:
                seen.add(cell)
                events.put((True, cell))
            if not assignment.owns(cell):
                ignored["frames"] += 1
                return
            batcher.put(cell, msg)

        def on_audio_health(sample: zenoh.Sample) -> None:
            cell = cell_of(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.DELETE:
                batcher.vanish(cell)
                seen.discard(cell)
            else:
                seen.add(cell)
            events.put((sample.kind == zenoh.SampleKind.PUT, cell))

        if me is not None:
            declared.append(svc.session.liveliness().declare_token(estimator_member(group, me)))

            def on_member(sample: zenoh.Sample) -> None:
                name = str(sample.key_expr).rsplit("/", 1)[-1]
                events.put(("member", name, sample.kind == zenoh.SampleKind.PUT))

            declared.append(svc.session.liveliness().declare_subscriber(estimator_group(group), on_member,
                                                                        history=True))
        for cells in config.served:
            if "*" not in cells:
                presence.pinned.add(cells)
                seen.add(cells)
                if assignment.owns(cells):
                    presence.appear(cells)
        def on_swap(request: ModelSwap, reply) -> None:  # loading takes a while: the main thread does it
            events.put(("swap", request, reply))

        for pattern in map(cell_pattern, config.served):
            svc.serve(cells_key(pattern, svc.keys.estimator_model), ModelSwap, on_swap,
                      lambda why: ModelSwap(seq=0, t=0.0, ok=False, model=estimators.model, reason=why))
            svc.subscribe_any(cells_key(pattern, svc.keys.audio_psd), on_message)
            declared.append(svc.session.liveliness().declare_subscriber(
                cells_key(pattern, svc.keys.health("audio")), on_audio_health, history=True))
            if cells_key(pattern, svc.keys.stats(svc.name)) != svc.keys.stats(svc.name):  # its own: Service's
                svc.queryable(cells_key(pattern, svc.keys.stats(svc.name)), presence.on_stats_query)
        svc.add_stats("estimator", lambda: estimators.name)
        svc.add_stats("model", lambda: {"model": estimators.model, "swaps": estimators.swaps,
                                        "path": str(estimators.bundle.path) if estimators.bundle else model_path})
        svc.add_stats("valid_estimates", lambda: sum(st.valid for st in list(estimators.cells.values())))
        svc.add_stats("cells", presence.cells)
        svc.add_stats("batching", batcher.stats.figures)
        if me is not None:
            svc.add_stats("group", lambda: {"group": group, "member": me, "members": sorted(assignment.members),
                                            "ignored_frames": ignored["frames"]})
        worker = threading.Thread(target=batcher.run, args=(svc.stop_event,), name="estimator-batches", daemon=True)
        worker.start()
        svc.log.info("estimating with %s from %s (model %s) for %s (batches: deadline %.2f ms, at most %d frames)",
                     estimators.name, model_path, estimators.model, ", ".join(config.served), config.deadline_s * 1e3,
                     config.estimator.max_batch)
        try:
            while not svc.stop_event.is_set():
                try:
                    event = events.get(timeout=0.2)  # short waits keep signal handlers responsive
                except queue.Empty:
                    continue
                if event[0] == "swap":
                    answer_swap(svc, estimators, batcher, *event[1:])
                    del event  # the query is finalised (its last reply sent) when nothing holds it
                    continue
                if event[0] == "member":
                    _, name, alive = event
                    members = (assignment.members | {name}) if alive else (assignment.members - {name})
                    if members != assignment.members:
                        assignment.set_members(members)
                        svc.log.info("group %s: members %s", group, ", ".join(sorted(assignment.members)))
                        for cell in sorted(seen):
                            if assignment.owns(cell):
                                presence.appear(cell)
                            else:
                                batcher.vanish(cell)
                                presence.vanish(cell, moved=True)
                    continue
                appeared, cell = event
                if appeared and not assignment.owns(cell):
                    continue
                (presence.appear if appeared else presence.vanish)(cell)
        finally:
            svc.stop()
            batcher.wake()
            worker.join(timeout=10.0)
            for obj in declared:
                obj.undeclare()
            presence.close()
    return 0
