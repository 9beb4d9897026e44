"""The thesis's text log (docs/wire-protocol.md, "Thesis text log"): the decoder is
:class:`~triax.services.ingest.thesis_log.ThesisLogDecoder` at ``--text-rate``."""

from __future__ import annotations

from triax.services.ingest.thesis_log import ThesisLogDecoder


def decoder(cfg) -> ThesisLogDecoder:
    return ThesisLogDecoder(cfg.text_rate_hz)
