"""The rig's framed binary protocol (docs/wire-protocol.md), the default format: the decoder is
:class:`~triax.services.ingest.protocol.RigStreamDecoder`, its scales from ``--gyro-range`` and
``--accel-scale-mg``."""

from __future__ import annotations

from triax.services.ingest.protocol import RigStreamDecoder


def decoder(cfg) -> RigStreamDecoder:
    return RigStreamDecoder(cfg.scales)
