"""AFRG audio service: audio sources and the real-time PSD encoder.

- :mod:`afrg_audio.encoder` -- ``EncoderSettings`` and ``PsdEncoder`` (the core, shared with
  the estimator's training code).
- :mod:`afrg_audio.stream` -- indexed blocks to PSD frames: gaps, warm-up, tick rules.
- :mod:`afrg_audio.sources` -- file (WAV/FLAC) and live device sources.
- :mod:`afrg_audio.service` -- the Zenoh adapter (``afrg audio``); :mod:`afrg_audio.bench` --
  ``afrg bench encoder``.
"""
