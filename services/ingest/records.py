"""Records every ingest decoder may produce besides its sensor samples.

A decoder of a source that runs its own attitude filter (a flight controller's
ATTITUDE_QUATERNION, the reference firmware's estimate frame) yields
:class:`BoardAttitudeRecord`s; ingest publishes them as estimates of variant
:data:`BOARD_VARIANT`, so the source's own filter is scored and recorded beside ours.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The variant name under which a source's own attitude estimate is published.
BOARD_VARIANT = "board"


@dataclass(frozen=True)
class BoardAttitudeRecord:
    """The source's own attitude estimate for one IMU sample."""

    seq: int  #: the seq of the IMU sample it belongs to (the estimate's input_seq)
    t_device_ns: int  #: that sample's device time
    quat_wxyz: tuple[float, float, float, float]  #: body→NED, scalar first
    flags: int = 0  #: the estimate's Flag bits (e.g. the source said it is not aligned yet)
