"""ASL folders: EuRoC MAV and TUM-VI (``<sequence>/mav0/<sensor>/data.csv`` + ``sensor.yaml``).

- IMU: ``mav0/imu0/data.csv``: ``#timestamp [ns]``, gyro ``w_RS_S`` x, y, z (rad/s),
  accelerometer ``a_RS_S`` x, y, z (m/s²). No magnetometer: every filter runs 6D.
- Reference (``--reference-sensor``, default the first present of
  ``state_groundtruth_estimate0``, ``vicon0``, ``mocap0``): ``timestamp, p_RS_R (3), q_RS_w,
  q_RS_x, q_RS_y, q_RS_z, …``: the rotation of the sensor frame S into the reference world R.
  ``leica0`` (a laser tracker) has positions only: no attitude reference.
- Extrinsics: each folder's ``sensor.yaml`` ``T_BS`` (4×4, sensor S → body B). The reference
  is taken to the IMU's axes: ``q_R_imu = q_RS ⊗ q_BS(ref)⁻¹ ⊗ q_BS(imu)`` — EuRoC's ``vicon0``
  markers are not the IMU (T_BS ≠ I); its ``state_groundtruth_estimate0`` and TUM-VI's
  ``mocap0`` already are (T_BS = I or no file). Translations are not used (attitude only).
- R is gravity-aligned with z up and an arbitrary heading: it is taken as ENU, so inclination
  (roll, pitch) is meaningful as it is, heading only after ``--align``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from triax.conventions import matrix_to_quat, quat_conj, quat_multiply
from triax.datasets import DatasetError, Trial

from .streams import build_trial

REFERENCE_SENSORS = ("state_groundtruth_estimate0", "vicon0", "mocap0")
POSITION_ONLY = ("leica0",)
_IMU_FIELDS = 7  # timestamp, gyro x y z, accelerometer x y z
_REF_FIELDS = 8  # timestamp, position x y z, quaternion w x y z


def _root(path: Path) -> Path:
    return path.parent if path.name == "mav0" else path


def trial_name(path: Path) -> str:
    return _root(path).name


def find(path: Path) -> list[Path]:
    if not path.is_dir():
        raise DatasetError(f"{path}: an ASL folder (EuRoC, TUM-VI) is a directory holding mav0/")
    root = _root(path)
    if (root / "mav0").is_dir():
        return [root]
    found = sorted(p for p in root.iterdir() if (p / "mav0").is_dir())
    if not found:
        raise DatasetError(f"{path}: no mav0/ folder here or in its subfolders (the ASL "
                           "layout of EuRoC MAV and TUM-VI)")
    return found


def read_csv(path: Path, fields: int, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Integer ns stamps and the other ``fields − 1`` leading numbers of each line; comment
    (``#``) and blank lines are skipped, others that do not parse are counted in ``notes``."""
    stamps, rows, bad, first_bad = [], [], 0, None
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split(",")
            try:
                if len(parts) < fields:
                    raise ValueError
                stamp = int(parts[0])
                vals = [float(p) for p in parts[1:fields]]
            except ValueError:
                bad += 1
                first_bad = first_bad or lineno
                continue
            stamps.append(stamp)
            rows.append(vals)
    if bad:
        notes.append(f"{path}: {bad} lines that do not parse skipped (the first: line "
                     f"{first_bad})")
    return np.array(stamps, dtype=np.int64), np.array(rows, dtype=float).reshape(-1, fields - 1)


def sensor_rotation(folder: Path, notes: list[str]) -> np.ndarray:
    """``q_BS``, the rotation of ``T_BS`` in ``folder/sensor.yaml`` (identity without one)."""
    import yaml

    path = folder / "sensor.yaml"
    if not path.is_file():
        return np.array([1.0, 0.0, 0.0, 0.0])
    text = path.read_text(encoding="utf-8", errors="replace")
    # EuRoC's files start with OpenCV's "%YAML:1.0", which is not a YAML directive
    text = "\n".join(ln for ln in text.splitlines() if not ln.startswith("%YAML"))
    try:
        data = yaml.safe_load(text) or {}
        t = data.get("T_BS") if isinstance(data, dict) else None
        if t is None:
            return np.array([1.0, 0.0, 0.0, 0.0])
        m = np.asarray(t["data"] if isinstance(t, dict) else t, dtype=float).reshape(4, 4)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: T_BS is not a 4×4 matrix ({exc})") from exc
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0:
        raise DatasetError(f"{path}: the rotation of T_BS is not a rotation matrix")
    u, _, vt = np.linalg.svd(r)  # orthonormalise the printed digits
    q = matrix_to_quat(u @ vt)
    if not np.allclose(q, [1.0, 0, 0, 0], atol=1e-9):
        angle = np.degrees(2 * np.arccos(min(1.0, abs(q[0]))))
        notes.append(f"{folder.name}/sensor.yaml: T_BS rotates by {angle:.2f}°: applied")
    return q


def _reference(mav0: Path, sensor: str | None, notes: list[str]):
    names = (sensor,) if sensor else REFERENCE_SENSORS
    for name in names:
        csv = mav0 / name / "data.csv"
        if csv.is_file():
            return name, csv
    if sensor:
        raise DatasetError(f"{mav0}: no {sensor}/data.csv (--reference-sensor); there is: "
                           f"{', '.join(sorted(p.name for p in mav0.iterdir() if p.is_dir()))}")
    have = [n for n in POSITION_ONLY if (mav0 / n / "data.csv").is_file()]
    notes.append("no attitude ground truth (" + " / ".join(REFERENCE_SENSORS) + ")"
                 + (f": {', '.join(have)} has positions only" if have else ""))
    return None, None


def load(path: Path, options) -> Trial:
    root = _root(path)
    mav0 = root / "mav0"
    imu_csv = mav0 / "imu0" / "data.csv"
    if not imu_csv.is_file():
        raise DatasetError(f"{root}: no mav0/imu0/data.csv")
    notes: list[str] = ["no magnetometer (EuRoC / TUM-VI have none): every filter runs 6D"]
    t_imu, imu = read_csv(imu_csv, _IMU_FIELDS, notes)
    if t_imu.shape[0] == 0:
        raise DatasetError(f"{imu_csv}: no IMU samples")
    q_imu = sensor_rotation(mav0 / "imu0", notes)
    name, ref_csv = _reference(mav0, options.reference_sensor, notes)
    t_ref = q_ref = None
    if ref_csv is not None:
        t_ref, ref = read_csv(ref_csv, _REF_FIELDS, notes)
        if t_ref.shape[0] == 0:
            raise DatasetError(f"{ref_csv}: no reference samples")
        q_rs = ref[:, 3:7]
        q_ref = quat_multiply(quat_multiply(q_rs, quat_conj(sensor_rotation(mav0 / name, notes))),
                              q_imu)
        notes.append(f"reference {name}: world R taken as ENU (z up); its heading is arbitrary: "
                     "heading errors mean something only with --align")
    return build_trial(root.name, t_imu_ns=t_imu, gyr=imu[:, 0:3], acc=imu[:, 3:6],
                       t_ref_ns=t_ref, q_ref_enu=q_ref,
                       tolerance_s=options.reference_tolerance_s, source=str(root), notes=notes)
