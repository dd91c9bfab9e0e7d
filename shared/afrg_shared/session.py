"""The one Zenoh session factory of the project.

Peer mode with explicit endpoints and multicast scouting off by default (SPEC §9: multicast does
not work on loopback here, and explicit endpoints keep tests hermetic).
"""

from __future__ import annotations

import json
import threading

import zenoh

from .config import ZenohSettings

_log_once = threading.Lock()
_log_ready = False


def _init_zenoh_logging() -> None:
    global _log_ready
    with _log_once:
        if not _log_ready:
            zenoh.init_log_from_env_or("error")
            _log_ready = True


#: Where a peer listens when it is told only whom to connect to (see :func:`zenoh_config`).
PEER_DEFAULT_LISTEN = "tcp/127.0.0.1:0"


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Translate our settings into a ``zenoh.Config``.

    Zenoh routes data between peers only over direct peer links (a router introduces them), so a
    peer that connects but listens nowhere can reach the router and nobody else. Such a peer
    therefore listens on an ephemeral loopback port; across hosts, set ``zenoh.listen`` to an
    address the other hosts can reach.
    """
    listen = list(settings.listen)
    if settings.mode == "peer" and settings.connect and not listen:
        listen = [PEER_DEFAULT_LISTEN]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    # Zenoh's defaults (2 batches per queue, drop after 1 ms) lose lock-step messages whenever a
    # busy 2-core machine deschedules the transmit task for a moment. A deeper queue and a
    # longer wait make drops mean "this consumer is really behind", which only a bystander can be.
    conf.insert_json5("transport/link/tx/queue/size", json.dumps(
        {name: 16 for name in ("control", "real_time", "interactive_high", "interactive_low", "data_high",
                               "data", "data_low", "background")}))
    conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "5000")
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; close it with ``session.close()`` or use it as a context manager."""
    _init_zenoh_logging()
    return zenoh.open(zenoh_config(settings))
