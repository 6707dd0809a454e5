"""What the companion knows about both vehicles: the latest decoded sample of each input, stamped
with its arrival time on the companion's clock (freshness is data), plus counters of what was
refused and why.

Messages are decoded once, at this boundary, by :mod:`shared.mavlink.mavlink_decode` (SI units, every
field checked); a :class:`~shared.mavlink.mavlink_decode.Rejected` message is counted by kind and logged
once per kind, never reaches the math. FOLLOW_TARGET is accepted only from the configured partner
sysid.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

from shared.mavlink.mavlink_decode import DECODERS, Rejected
from shared.process.log_once import log_once

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stamped:
    """A decoded sample and the companion-clock time it arrived (s)."""

    sample: object
    t_rx_s: float


class VehicleInputs:
    """Latest samples by message name for the UAV (from the autopilot) and the partner."""

    AUTOPILOT_KINDS = ("ATTITUDE", "GLOBAL_POSITION_INT", "GIMBAL_DEVICE_ATTITUDE_STATUS", "DISTANCE_SENSOR",
                       "SCALED_IMU", "HIGHRES_IMU", "SYSTEM_TIME")

    def __init__(self, autopilot_sysid: int, partner_sysid: int, own_fix_message: str = "GPS_RAW_INT",
                 echo=None) -> None:
        self.autopilot_sysid = autopilot_sysid
        self.own_fix_message = own_fix_message
        self.echo = echo
        """Optional :class:`companion.echo.EchoDetector`: an own-fix report at a position we sent as
        GPS_INPUT is our echo, not the UAV's receiver (refused, counted ``<message>.echo``)."""
        self.echo_t_rx_s: float | None = None
        self.partner_sysid = partner_sysid
        self.latest: dict[str, Stamped] = {}
        self.gps_fix_type: int | None = None
        self.gps_fix_t_rx_s: float | None = None
        self.ignored: Counter = Counter()
        self.rejected: Counter = Counter()
        self._logged: set[str] = set()
        self.imu_listeners: list = []
        self.duplicate_imu = 0
        self._autopilot_kinds = frozenset(self.AUTOPILOT_KINDS)

    def reads(self) -> frozenset[str]:
        """The messages :meth:`handle` reads (the link decodes only what its owner reads)."""
        return frozenset({*self.AUTOPILOT_KINDS, self.own_fix_message, "FOLLOW_TARGET"})

    def _scaled_imu_is_duplicate(self, now_s: float) -> bool:
        hi = self.latest.get("HIGHRES_IMU")
        return hi is not None and now_s - hi.t_rx_s < 1.0

    def skip_duplicate_scaled_imu(self, src_system: int, now_s: float) -> bool:
        """For the link (:meth:`shared.mavlink.link.MavLink.skip_when`), at a SCALED_IMU's arrival: True
        when :meth:`handle` would drop it as the same IMU as a flowing HIGHRES_IMU (counted in
        ``duplicate_imu`` here, as it would have been there), so it is not even decoded."""
        if src_system != self.autopilot_sysid or not self._scaled_imu_is_duplicate(now_s):
            return False
        self.duplicate_imu += 1
        return True

    def age_s(self, kind: str, now_s: float) -> float | None:
        s = self.latest.get(kind)
        return None if s is None else now_s - s.t_rx_s

    def get(self, kind: str):
        s = self.latest.get(kind)
        return None if s is None else s.sample

    def t_rx(self, kind: str) -> float | None:
        s = self.latest.get(kind)
        return None if s is None else s.t_rx_s

    def _refuse(self, counter: Counter, kind: str, text: str) -> None:
        counter[kind] += 1
        log_once(log, self._logged, kind, logging.WARNING, "input ignored (%s): %s (logged once per kind; counted)",
                 kind, text)

    def handle(self, msg, now_s: float) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "FOLLOW_TARGET":
            if src != self.partner_sysid:
                self._refuse(self.ignored, "FOLLOW_TARGET.unknown_sysid",
                             f"FOLLOW_TARGET from sysid {src}, only {self.partner_sysid} is configured")
                return
            self._decode(msg, kind, now_s)
            return
        if src != self.autopilot_sysid:
            return
        if kind == self.own_fix_message:  # the UAV's own receiver: only its fix type is used
            if self._is_our_echo(msg, now_s):
                self.echo_t_rx_s = now_s
                self._refuse(self.rejected, f"{kind}.echo",
                             f"{kind} reports the position of a GPS_INPUT we sent: our own feed echoed by the "
                             f"autopilot, not an independent GPS (wire the receiver as GPS2, own_fix_message "
                             f"'GPS2_RAW')")
                return
            self.gps_fix_type = int(msg.fix_type)
            self.gps_fix_t_rx_s = now_s
            return
        if kind in self._autopilot_kinds:
            self._decode(msg, kind, now_s)

    def _stored(self, kind: str, stamped: Stamped) -> None:
        """A new sample of ``kind`` is the latest (for subclasses that keep more)."""

    def _is_our_echo(self, msg, now_s: float) -> bool:
        if self.echo is None or int(getattr(msg, "fix_type", 0)) < 2:
            return False
        lat, lon = getattr(msg, "lat", None), getattr(msg, "lon", None)
        if lat is None or lon is None or (lat == 0 and lon == 0) or abs(lat) > 900_000_000 \
                or abs(lon) > 1_800_000_000:
            return False
        return self.echo.is_echo(int(lat), int(lon), now_s)

    def _decode(self, msg, kind: str, now_s: float) -> None:
        if kind == "SCALED_IMU" and self._scaled_imu_is_duplicate(now_s):
            # the same IMU as HIGHRES_IMU: not even decoded while that one flows
            self.duplicate_imu += 1  # not a refusal: the same IMU twice
            return
        try:
            sample = DECODERS[kind](msg)
        except Rejected as exc:
            self._refuse(self.rejected, exc.kind, exc.reason)
            return
        stamped = self.latest[kind] = Stamped(sample, now_s)
        self._stored(kind, stamped)
        if kind == "HIGHRES_IMU" or kind == "SCALED_IMU":
            # ArduPilot streams both from the same IMU: integrate one of them (HIGHRES_IMU, m/s^2,
            # when it is flowing; SCALED_IMU, mG, only when HIGHRES_IMU has been silent for 1 s).
            hi = self.latest.get("HIGHRES_IMU")
            if kind == "SCALED_IMU" and hi is not None and now_s - hi.t_rx_s < 1.0:
                self.duplicate_imu += 1  # not a refusal: the same IMU twice
                return
            for fn in self.imu_listeners:
                fn(kind, sample, now_s)
