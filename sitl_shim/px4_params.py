"""PX4 parameters and the MAVLink PARAM protocol (pure).

A ``ParamStore`` holds the PX4 parameters the shim's commander and dynamics read, with PX4's
defaults, types and ranges, and answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name, or by
index when ``param_index >= 0``) and PARAM_SET with PARAM_VALUE messages.

Encoding as PX4 does (it advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): REAL32 values
travel as the float itself; INT32 values travel as the four bytes of the int32 reinterpreted as
a float (``encode_param_value`` / ``decode_param_value``). Parameters are indexed in
alphabetical order, as PX4 lists them.

PARAM_SET as PX4 v1.16 answers it (measured, docs/px4-observations.md (g)): an unknown name or
a param_type that differs from the parameter's gets no reply at all; otherwise the value is
stored — even outside the documented range, as PX4 does (an INT32 sent as a C-cast float is
stored as the int32 of its bytes: a silent corruption) — and echoed in PARAM_VALUE, twice on
the onboard link. A non-finite value is refused (the echo carries the unchanged value). The
shim's own dynamics and commander read every value clamped to its documented range (``get``),
so an absurd value cannot break the simulation; ``raw`` is what was stored. Scenario files'
``px4_params`` are stricter: ``validate`` refuses out-of-range values at load time — of the
parameters the shim reads. The table also holds parameters only real PX4 reads (its EKF2's, its
attitude loop's: ``read`` False), so that one scenario file flies the shim, the lab and PX4;
for those, as PX4 does, a value outside the documented range is kept (EKF2_EVA_NOISE 0.02,
below its documented 0.05, in configs/conditions/px4-sih-mocap.yaml).
``tests/test_px4_param_table.py`` holds every entry to the PX4 build's own parameter metadata.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from formation.errors import ConfigError

MAV_PARAM_TYPE_INT32 = mavlink2.MAV_PARAM_TYPE_INT32  # 6
MAV_PARAM_TYPE_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32  # 9


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: name (≤ 16 chars), MAVLink type, PX4 default, inclusive range."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    unit: str
    description: str
    read: bool = True  # the shim's simulation reads it (False: stored for real PX4 only)

    @property
    def is_int(self) -> bool:
        return self.param_type == MAV_PARAM_TYPE_INT32


def _f(name: str, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_REAL32, default, lo, hi, unit, desc)


def _px4_only(spec: ParamSpec) -> ParamSpec:
    """``spec`` as a parameter only real PX4 reads (the shim stores and echoes it)."""
    return replace(spec, read=False, description=spec.description + " (shim: unused)")


def _i(name: str, default: int, lo: int, hi: int, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_INT32, float(default), float(lo), float(hi), unit, desc)


# PX4 v1.16 defaults and ranges (its parameter metadata; a bound PX4 leaves open is ±inf here).
PX4_PARAMS: tuple[ParamSpec, ...] = (
    # EKF2's settings: accepted so that one scenario file flies the shim and real PX4
    # (configs/conditions/px4-sih-ekf.yaml, px4-sih-mocap.yaml); the shim has no EKF and does
    # not read them
    _px4_only(_f("EKF2_ACC_NOISE", 0.35, 0.01, 1.0, "m/s^2", "EKF accelerometer noise")),
    _px4_only(_f("EKF2_GYR_NOISE", 0.015, 0.0001, 0.1, "rad/s", "EKF rate gyro noise")),
    _px4_only(_i("EKF2_BARO_CTRL", 1, 0, 1, "", "barometric height aiding")),
    _px4_only(_i("EKF2_EV_CTRL", 0, 0, 15, "", "external vision aiding (bitmask)")),
    _px4_only(_f("EKF2_EV_DELAY", 0.0, 0.0, 300.0, "ms", "vision delay relative to the IMU")),
    _px4_only(_i("EKF2_EV_NOISE_MD", 0, 0, 1, "", "vision noise: message (0) or parameters (1)")),
    _px4_only(_f("EKF2_EVA_NOISE", 0.1, 0.05, math.inf, "rad", "vision angle noise")),
    _px4_only(_f("EKF2_EVP_NOISE", 0.1, 0.01, math.inf, "m", "vision position noise")),
    _px4_only(_f("EKF2_EVV_NOISE", 0.1, 0.01, math.inf, "m/s", "vision velocity noise")),
    _px4_only(_i("EKF2_GPS_CTRL", 7, 0, 15, "", "GNSS aiding (bitmask)")),
    _px4_only(_i("EKF2_HGT_REF", 1, 0, 3, "", "height reference (3: vision)")),
    _px4_only(_i("EKF2_IMU_CTRL", 7, 0, 7, "", "IMU bias estimation (bitmask)")),
    _px4_only(_i("EKF2_MAG_TYPE", 0, 0, 6, "", "magnetometer fusion (5: none)")),
    _px4_only(_f("EKF2_TAU_POS", 0.25, 0.1, 1.0, "s", "output predictor position tau")),
    _px4_only(_f("EKF2_TAU_VEL", 0.25, -math.inf, 1.0, "s", "output predictor velocity tau")),
    _px4_only(_i("COM_ARM_MAG_STR", 2, 0, 2, "", "magnetic field strength preflight check")),
    _f("COM_DISARM_LAND", 2.0, -math.inf, math.inf, "s", "auto-disarm after landing (<=0 off)"),
    _f("COM_DISARM_PRFLT", 10.0, -math.inf, math.inf, "s", "auto-disarm, no takeoff after arming"),
    _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "offboard loss timeout"),
    _i(
        "COM_OBL_RC_ACT",
        0,
        0,
        7,
        "",
        "offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, "
        "6 Terminate, 7 Disarm",
    ),
    _i("MAV_SYS_ID", 1, 1, 250, "", "MAVLink system id"),
    # PX4's attitude loop: accepted so that configs/control/small5-px4-wide-mocap.yaml flies the
    # lab and the shim as it flies PX4; the shim's dynamics do not read them (px4_sih's
    # delay_xy_s stands for the response they set: docs/px4-observations.md (r))
    _px4_only(_f("IMU_DGYRO_CUTOFF", 30.0, 0.0, 1000.0, "Hz", "D-term (angular accel.) filter")),
    _px4_only(_f("IMU_GYRO_CUTOFF", 40.0, 0.0, 1000.0, "Hz", "gyro low-pass filter")),
    _px4_only(_f("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "pitch attitude P gain")),
    _px4_only(_f("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "roll attitude P gain")),
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, math.inf, "m", "takeoff altitude above home"),
    _f("MPC_ACC_DOWN_MAX", 3.0, 2.0, 15.0, "m/s^2", "max downward acceleration"),
    _f("MPC_ACC_HOR", 3.0, 2.0, 15.0, "m/s^2", "horizontal acceleration in auto modes"),
    _f("MPC_ACC_UP_MAX", 4.0, 2.0, 15.0, "m/s^2", "max upward acceleration"),
    _f("MPC_LAND_SPEED", 0.7, 0.6, math.inf, "m/s", "landing descent speed"),
    _f("MPC_THR_HOVER", 0.5, 0.1, 0.8, "", "hover thrust"),
    _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "max tilt in air"),
    _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "m/s", "takeoff climb rate"),
    _f("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "horizontal position P gain"),
    _f("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "horizontal velocity I gain"),
    _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "max horizontal velocity"),
    _f("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "1/s", "horizontal velocity P gain"),
    _f("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, "deg/s", "max yaw rate in auto modes"),
    _f("MPC_Z_P", 1.0, 0.1, 1.5, "1/s", "vertical position P gain"),
    _f("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "1/s^2", "vertical velocity I gain"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "max descent velocity"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "max ascent velocity"),
    _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "1/s", "vertical velocity P gain"),
    _f("RTL_RETURN_ALT", 60.0, 0.0, math.inf, "m", "return altitude (shim: unused, no climb)"),
)

_SPECS: dict[str, ParamSpec] = {p.name: p for p in sorted(PX4_PARAMS, key=lambda p: p.name)}
_NAMES: tuple[str, ...] = tuple(_SPECS)


def encode_param_value(value: float, param_type: int) -> float:
    """The float that carries ``value`` in PARAM_VALUE/PARAM_SET (PX4 bytewise encoding)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_param_value(wire: float, param_type: int) -> float:
    """Inverse of ``encode_param_value``."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", float(wire)))[0])
    return float(wire)


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


class ParamStore:
    """The parameter table of one vehicle. ``get`` returns floats (ints as whole floats)."""

    def __init__(self, overrides: Mapping[str, float] | None = None) -> None:
        self._values: dict[str, float] = {n: s.default for n, s in _SPECS.items()}
        for name, value in (overrides or {}).items():
            err = self.validate(name, value)
            if err is not None:
                raise ConfigError(f"params.{name}", err)
            self._values[name] = float(value)
        self._used = dict(self._values)  # validated: in range
        self.version = 0  # counts changes (for caches of derived values)

    @staticmethod
    def spec(name: str) -> ParamSpec | None:
        return _SPECS.get(name)

    @staticmethod
    def validate(name: str, value: Any) -> str | None:
        """None when ``value`` is acceptable for ``name``, else why not."""
        spec = _SPECS.get(name)
        if spec is None:
            return f"unknown parameter {name!r}"
        try:
            x = float(value)
        except (TypeError, ValueError):
            return f"expected a number, got {value!r}"
        if not math.isfinite(x):
            return f"expected a finite number, got {value!r}"
        if spec.is_int and x != int(x):
            return f"expected an integer, got {value!r}"
        if spec.read and not spec.min_value <= x <= spec.max_value:
            return f"{x:g} outside [{spec.min_value:g}, {spec.max_value:g}] {spec.unit}".rstrip()
        return None

    def get(self, name: str) -> float:
        """The value the shim uses: the stored one clamped to the documented range."""
        return self._used[name]

    def _changed(self, name: str) -> None:
        spec = _SPECS[name]
        self._used[name] = min(max(self._values[name], spec.min_value), spec.max_value)
        self.version += 1

    def raw(self, name: str) -> float:
        """The stored value, as PARAM_VALUE reports it."""
        return self._values[name]

    def set(self, name: str, value: float) -> str | None:
        """Set a value; returns None on success, else the reason it was refused (unchanged)."""
        err = self.validate(name, value)
        if err is None:
            self._values[name] = float(value)
            self._changed(name)
        return err

    def store(self, name: str, value: float) -> bool:
        """Store any finite value (PARAM_SET: PX4 does not enforce ranges); False if refused."""
        if name not in _SPECS or not math.isfinite(value):
            return False
        self._values[name] = float(value)
        self._changed(name)
        return True

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)

    # -- MAVLink -----------------------------------------------------------------------------

    def param_value_msg(self, name: str) -> mavlink2.MAVLink_param_value_message:
        spec = _SPECS[name]
        return mavlink2.MAVLink_param_value_message(
            name.encode("ascii"),
            encode_param_value(self._values[name], spec.param_type),
            spec.param_type,
            len(_NAMES),
            _NAMES.index(name),
        )

    def handle(self, msg: Any, stats: dict[str, int] | None = None) -> list[Any]:
        """Replies to one PARAM_* message (other messages: no reply). Never raises."""
        stats = stats if stats is not None else {}
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            return [self.param_value_msg(n) for n in _NAMES]
        if mtype == "PARAM_REQUEST_READ":
            idx = int(msg.param_index)
            if idx >= 0:
                if idx < len(_NAMES):
                    return [self.param_value_msg(_NAMES[idx])]
                stats["param_unknown"] = stats.get("param_unknown", 0) + 1
                return []
            name = _param_id(msg.param_id)
            if name in _SPECS:
                return [self.param_value_msg(name)]
            stats["param_unknown"] = stats.get("param_unknown", 0) + 1
            return []
        if mtype == "PARAM_SET":
            name = _param_id(msg.param_id)
            spec = _SPECS.get(name)
            if spec is None:
                stats["param_unknown"] = stats.get("param_unknown", 0) + 1
                return []
            if int(msg.param_type) != spec.param_type:
                stats["param_type_mismatch"] = stats.get("param_type_mismatch", 0) + 1
                return []  # PX4: ignored, no reply
            value = decode_param_value(float(msg.param_value), spec.param_type)
            if not self.store(name, value):
                stats["param_refused"] = stats.get("param_refused", 0) + 1
            elif self.validate(name, value) is not None:
                stats["param_out_of_range"] = stats.get("param_out_of_range", 0) + 1
            echo = self.param_value_msg(name)
            return [echo, echo]  # PX4 echoes a PARAM_SET twice on the onboard link
        return []
