"""``afrg estimator swap``: ask a running estimator to load another model file (hot swap).

The client side of the estimator's ``afrg/<cell>/estimator/model`` queryable
(:func:`afrg_estimator.service.swap_model`): one :class:`~afrg_shared.messages.ModelSwap` request,
every answering estimator's reply (a scale-out group has several). The path is resolved here and
read on the estimator's host, so both must see the file at that path (one host, or a shared
directory). ``--status`` only asks which model is in use.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence

import zenoh

from afrg_shared.keys import CellKeys
from afrg_shared.messages import MessageError, ModelSwap


class SwapError(RuntimeError):
    """No estimator answered, or one answered with something that is not a ModelSwap."""


def request_swap(session: zenoh.Session, cell: str, model_path: str | Path | None, *,
                 timeout_s: float = 30.0, ready_timeout_s: float = 0.0) -> list[ModelSwap]:
    """Send one swap request (``model_path`` None: status only) to the estimator(s) of ``cell``;
    return every reply. With ``ready_timeout_s`` the request is repeated while no estimator's
    queryable is reachable (a service still starting). Raises :class:`SwapError` when none answers."""
    key = CellKeys(cell).estimator_model
    path = "" if model_path is None else str(Path(model_path).resolve())
    request = ModelSwap(seq=1, t=0.0, model_path=path)
    deadline = time.monotonic() + ready_timeout_s
    while True:
        replies = []
        for reply in session.get(key, payload=request.encode(), timeout=timeout_s):
            if reply.ok is None:
                raise SwapError(f"an estimator on {key} answered with an error: {reply.err.payload.to_string()}")
            try:
                replies.append(ModelSwap.decode(reply.ok.payload.to_bytes()))
            except MessageError as exc:
                raise SwapError(f"an estimator on {key} answered with an invalid ModelSwap: {exc}") from None
        if replies or time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    if not replies:
        raise SwapError(f"no estimator answered on {key} within {timeout_s:g} s (is `afrg estimator` serving cell "
                        f"{cell!r}?)")
    return replies


def main(argv: Sequence[str] | None = None) -> int:
    """``afrg estimator swap --model PATH | --status``: 0 if every answering estimator runs the model."""
    from afrg_shared.cli import config_from_args, service_parser
    from afrg_shared.config import ConfigError, RuntimeSettings
    from afrg_shared.session import open_session

    p = service_parser("afrg estimator swap", "Load another model file into a running estimator between two "
                       "frames (no restart, no frame dropped); a model for another encoder is refused and the "
                       "running one kept.")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--model", metavar="PATH", help="model file to run (read on the estimator's host)")
    what.add_argument("--status", action="store_true", help="only print the model in use")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S", help="wait this long for the answers")
    a = p.parse_args(argv)
    try:
        settings = config_from_args(RuntimeSettings, a)
    except ConfigError as exc:
        print(f"afrg estimator swap: {exc}", file=sys.stderr)
        return 2
    if a.model and not Path(a.model).is_file():
        print(f"afrg estimator swap: {a.model} is not a file", file=sys.stderr)
        return 2
    with open_session(settings.zenoh) as session:
        try:
            replies = request_swap(session, settings.cell, None if a.status else a.model, timeout_s=a.timeout)
        except SwapError as exc:
            print(f"afrg estimator swap: {exc}", file=sys.stderr)
            return 1
    for r in replies:
        if a.status:
            print(f"cell {settings.cell}: model {r.model}")
        elif r.ok:
            print(f"cell {settings.cell}: now model {r.model} (was {r.previous})")
        else:
            print(f"cell {settings.cell}: {r.reason}", file=sys.stderr)
    return 0 if all(r.ok for r in replies) else 1


__all__ = ["SwapError", "request_swap", "main"]
