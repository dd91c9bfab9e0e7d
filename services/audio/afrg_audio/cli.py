"""``afrg audio``: argument parsing only; the work is :func:`afrg_audio.service.main`."""

from __future__ import annotations

from afrg_shared.cli import Command, config_from_args, service_parser, toml_str


def _run(argv: list[str]) -> int:
    parser = service_parser("afrg audio", "Audio service: audio source in, PSD frames out (or raw audio out).")
    parser.add_argument("--source", metavar="SOURCE",
                        help="sim (AudioChunks on audio/raw), file:PATH (WAV/FLAC), device or device:NAME")
    parser.add_argument("--publish-raw", action="store_true",
                        help="publish the file/device audio on audio/raw instead of encoding it "
                             "(a remote microphone host)")
    args = parser.parse_args(argv)
    extra = []
    if args.source:
        extra.append("audio.source=" + toml_str(args.source))
    if args.publish_raw:
        extra.append('audio.role="publish-raw"')

    from afrg_shared.runtime import configure_logging

    from .config import AudioServiceConfig
    from .service import main

    config = config_from_args(AudioServiceConfig, args, extra_overrides=extra)
    configure_logging(config.log_level)
    return main(config)




COMMAND = Command("audio service: PSD frames from simulated audio, a WAV/FLAC file or a live device", _run)
