"""ArduPilot DataFlash ``.bin`` logs as MAVLink: the ATT / GPS / POS / IMU records a companion
needs, converted to the messages the autopilot would have streamed (ATTITUDE,
GLOBAL_POSITION_INT, GPS_RAW_INT, HIGHRES_IMU, SYSTEM_TIME, and a 1 Hz HEARTBEAT), each stamped
with the autopilot's boot time, so a replay can feed recorded flights to the real processes.

Handles both the old format (ArduCopter 3.x: ``TimeMS`` in ms since boot, GPS boot time in ``T``)
and the current one (``TimeUS``), and logs that end in the middle of a record (pymavlink's reader
stops at the last complete one).
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import DFReader  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from shared.geometry import units  # noqa: E402

log = logging.getLogger(__name__)

GPS_EPOCH_UNIX_S = 315_964_800
GPS_LEAP_SECONDS = 18
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3


def _boot_us(msg) -> int | None:
    d = msg.to_dict()
    if "TimeUS" in d:
        return int(d["TimeUS"])
    if msg.get_type() == "GPS" and "T" in d:  # ArduCopter 3.x GPS: TimeMS is the GPS week time
        return int(d["T"]) * 1000
    if "TimeMS" in d:
        return int(d["TimeMS"]) * 1000
    return None


class DataflashToMavlink:
    """Iterate ``(t_boot_us, message)`` over a ``.bin`` log. ``sysid``/``compid`` are the ids the
    converted messages appear to come from."""

    def __init__(self, path: str | Path, sysid: int = 1, compid: int = 1) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"DataFlash log not found: {self.path}")
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.counts: dict[str, int] = {}

    def _emit(self, t_us: int, msg):
        self.counts[msg.get_type()] = self.counts.get(msg.get_type(), 0) + 1
        # pack once so the message carries real MAVLink 2 bytes (get_msgbuf) and our ids; the
        # sequence number advances as an autopilot's does (pack() itself leaves it alone)
        msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return t_us, msg

    def __iter__(self) -> Iterator[tuple[int, object]]:
        try:
            reader = DFReader.DFReader_binary(str(self.path), zero_time_base=False)
        except Exception as exc:  # pymavlink raises bare exceptions on unreadable headers
            raise ValueError(f"{self.path}: not a readable DataFlash log: {exc}") from exc
        last_gyro = (0.0, 0.0, 0.0)
        last_att = None
        last_vel_ned = (0.0, 0.0, 0.0)  # the EKF's velocity (XKF1/NKF1 core 0), for POS-based positions
        last_hb_us = None
        home_alt_m = None
        # newer logs carry the EKF's position (POS): use it rather than the raw GPS
        has_pos = "POS" in reader.name_to_id and reader.counts[reader.name_to_id["POS"]] > 0
        while True:
            try:
                rec = reader.recv_msg()
            except (struct.error, ValueError, IndexError, KeyError) as exc:
                log.warning("%s: stopped at a damaged record: %s", self.path.name, exc)
                break
            if rec is None:
                break
            kind = rec.get_type()
            t_us = _boot_us(rec)
            if t_us is None:
                continue
            if last_hb_us is None or t_us - last_hb_us >= 1_000_000:
                last_hb_us = t_us
                yield self._emit(t_us, self.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                                 0, 0, 4))
            if kind == "IMU" and getattr(rec, "I", 0) == 0:
                last_gyro = (rec.GyrX, rec.GyrY, rec.GyrZ)
                yield self._emit(t_us, self.mav.highres_imu_encode(
                    t_us, rec.AccX, rec.AccY, rec.AccZ, rec.GyrX, rec.GyrY, rec.GyrZ, 0, 0, 0, 0, 0, 0, 0, 0b111111))
            elif kind == "ATT":
                last_att = rec
                yield self._emit(t_us, self.mav.attitude_encode(
                    t_us // 1000, math.radians(rec.Roll), math.radians(rec.Pitch),
                    units.wrap_pi(math.radians(rec.Yaw)), *last_gyro))
            elif kind == "GPS" and getattr(rec, "I", 0) == 0:
                week = getattr(rec, "GWk", getattr(rec, "Week", 0))
                week_ms = getattr(rec, "GMS", getattr(rec, "TimeMS", 0))
                fix = int(rec.Status)
                lat_e7, lon_e7 = units.degE7_from_deg(rec.Lat), units.degE7_from_deg(rec.Lng)
                yield self._emit(t_us, self.mav.gps_raw_int_encode(
                    t_us, fix, lat_e7, lon_e7, units.mm_from_m(rec.Alt), int(round(rec.HDop * 100)), 65535,
                    units.cmps_from_mps(rec.Spd), int(round(rec.GCrs * 100)) % 36000, rec.NSats))
                if week > 0:
                    unix_s = GPS_EPOCH_UNIX_S + week * 604800 + week_ms / 1000.0 - GPS_LEAP_SECONDS
                    yield self._emit(t_us, self.mav.system_time_encode(int(unix_s * 1e6), t_us // 1000))
                if fix >= 3 and not has_pos:
                    if home_alt_m is None:
                        home_alt_m = rec.Alt
                    yield self._emit(t_us, self._gpi_from_gps(t_us, rec, lat_e7, lon_e7, home_alt_m, last_att))
            elif kind in ("XKF1", "NKF1") and getattr(rec, "C", 0) == 0:
                last_vel_ned = (rec.VN, rec.VE, rec.VD)
            elif kind == "POS":
                rel = getattr(rec, "RelHomeAlt", 0.0)
                hdg = 65535 if last_att is None else int(round(last_att.Yaw * 100)) % 36000
                yield self._emit(t_us, self.mav.global_position_int_encode(
                    t_us // 1000, units.degE7_from_deg(rec.Lat), units.degE7_from_deg(rec.Lng),
                    units.mm_from_m(rec.Alt), units.mm_from_m(rel), *(units.cmps_from_mps(v) for v in last_vel_ned),
                    hdg))

    def _gpi_from_gps(self, t_us, rec, lat_e7, lon_e7, home_alt_m, last_att):
        crs = math.radians(rec.GCrs)
        vn, ve = rec.Spd * math.cos(crs), rec.Spd * math.sin(crs)
        hdg = 65535 if last_att is None else int(round(last_att.Yaw * 100)) % 36000
        return self.mav.global_position_int_encode(
            t_us // 1000, lat_e7, lon_e7, units.mm_from_m(rec.Alt), units.mm_from_m(rec.Alt - home_alt_m),
            units.cmps_from_mps(vn), units.cmps_from_mps(ve), units.cmps_from_mps(rec.VZ), hdg)
