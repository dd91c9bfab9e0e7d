"""A minimal service for runtime tests: echoes every message type from test/in/<kind> to
test/out/<kind> through the codec, using the real shared runtime."""

from __future__ import annotations

import sys

from afrg_shared.cli import config_from_args, service_parser
from afrg_shared.config import RuntimeSettings
from afrg_shared.messages import message_types
from afrg_shared.runtime import Service, configure_logging


def main(config: RuntimeSettings) -> int:
    with Service("echo", config) as svc:
        for kind, cls in message_types().items():
            pub = svc.publisher(f"{svc.keys.root}/test/out/{kind}")
            svc.subscribe(f"{svc.keys.root}/test/in/{kind}", cls, pub.put)
        print("echo ready", flush=True)
        svc.wait()
    print("echo clean exit", flush=True)
    return 0


if __name__ == "__main__":
    args = service_parser("echo", __doc__).parse_args(sys.argv[1:])
    cfg = config_from_args(RuntimeSettings, args)
    configure_logging(cfg.log_level)
    sys.exit(main(cfg))
