"""Recordings users already have, read into :class:`~triax.datasets.Trial` objects.

========  =====================================================  ==========================
format    PATH                                                   module
========  =====================================================  ==========================
rosbag2   a ROS 2 bag: its folder, or one ``.mcap`` / ``.db3``    :mod:`.rosbag2`
euroc     an ASL folder (EuRoC MAV, TUM-VI): the one holding      :mod:`.euroc`
          ``mav0/``
csv       a CSV file with a column map (:mod:`triax.services.     :mod:`.csvfile`
          ingest.formats.columns`)
========  =====================================================  ==========================

PATH may also be a directory of such recordings (each is one trial). Every reader gives the
IMU stream with its stamps and the reference with its own, and ends in
:func:`.streams.build_trial`, which pairs the reference with the IMU samples by time
(:mod:`triax.pairing`). docs/inputs.md describes each format, its options, units and frames,
and how to add one.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from pathlib import Path

from triax.datasets import DatasetError, Trial

#: format → module (each has ``find(path) -> list[Path]`` and ``load(path, options) -> Trial``).
FORMATS = {"rosbag2": "rosbag2", "euroc": "euroc", "csv": "csvfile"}


@dataclass(frozen=True)
class RecordingOptions:
    """The options of every recording format (each reader uses its own; see docs/inputs.md)."""

    # rosbag2
    imu_topic: str | None = None
    mag_topic: str | None = None
    reference_topic: str | None = None
    reference_frame: str | None = None  #: the child frame of a TF / Odometry reference
    stamps: str = "header"  #: "header" (the messages' header stamps) or "receive" (the bag's)
    # euroc
    reference_sensor: str | None = None  #: the ASL sensor folder of the reference
    # csv
    columns: str | None = None
    delimiter: str = "auto"  #: a name of columns.DELIMITERS
    gyr_unit: str = "deg/s"  #: the live CSV format's defaults (columns.DEFAULT_UNITS)
    acc_unit: str = "g"
    mag_unit: str = "uT"
    reference_earth: str = "NED"  #: the earth frame of the CSV's reference quaternions
    rate_hz: float | None = None  #: a CSV without a time column
    # every format
    reference_tolerance_s: float | None = None  #: None: 1.5 × the reference's median interval


def reader(fmt: str):
    try:
        return importlib.import_module(f"{__name__}.{FORMATS[fmt]}")
    except KeyError:
        raise DatasetError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}") from None


def find(fmt: str, path) -> list[Path]:
    """The recordings at ``path``: itself, or the ones in the directory it is."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"not found: {path}")
    return reader(fmt).find(path)


def load_recordings(fmt: str, path, options: RecordingOptions | None = None,
                    names: list[str] | None = None,
                    skipped: dict[str, str] | None = None) -> list[Trial]:
    """Every recording at ``path`` as a trial, sorted by name (``names``: only these).

    A recording that cannot be read raises :class:`DatasetError` — or, with ``skipped``, is
    left out with its reason there, by name.
    """
    options = options or RecordingOptions()
    mod = reader(fmt)
    paths = find(fmt, path)
    if names is not None:
        wanted = set(names)
        paths = [p for p in paths if mod.trial_name(p) in wanted]
        missing = wanted - {mod.trial_name(p) for p in paths}
        if missing:
            raise DatasetError(f"{path}: no recording named {sorted(missing)}")
    trials = []
    for p in paths:
        try:
            trials.append(mod.load(p, options))
        except (DatasetError, OSError) as exc:
            if skipped is None:
                raise
            skipped[mod.trial_name(p)] = str(exc)
    return sorted(trials, key=lambda t: t.name)


# -- command line ---------------------------------------------------------------------------------


def add_arguments(parser) -> None:
    """The recording formats' options (``triax evaluate``, ``tune``, ``import``)."""
    from triax.services.ingest.formats.columns import add_arguments as add_column_arguments

    g = parser.add_argument_group("recordings (--format rosbag2|euroc|csv; docs/inputs.md)")
    g.add_argument("--imu-topic", metavar="TOPIC",
                   help="rosbag2: the sensor_msgs/Imu topic (default: the bag's only one)")
    g.add_argument("--mag-topic", metavar="TOPIC",
                   help="rosbag2: a sensor_msgs/MagneticField topic (tesla); none: 6D")
    g.add_argument("--reference-topic", metavar="TOPIC",
                   help="rosbag2: the reference: geometry_msgs/PoseStamped, TransformStamped, "
                   "QuaternionStamped, tf2_msgs/TFMessage or nav_msgs/Odometry")
    g.add_argument("--reference-frame", metavar="CHILD",
                   help="rosbag2: the child frame of a TFMessage/TransformStamped/Odometry "
                   "reference (needed when the topic carries several)")
    g.add_argument("--stamps", choices=("header", "receive"), default="header",
                   help="rosbag2: time from the messages' header stamps (default) or the bag's "
                   "receive times")
    g.add_argument("--reference-sensor", metavar="NAME",
                   help="euroc: the mav0/ folder of the reference (default: "
                   "state_groundtruth_estimate0, else vicon0, mocap0)")
    add_column_arguments(g, "a name per field, e.g. t_s,gx,gy,gz,ax,ay,az,mx,my,mz,qw,qx,qy,qz "
                         "(_ skips one, -name negates; default: from the header line)", "csv: ")
    g.add_argument("--reference-earth", default="NED", choices=("NED", "ENU"),
                   help="csv: the earth frame of the qw,qx,qy,qz columns (body = the IMU's "
                   "axes; default NED)")
    g.add_argument("--csv-rate", type=float, default=None, metavar="HZ",
                   help="csv: the sample rate when there is no time column")
    g.add_argument("--reference-tolerance", type=float, default=None, metavar="S",
                   help="an IMU sample is scored when reference samples lie within S seconds "
                   "on both sides (slerped between them); default 1.5 × the reference's "
                   "median interval")


def options_from_args(args) -> RecordingOptions:
    names = {f.name for f in fields(RecordingOptions)}
    given = {k: v for k, v in vars(args).items() if k in names}
    given["rate_hz"] = getattr(args, "csv_rate", None)
    given["reference_tolerance_s"] = getattr(args, "reference_tolerance", None)
    tol = given["reference_tolerance_s"]
    if tol is not None and not 0.0 <= tol <= 10.0:
        raise DatasetError("--reference-tolerance must be within [0, 10] s")
    return RecordingOptions(**given)
