"""``npts-roll make-bag``: synthetic road tests as rosbag2 bags.

Chain (every step documented in ``docs/roadgen.md`` and ``docs/model.md``): an ISO 8608 road of
the chosen class, two wheel tracks, driven at the chosen speed by a full-car ambulance model,
gives the floor motion at the stretcher's mounting point; a floor IMU measures it (specific force
with gravity, FLU, chosen rate, noise and bias, mounting rotation); optionally the roll model with
chosen parameters predicts the NPTS and the patient, and IMUs on the NPTS (at its centre of mass)
and at the patient, axes along the NPTS body, "measure" them with sensor noise. The model runs on
the exact floor motion at the generator's internal rate, not on the floor IMU, so the measured
channels are independent of the conditioning that the node and the fit apply.

The bag's metadata (``custom_data``) says that it is synthetic, with which command and seed it
was made and with which model parameters, so no one mistakes it for a road test.

``make-bag --from-csv FILE.csv OUT`` instead turns a CSV recording (:mod:`npts_roll.io.csvio`) into a
bag with one ``/floor/imu`` topic, for live replay through the node: stamps and log times are
the CSV's times, and the axes the CSV lacks are recorded in ``custom_data``
(``npts_roll.unmeasured_axes``) and, for a whole missing sensor, as covariance element 0 = -1.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from .. import __version__
from ..core.conditioning import ConditioningConfig
from ..core.errors import InputDataError, ParameterError
from ..core.integrate import IntegratorConfig, simulate
from ..core.measured import UNMEASURED_KEY
from ..core.model import RELATIVE
from ..core.params import RollParams
from ..io.bags import write_bag
from ..io.cdr import ImuBatch, encode_imu_batch
from ..io.csvio import CsvOptions
from ..sim.imu_sim import ImuNoise, add_noise, body_imus, floor_imu
from ..sim.road import RoadSpec
from ..sim.roadgen import road_floor_motion
from ..sim.vehicle import MountPoint, VehicleParams

FLOOR_TOPIC = "/floor/imu"
NPTS_TOPIC = "/npts/imu"
PATIENT_TOPIC = "/patient/imu"
#: Internal simulation rate: high enough that every IMU rate up to 2 kHz is a decimation of it.
SIM_OVERSAMPLE = 2


@dataclass(frozen=True)
class BagSpec:
    road_class: str = "C"
    speed_kmh: float = 70.0
    duration_s: float = 30.0
    imu_rate_hz: float = 1000.0
    seed: int = 1
    measured: bool = True
    storage: str = "mcap"
    compression: str = "none"
    accel_noise_m_s2: float = 0.02
    gyro_noise_rad_s: float = 0.002
    accel_bias_m_s2: float = 0.03
    gyro_bias_rad_s: float = 0.002
    y_mount_m: float = -0.2
    x_mount_m: float = -0.7
    mount_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if not 1.0 <= self.duration_s <= 3600.0:
            raise ParameterError(f"duration must be within 1..3600 s, got {self.duration_s}")
        if not 100.0 <= self.imu_rate_hz <= 2000.0:
            raise ParameterError(f"IMU rate must be within 100..2000 Hz, got {self.imu_rate_hz}")
        if not 5.0 <= self.speed_kmh <= 200.0:
            raise ParameterError(f"speed must be within 5..200 km/h, got {self.speed_kmh}")
        if self.storage not in ("mcap", "sqlite3"):
            raise ParameterError(f"storage must be mcap or sqlite3, got {self.storage!r}")
        for name in ("accel_noise_m_s2", "gyro_noise_rad_s"):
            if getattr(self, name) < 0:
                raise ParameterError(f"{name} must be >= 0")


def _imu_batch(stamp_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray, frame: str,
               acc_sigma: float, gyro_sigma: float) -> ImuBatch:
    n = stamp_ns.size
    quat = np.zeros((n, 4))
    quat[:, 3] = 1.0
    ocov = np.zeros((n, 9))
    ocov[:, 0] = -1.0  # orientation not provided (sensor_msgs/Imu convention)
    acov = np.zeros((n, 9))
    gcov = np.zeros((n, 9))
    acov[:, [0, 4, 8]] = acc_sigma**2
    gcov[:, [0, 4, 8]] = gyro_sigma**2
    return ImuBatch(stamp_ns=stamp_ns, orientation=quat, orientation_cov=ocov, angular_velocity=gyro,
                    angular_velocity_cov=gcov, linear_acceleration=acc, linear_acceleration_cov=acov, frame_id=frame)


def make_bag(out: Path, spec: BagSpec, params: RollParams, *, command: str) -> dict[str, object]:
    """Write the bag; returns a summary of what was written."""
    rng = np.random.default_rng(spec.seed)
    fs_sim = spec.imu_rate_hz * SIM_OVERSAMPLE
    road = RoadSpec(road_class=spec.road_class, speed_m_s=spec.speed_kmh / 3.6, duration_s=spec.duration_s, fs_hz=fs_sim)
    floor = road_floor_motion(road, VehicleParams(), MountPoint(x_mount_m=spec.x_mount_m, y_mount_m=spec.y_mount_m), rng)
    t = np.asarray(floor.t_s)
    zdd, ydd, theta, thetad = (np.asarray(a) for a in (floor.zdd_m_s2, floor.ydd_m_s2, floor.theta_rad, floor.thetad_rad_s))
    floor_cfg = ConditioningConfig(mount_yaw_rad=spec.mount_yaw_rad)
    noise = ImuNoise(spec.accel_noise_m_s2, spec.gyro_noise_rad_s, (spec.accel_bias_m_s2,) * 3, (spec.gyro_bias_rad_s,) * 3)
    pick = slice(0, None, SIM_OVERSAMPLE)
    t0_ns = 1_700_000_000_000_000_000  # a fixed epoch: bags from the same seed are identical
    stamps = t0_ns + np.round(t[pick] * 1e9).astype(np.int64)
    # IMU anti-alias: a sensor's digital low-pass at 0.4 of its rate, applied before sampling.
    sos = signal.butter(4, 0.4 * spec.imu_rate_hz, fs=fs_sim, output="sos")

    def sample(x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(signal.sosfilt(sos, x, axis=0)[pick])

    acc, gyro = floor_imu(zdd, ydd, theta, thetad, floor_cfg)
    acc, gyro = sample(acc), sample(gyro)
    acc_n, gyro_n = add_noise(acc, gyro, noise, rng)
    topics: dict[str, ImuBatch] = {FLOOR_TOPIC: _imu_batch(stamps, acc_n, gyro_n, "floor_imu",
                                                           spec.accel_noise_m_s2, spec.gyro_noise_rad_s)}
    if spec.measured:
        # The relative form reads zdd and ignores z, zd: no floor displacement is integrated.
        run = simulate(params, t, floor.model_inputs(), IntegratorConfig(dt_s=1.0 / fs_sim), form=RELATIVE)
        bodies = body_imus(zdd, ydd, run.states, run.outputs)
        for name, topic in (("npts", NPTS_TOPIC), ("patient", PATIENT_TOPIC)):
            b_acc, b_gyro = (sample(a) for a in bodies[name])
            b_acc, b_gyro = add_noise(b_acc, b_gyro, noise, rng)
            topics[topic] = _imu_batch(stamps, b_acc, b_gyro, f"{name}_imu", spec.accel_noise_m_s2, spec.gyro_noise_rad_s)
    custom = {
        "npts_roll.synthetic": "true",
        "npts_roll.generator": f"npts_roll {__version__} make-bag",
        "npts_roll.command": command,
        "npts_roll.seed": str(spec.seed),
        "npts_roll.road": f"ISO 8608 class {spec.road_class} at {spec.speed_kmh:g} km/h",
        "npts_roll.model_params": json.dumps(params.to_dict()),
    }
    out = Path(out)
    with write_bag(out, storage=spec.storage, compression=spec.compression,  # type: ignore[arg-type]
                   custom_data=custom) as sink:
        for topic in topics:
            sink.add_topic(topic, "sensor_msgs/msg/Imu")
        # Interleave by time as a recorder would: rosbag2 readers return log-time order anyway.
        for topic, batch in topics.items():
            sink.write_raw_batch(topic, batch.stamp_ns, encode_imu_batch(batch))
    return {"path": str(out), "messages": int(sum(len(b) for b in topics.values())), "topics": list(topics),
            "duration_s": spec.duration_s, "imu_rate_hz": spec.imu_rate_hz,
            "floor_vertical_rms_m_s2": float(np.std(zdd))}


def bag_from_csv(
    csv_path: Path, out: Path, *, options: CsvOptions, storage: str = "mcap", command: str = ""
) -> dict[str, object]:
    """Write the CSV recording at ``csv_path`` as a one-topic Imu bag at ``out``; returns a summary."""
    rec = options.read(csv_path)
    imu = rec.imu
    if len(imu) > 1 and np.any(np.diff(imu.stamp_ns) < 0):
        bad = int(np.flatnonzero(np.diff(imu.stamp_ns) < 0)[0]) + 1
        raise InputDataError(f"{csv_path}: data row {bad + 1} goes back in time; a bag's log times must not")
    missing = rec.axes.missing_names()
    custom = {
        "npts_roll.source_csv": str(csv_path),
        "npts_roll.generator": f"npts_roll {__version__} make-bag --from-csv",
        "npts_roll.csv_columns": json.dumps(rec.columns),
        UNMEASURED_KEY: json.dumps({FLOOR_TOPIC: ",".join(missing)}),
    }
    if command:
        custom["npts_roll.command"] = command
    with write_bag(out, storage=storage, custom_data=custom) as sink:  # type: ignore[arg-type]
        sink.add_topic(FLOOR_TOPIC, "sensor_msgs/msg/Imu")
        sink.write_raw_batch(FLOOR_TOPIC, imu.stamp_ns, encode_imu_batch(imu))
    duration_s = float(imu.stamp_ns[-1] - imu.stamp_ns[0]) * 1e-9 if len(imu) else 0.0
    return {"path": str(out), "messages": len(imu), "topics": [FLOOR_TOPIC], "duration_s": duration_s,
            "source_csv": str(csv_path), "columns": rec.columns, "ignored_columns": list(rec.ignored),
            "not_measured": missing}
