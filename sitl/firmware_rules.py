"""What ArduPilot 4.7 does with a GPS_INPUT stream, as measured on its SITL binaries
(``../shared/tools/ardupilot-sitl``), for the fake autopilots: :class:`MavlinkGps` (the GPS instances
of type 14 and what GPS_RAW_INT reports) and :class:`EkfSources` (when EKF3 uses the feed), shared by
the fake ArduRover (:mod:`sitl.fake_rover`) and the fake ArduCopter (:mod:`sitl.fake_autopilot`).

Measured with :func:`sitl.ardupilot.run_gps_input_probe` (the vehicle standing still, JSON physics in
lock-step, a hand-made stream at 10 Hz, home alt 584 m; :data:`sitl.ardupilot.RULES_PROBE` and
``COLD_BOOT_PROBE``; recordings ``tests/data/ardupilot47_gps_input_*.tlog.gz``; ArduRover and ArduCopter
gave the same times to 0.1 s). Times are since the firmware's boot:

- A GPS_INPUT whose ``gps_id`` is not the instance of a GPS of type 14 is dropped (12 s at gps_id 1
  with GPS2_TYPE 0: no "GPS 1: detected MAV", GPS_RAW_INT stays NO_FIX); so is one before the GPS
  driver starts ("GPS 1: specified as MAV", 2.8-2.9 s after boot).
- GPS_RAW_INT of a type-14 instance reports the last GPS_INPUT (fix_type, lat, lon, alt in mm, eph =
  hdop x 100, epv = vdop x 100, ground speed, satellites, h_acc / v_acc / vel_acc in mm); NO_FIX
  (fix_type 1, lat = lon = alt = 0, eph = epv = 65535, 0 satellites) before the first and from 4.0-4.2 s
  after the last.
- The first use ("EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS", EKF_STATUS_REPORT 167 -> 831) needs
  the EKF's alignment checks to pass for 10 s (10.04-10.06 s measured from the first good message;
  also at 4 Hz) and the gyro biases learned: 43.0 s after boot standing (a good stream from boot:
  origin set at 15.0 s, used at 43.0 s). Failing for 14 s each, never used: fix_type 2;
  horiz_accuracy 20 m; hdop 3.0; 4 satellites.
- Once used: any 3-D fix keeps it (horiz_accuracy 20 m for 10 s: kept, it is fused with that
  accuracy); 7.0-7.1 s (ArduCopter) or 7.17 s (ArduRover) without a 3-D fix (2-D fixes or
  nothing) ends it (831 -> 37, "AHRS: DCM active"; ArduCopter also "EKF variance"); a 2-D fix for
  5 s does not; the next 3-D fix is used again at once (within 0.1 s, no new 10 s).
- The boot itself: in lock-step its whole sequence ("Calibrating barometer" at 1.2 s, "GPS 1: specified
  as MAV", the EKF's start, alignment and gyro biases) came 1.0 s earlier in 7 of 23 live ArduRover
  probes (2026-12-21; the clock's 0 is SITL's first physics frame), once in CI; the times here are from
  the boot, which a comparison takes from "GPS 1: specified as MAV".
- EKF_STATUS_REPORT flags: 1024 (uninitialised) until 5.9-6.0 s after boot (the EKF itself starts
  at 4.8-4.9 s, "EKF3 IMU0 initialised", and its alignment checks count from then), 0, 167
  (constant-position mode) from the tilt alignment (6.4-7.1 s), 831 while it uses the GPS, 37 once
  it lost it.
- Which source: ``EK3_SRC1_POSXY``. With 6 (external navigation, ``EK3_SRC1_VELXY 0``) a good GPS_INPUT
  stream from boot still set the origin at 15.0 s but was never used (flags 167 for 60 s); with 3 (GPS,
  ``params/gps-input.parm``) as above.
- VISION_POSITION_ESTIMATE (``VISO_TYPE 1``, origin sent first; SITL README and
  ``../shared/docs/MAVLINK.md``, not probed here): used ~0.2 s after the first estimate, its
  covariance ignored, "stopped aiding" ~8 s after the last one.
"""

from __future__ import annotations

import logging
import math

from sitl.telemetry import mavlink

log = logging.getLogger(__name__)

GPS_TYPE_MAV = 14
"""GPSn_TYPE of the MAVLink GPS, the one GPS_INPUT feeds."""
EK3_SRC_GPS = 3
EK3_SRC_EXTNAV = 6
FLAGS_UNINITIALISED = 1024
FLAGS_ALIGNED = 167
FLAGS_USING = 831
FLAGS_LOST = 37
EKF_START_AFTER_BOOT_S = 4.9
EKF_REPORTS_AFTER_BOOT_S = 5.9
"""EKF_STATUS_REPORT says 1024 (uninitialised) until then, 0 after."""
EKF_ALIGNED_AFTER_BOOT_S = 6.8
GYRO_BIAS_LEARNED_AFTER_BOOT_S = 43.0
"""Standing still; driving off early takes longer (the real ArduRover runs of ``scenefix-sitl
ardupilot`` from a cold boot: used 44-54 s after boot)."""


class MavlinkGps:
    """ArduPilot's GPS instances for GPS_INPUT: ``types`` are GPS1_TYPE, GPS2_TYPE (14 = the MAVLink
    GPS). :meth:`take` routes a GPS_INPUT by its ``gps_id`` (dropped unless that instance is of type
    14); :meth:`gps_raw_int` is what the autopilot reports for an instance: the last one it took, or
    NO_FIX before the first and :data:`TIMEOUT_S` after the last."""

    TIMEOUT_S = 4.0
    DRIVER_START_AFTER_BOOT_S = 2.9
    """"GPS 1: specified as MAV": what arrives before is dropped."""

    def __init__(self, types=(GPS_TYPE_MAV, 0), booted_at_s: float = -math.inf) -> None:
        self.types = tuple(int(t) for t in types)
        self.booted_at_s = booted_at_s
        self.last: dict[int, tuple[float, dict]] = {}
        self.dropped = 0
        self.detected: list[int] = []
        """Instances newly detected ("GPS n: detected MAV": a first message, or the first after a
        timeout), for the caller to announce and clear."""

    def takes(self, gps_id: int) -> bool:
        return 0 <= gps_id < len(self.types) and self.types[gps_id] == GPS_TYPE_MAV

    def take(self, t_s: float, fields: dict) -> bool:
        """True when the instance ``fields["gps_id"]`` takes the message."""
        i = int(fields["gps_id"])
        if not self.takes(i) or t_s - self.booted_at_s < self.DRIVER_START_AFTER_BOOT_S:
            self.dropped += 1
            return False
        if self.current(t_s, i) is None:
            self.detected.append(i)
        self.last[i] = (t_s, fields)
        return True

    def current(self, t_s: float, instance: int = 0) -> dict | None:
        """The GPS_INPUT fields the instance reports now, None when it has none (NO_FIX)."""
        last = self.last.get(instance)
        if last is None or t_s - last[0] > self.TIMEOUT_S:
            return None
        return last[1]

    def gps_raw_int(self, t_s: float, time_usec: int, instance: int = 0):
        """GPS_RAW_INT (instance 0) as ArduPilot reports a MAVLink GPS: the last GPS_INPUT echoed."""
        g = self.current(t_s, instance)
        if g is None:
            return mavlink.MAVLink_gps_raw_int_message(time_usec, 1, 0, 0, 0, 65535, 65535, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        ign = int(g["ignore_flags"])
        gs = math.hypot(g["vn"], g["ve"]) if not ign & 8 else 0.0
        cog = int(round(math.degrees(math.atan2(g["ve"], g["vn"])) * 100)) % 36000 if gs > 0.2 else 0
        eph = 65535 if ign & 2 else min(int(round(g["hdop"] * 100)), 65535)
        epv = 65535 if ign & 4 else min(int(round(g["vdop"] * 100)), 65535)
        return mavlink.MAVLink_gps_raw_int_message(
            time_usec, int(g["fix_type"]), int(g["lat"]), int(g["lon"]), 0 if ign & 1 else int(round(g["alt"] * 1000)),
            eph, epv, min(int(round(gs * 100)), 65535), cog, int(g["satellites_visible"]), 0,
            0 if ign & 64 else int(round(g["horiz_accuracy"] * 1000)),
            0 if ign & 128 else int(round(g["vert_accuracy"] * 1000)),
            0 if ign & 32 else int(round(g["speed_accuracy"] * 1000)), 0, int(g["yaw"]))


class EkfSources:
    """Which external position EKF3 uses, by the rules measured above: :meth:`on_gps_input` for
    every GPS_INPUT a type-14 instance took, :meth:`on_vision` for VISION_POSITION_ESTIMATE,
    :meth:`step` as time goes on; :meth:`flags` is EKF_STATUS_REPORT's.

    ``booted_at_s``: the firmware's boot on the caller's clock (-inf: long booted, the EKF aligned
    and its gyro biases learned, as a vehicle powered up before it moves);
    ``gps_accept_delay_s``: how long the alignment checks must pass (10 s); ``gyro_bias_learned_s``:
    after boot, before which the feed is not used whatever it is (43 s standing); ``ek3_src1_posxy``:
    3 = GPS (GPS_INPUT can be used, vision not), 6 = external navigation (vision can, GPS_INPUT not),
    None = either (a fake that leaves the wiring open)."""

    GPS_MAX_HACC_M = 5.0
    GPS_MAX_HDOP = 2.5
    GPS_MIN_SATS = 6
    GPS_GAP_S = 1.0
    """A pause this long restarts the alignment count (the checks want a continuous stream)."""
    GPS_LOST_S = 7.0
    """Without a 3-D fix this long, the use ends: ArduCopter 6.97-7.06 s (its 10 Hz reports: lost at
    7.06 s after the last 3-D fix); ArduRover later, :class:`RoverEkfSources`."""
    ORIGIN_AFTER_S = 0.0
    """The origin is set this long after the checks passed for ``gps_accept_delay_s`` (ArduCopter:
    0.02 s measured, taken as 0)."""
    FIRST_USE_AFTER_ORIGIN_S = 0.0
    """The first use this long after the origin (ArduCopter: 0.01 s measured, taken as 0); a use after
    a loss is at once."""
    VISION_ACCEPT_S = 0.2
    VISION_STOP_S = 8.0
    FLAGS_USING = FLAGS_USING
    FLAGS_NOT_USING = FLAGS_ALIGNED

    def __init__(self, gps_accept_delay_s: float = 10.0, booted_at_s: float = -math.inf,
                 gyro_bias_learned_s: float = GYRO_BIAS_LEARNED_AFTER_BOOT_S,
                 ek3_src1_posxy: int | None = None) -> None:
        if ek3_src1_posxy not in (None, EK3_SRC_GPS, EK3_SRC_EXTNAV):
            raise ValueError(f"ek3_src1_posxy must be 3 (GPS), 6 (ExtNav) or None, got {ek3_src1_posxy!r}")
        self.ek3_src1_posxy = ek3_src1_posxy
        self.gps_accept_delay_s = gps_accept_delay_s
        self.booted_at_s = booted_at_s
        self.gyro_bias_learned_s = gyro_bias_learned_s
        self.gps_steady_since_s: float | None = None
        self.gps_last_s: float | None = None
        self.gps_last_3d_s: float | None = None
        self.origin_set_at_s: float | None = None
        self.gps_accepted_at_s: float | None = None  # first time the EKF took GPS_INPUT
        self.gps_lost_at_s: float | None = None  # the last time it stopped using it
        self.gps_using = False
        self.gps_ignored_2d = 0
        self.vision_first_s: float | None = None
        self.vision_last_s: float | None = None
        self.vision_fused_weights: list[float] = []  # 1.0 each: the covariance is ignored
        self.events: list[tuple[float, str]] = []
        """(t_s, STATUSTEXT) as the firmware says them."""

    def _since_boot(self, t_s: float) -> float:
        return t_s - self.booted_at_s

    def _checks_pass(self, fields: dict) -> bool:
        ign = int(fields.get("ignore_flags", 0))
        if int(fields["fix_type"]) < 3:
            return False
        if not ign & 64 and float(fields.get("horiz_accuracy", 0.0)) > self.GPS_MAX_HACC_M:
            return False
        if not ign & 2 and float(fields.get("hdop", 0.0)) > self.GPS_MAX_HDOP:
            return False
        return int(fields.get("satellites_visible", 0)) >= self.GPS_MIN_SATS

    def on_gps_input(self, t_s: float, fields: dict) -> None:
        three_d = int(fields["fix_type"]) >= 3
        if not three_d:
            self.gps_ignored_2d += 1
        gap = self.gps_last_s is not None and t_s - self.gps_last_s > self.GPS_GAP_S
        self.gps_last_s = t_s
        if three_d:
            self.gps_last_3d_s = t_s
        if self.origin_set_at_s is None:  # aligning: every message must pass, without a pause
            if not self._checks_pass(fields) or self._since_boot(t_s) < EKF_START_AFTER_BOOT_S:
                self.gps_steady_since_s = None
            elif self.gps_steady_since_s is None or gap:
                self.gps_steady_since_s = t_s
        self.step(t_s)

    def on_vision(self, t_s: float, fields: dict) -> None:
        if self.vision_first_s is None:
            self.vision_first_s = t_s
        self.vision_last_s = t_s
        if t_s - self.vision_first_s >= self.VISION_ACCEPT_S:
            self.vision_fused_weights.append(1.0)  # whatever the covariance says

    def step(self, t_s: float) -> None:
        if self.origin_set_at_s is None and self.gps_steady_since_s is not None \
                and t_s - self.gps_steady_since_s >= self.gps_accept_delay_s + self.ORIGIN_AFTER_S - 1e-9:
            self.origin_set_at_s = t_s
            self.events.append((t_s, "EKF3 IMU0 origin set"))
        recent = self.gps_last_3d_s is not None and t_s - self.gps_last_3d_s <= self.GPS_LOST_S
        if self.gps_using and not recent:
            self.gps_using = False
            self.gps_lost_at_s = t_s
            self.events.append((t_s, "AHRS: DCM active"))
            log.info("fake EKF3: lost GPS (no 3-D fix for %.1f s) at t=%.2f s", self.GPS_LOST_S, t_s)
        elif not self.gps_using and recent and self._may_use(t_s) and t_s - self.gps_last_3d_s <= 0.5:
            self.gps_using = True
            if self.gps_accepted_at_s is None:
                self.gps_accepted_at_s = t_s
                self.events.append((t_s, "EKF3 IMU0 is using GPS"))
                log.info("fake EKF3: is using GPS (GPS_INPUT) at t=%.2f s", t_s)
            self.events.append((t_s, "AHRS: EKF3 active"))

    def _may_use(self, t_s: float) -> bool:
        """The origin set (and the first use's wait after it over), GPS the source, the biases learned."""
        if self.origin_set_at_s is None or self.ek3_src1_posxy == EK3_SRC_EXTNAV \
                or self._since_boot(t_s) < self.gyro_bias_learned_s:
            return False
        return self.gps_accepted_at_s is not None or \
            t_s - self.origin_set_at_s >= self.FIRST_USE_AFTER_ORIGIN_S - 1e-9

    def vision_using(self, t_s: float) -> bool:
        return self.ek3_src1_posxy != EK3_SRC_GPS and self.vision_first_s is not None \
            and t_s - self.vision_first_s >= self.VISION_ACCEPT_S and t_s - self.vision_last_s <= self.VISION_STOP_S

    def using_external(self, t_s: float) -> bool:
        return self.gps_using or self.vision_using(t_s)

    def flags(self, t_s: float, other_position: bool = False) -> int:
        """EKF_STATUS_REPORT.flags now; ``other_position``: the EKF has an absolute position from
        elsewhere (the vehicle's own receiver)."""
        since = self._since_boot(t_s)
        if since < EKF_REPORTS_AFTER_BOOT_S:
            return FLAGS_UNINITIALISED
        if since < EKF_ALIGNED_AFTER_BOOT_S:
            return 0
        if other_position or self.using_external(t_s):
            return FLAGS_USING
        return FLAGS_LOST if self.gps_lost_at_s is not None else FLAGS_ALIGNED


class RoverEkfSources(EkfSources):
    """:class:`EkfSources` as ArduRover, which acts about 0.1 s later than ArduCopter on the same
    stream (the rules recordings; 16 live ArduRover probes, 2026-12-21, boots at 0 and at -1.0 s):
    "origin set" 10.07 s after the first good message (ArduCopter 10.02 s), "is using GPS" 0.08 s
    after it (ArduCopter 0.01 s), and the use lost 7.17 s after the last 3-D fix (ArduCopter 7.0 s).
    Each real change is located to one 10 Hz report interval; every run's intervals hold these:
    first use in 108.11-108.16 s (98.0 s + 10.15 s), loss in 142.06-142.09 s (134.9 s + 7.17 s). With
    these, the fake's six changes of "uses our GPS" fell on the real one's report in 6 of 6 new probes
    (3 of them booted at -1.0 s); with ArduCopter's times it was 0.1-0.2 s early (at the test's 0.2 s
    tolerance: a CI failure)."""

    ORIGIN_AFTER_S = 0.07
    FIRST_USE_AFTER_ORIGIN_S = 0.08
    GPS_LOST_S = 7.17
