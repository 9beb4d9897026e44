"""What ingest asks of every input decoder (the rig's binary frames, the thesis's text log, the
line formats, MAVLink), so that its read loop has one path for all of them.

``scan(data)`` takes the bytes read and gives back the items found in them; ``records(items,
host_ns)`` turns those into records (for most decoders they already are: decoding happens in
the scan), ``host_ns`` being when each item was read; ``estimate_due`` is true while a board's
own estimate of the latest sample is still to come, so a reader that stops may wait for it.
"""

from __future__ import annotations


class DecoderBase:
    """A decoder that decodes while it scans: :meth:`records` gives the scanned items back."""

    #: the board's estimate of the latest scanned sample has not been scanned yet
    estimate_due: bool = False

    @staticmethod
    def records(items: list, host_ns: list[int] | None = None) -> list:
        return items

    def feed(self, data: bytes) -> list:
        return self.scan(data)

    def scan(self, data: bytes) -> list:  # pragma: no cover — every decoder has its own
        raise NotImplementedError
