"""A fake ArduPilot autopilot + Gimbal Protocol v2 gimbal manager behind a real UDP socket.

:class:`FakeAutopilot` flies the UAV of a precomputed :class:`~sitl.trajectory.Truth` (position
and attitude follow the scenario), while its gimbal is a live :class:`~sitl.gimbal.GimbalModel`
moved only by the MAVLink commands it receives: the UAV frame rendered by
:meth:`FakeAutopilot.render_uav_frame` shows what those commands made the camera look at (closed
loop).

What it speaks (MAVLink2, sysid 1 / compid 1 like an ArduCopter; facts from
``../shared/docs/MAVLINK.md``, measured on ArduPilot 4.7 SITL):

- streams HEARTBEAT, SYSTEM_TIME, ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT
  and GPS2_RAW (see "GPS wiring" below), SCALED_IMU, HIGHRES_IMU, DISTANCE_SENSOR,
  GIMBAL_DEVICE_ATTITUDE_STATUS (flags 44 / 60, quaternion with vehicle-frame yaw, angular
  velocities NaN, ``gimbal_device_id`` 1, sent by the autopilot component like ArduPilot's servo
  mount) and GIMBAL_MANAGER_STATUS; with ``gimbal_device_compid=154`` the gimbal device instead
  has its own component (MAV_COMP_ID_GIMBAL) with a HEARTBEAT and sends message 285 itself;
- answers COMMAND_LONG / COMMAND_INT with COMMAND_ACK: MAV_CMD_REQUEST_MESSAGE (GIMBAL_MANAGER_INFORMATION,
  AUTOPILOT_VERSION, HOME_POSITION and any streamed message), MAV_CMD_SET_MESSAGE_INTERVAL,
  MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (degrees, deg/s),
  MAV_CMD_DO_MOUNT_CONTROL (mode 2, degrees; out-of-range angles such as centidegrees -> FAILED
  plus STATUSTEXT "Mount: invalid angle targets"); anything else -> UNSUPPORTED;
- obeys GIMBAL_MANAGER_SET_ATTITUDE (quaternion, or NaN quaternion + rates, rad/s) and
  GIMBAL_MANAGER_SET_PITCHYAW (rad, rad/s); control (CONFIGURE) is recorded, never enforced, as
  ArduPilot;
- records every GPS_INPUT, VISION_POSITION_ESTIMATE and ODOMETRY (``received``), answers TIMESYNC;
- SYSTEM_TIME as ArduPilot sends it (``GCS_MAVLINK::send_system_time``: its RTC, 0 while unset): the
  RTC (AP_RTC, RTC_TYPES default = GPS only) is set by the first GPS with a 3-D fix and a time,
  the simulated receiver (the scenario's UTC) or a GPS_INPUT of fix_type >= 3 with time_week > 0
  (the time it says: a wrong week stays), and then kept (armed, ArduPilot never sets it again);
- answers PARAM_REQUEST_READ(MNT1_TYPE): 1 for a ``servo_joints`` gimbal (the servo mount), else a
  stabilised mount type (what ``gimbal.model = "auto"`` reads);
- decides, by the rules measured on ArduRover and ArduCopter 4.7 SITL (:mod:`sitl.firmware_rules`),
  whether its EKF would use our feed: GPS_INPUT once the alignment checks passed for
  ``gps_accept_delay_s`` (2-D fixes, accuracy > 5 m, hdop > 2.5, < 6 satellites refused), then kept
  through any 3-D fix and lost 7 s after the last; VISION_POSITION_ESTIMATE after 0.2 s whatever its
  covariance; EKF_STATUS_REPORT flags 167 / 831 / 37 follow it. The flown trajectory is the
  scenario's truth either way.

GPS wiring (``gps1`` / ``gps2``, as ArduPilot's GPS1_TYPE / GPS2_TYPE): by default GPS1 is the
MAVLink GPS that takes GPS_INPUT (GPS1_TYPE = 14, what scenefix's ``output.mode = "gps_input"``
needs) and the UAV's simulated receiver is GPS2. As measured on ArduPilot 4.7 SITL, GPS_RAW_INT
then reports exactly what the last GPS_INPUT with ``gps_id`` 0 said (fix type, position,
satellites, hdop/vdop, velocity, accuracies): our own feed echoed, NO_FIX (fix_type 1, lat = lon =
0) before the first one and 4 s after the last; a GPS_INPUT with another ``gps_id`` is dropped. The receiver
reports in GPS2_RAW (fix_type 0 in the GPS-denied windows). ``gps1 = "receiver"`` (and ``gps2 =
"none"``) is the plain vehicle without a MAVLink GPS: the receiver in GPS_RAW_INT, no GPS2_RAW.

Clock: :meth:`step` advances a simulated clock (deterministic tests); :meth:`start` runs it in a
thread against the wall clock (a real-time process, ``scenefix-sitl fake-autopilot``).
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time

import numpy as np

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu, ned_from_geodetic
from shared.geometry.rotations import R_ned_from_body_euler, euler_from_quat, quat_from_euler
from shared.geometry.units import GRAVITY_MPS2
from shared.mavlink.autopilot_feed import GPS_EPOCH_UNIX_S, GPS_LEAP_SECONDS
from shared.mavlink.gimbal_models import servo_joint_quaternion
from shared.mavlink.mavlink_decode import decode_param_id
from sitl import telemetry
from sitl.firmware_rules import GPS_TYPE_MAV, EkfSources, MavlinkGps
from sitl.gimbal import GimbalLimits, GimbalModel
from sitl.telemetry import MSG_IDS, MSG_NAMES, VehicleState, mavlink
from sitl.trajectory import DT_S, Truth

log = logging.getLogger(__name__)

MAV_COMP_ID_GIMBAL = 154
INVALID_ANGLE_TEXT = "Mount: invalid angle targets"
BANNER = ("ArduCopter V4.7.0-dev (scenefix fake)", "Frame: QUAD/PLUS")
EXTRA_STREAM_IDS = {124: "GPS2_RAW", 31: "ATTITUDE_QUATERNION", 74: "VFR_HUD", 1: "SYS_STATUS",
                    193: "EKF_STATUS_REPORT", 286: "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", 108: "SIM_STATE",
                    242: "HOME_POSITION"}
"""Messages ArduPilot streams on request that this fake builds itself (id -> name)."""


def uav_state(truth: Truth, k: int) -> VehicleState:
    """The UAV's :class:`VehicleState` at grid index ``k``."""
    return VehicleState(float(truth.t_s[k]), truth.uav_pos_enu[k], truth.uav_vel_enu[k], float(truth.uav_roll_rad[k]),
                        float(truth.uav_pitch_rad[k]), float(truth.uav_yaw_rad[k]), truth.uav_omega_body[k],
                        truth.uav_f_body[k], float(truth.uav_pos_enu[k, 2]))


def ground_state(truth: Truth, k: int) -> VehicleState:
    """The ground vehicle's :class:`VehicleState` (body = the vehicle, not its panning camera)."""
    yaw = float(truth.ground_yaw_rad[k])
    a = truth.ground_acc_enu[k]
    fn, fe, fd = a[1], a[0], -GRAVITY_MPS2
    c, s = math.cos(yaw), math.sin(yaw)
    f_body = np.array([c * fn + s * fe, -s * fn + c * fe, fd])
    omega = np.array([0.0, 0.0, float(truth.ground_yaw_rate_rad_s[k])])
    return VehicleState(float(truth.t_s[k]), truth.ground_pos_enu[k], truth.ground_vel_enu[k], 0.0, 0.0, yaw, omega,
                        f_body, float(truth.ground_pos_enu[k, 2]))


class _GimbalSnapshot:
    """Read-only gimbal state from truth arrays (for tlog writing)."""

    def __init__(self, roll, pitch, yaw_body, flags):
        self.roll_rad, self.pitch_rad, self.yaw_body_rad = roll, pitch, yaw_body
        self.device_flags = int(flags)
        self.limits = GimbalLimits()

    def quaternion(self):
        from shared.geometry.rotations import quat_from_euler

        return quat_from_euler(self.roll_rad, self.pitch_rad, self.yaw_body_rad)


MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_INT = 5


class GimbalManager:
    """ArduPilot 4.7's gimbal manager and mount as measured on its SITL servo gimbal
    (``../shared/data/mavlink/ardupilot_sitl_gimbal_recordings.README.txt``), around a live
    :class:`~sitl.gimbal.GimbalModel`; shared by :class:`FakeAutopilot` and the replay stand-in
    (:mod:`sitl.replay`) for logs that have no gimbal of their own.

    - :meth:`command`: the gimbal commands with their ACK results: DO_GIMBAL_MANAGER_CONFIGURE
      (recorded, not enforced), DO_GIMBAL_MANAGER_PITCHYAW (deg, deg/s; flags 16 = earth-frame
      yaw, 2 = NEUTRAL, 1 = RETRACT), DO_MOUNT_CONTROL (mode 2 deg; |pitch| > 90, |roll| > 180,
      |yaw| > 360 -> FAILED + "Mount: invalid angle targets"), DO_SET_ROI_LOCATION (points at the
      location, earth-frame yaw: flags 60) and DO_SET_ROI_NONE (back to MAVLink targeting, keeping
      the last ROI angles, as measured).
    - :meth:`message`: GIMBAL_MANAGER_SET_ATTITUDE / SET_PITCHYAW (plain messages, no ACK).
    - :meth:`reported_quaternion`: GIMBAL_DEVICE_ATTITUDE_STATUS.q for ``report`` ``stabilised``
      (horizon-referenced roll/pitch, vehicle-frame yaw) or ``servo_joints`` (the body-frame joint
      demand of a servo mount; NEUTRAL / RETRACT = body 0/0/0, q = identity, as measured).
    """

    def __init__(self, gimbal: GimbalModel, report: str = "stabilised", device_compid: int = 1) -> None:
        if report not in ("stabilised", "servo_joints"):
            raise ValueError(f"gimbal_report must be stabilised or servo_joints, got {report!r}")
        self.gimbal = gimbal
        self.report = report
        self.device_compid = device_compid
        self.device_id = 1 if device_compid == 1 else device_compid
        self.primary_control = (0, 0)
        self.secondary_control = (0, 0)
        self.roi: tuple[float, float, float, bool] | None = None  # lat deg, lon deg, alt m, alt above home?

    @property
    def device_flags(self) -> int:
        return self.gimbal.device_flags

    def command_from(self, m, p, t_s: float):
        """:meth:`command` for a received COMMAND_LONG / COMMAND_INT ``m`` (``p``: its
        :func:`command_params`), from its sender and, for COMMAND_INT, its frame."""
        frame = m.frame if m.get_type() == "COMMAND_INT" else None
        return self.command(m.command, p, (m.get_srcSystem(), m.get_srcComponent()), t_s, frame)

    def command(self, cmd: int, p, src: tuple[int, int], t_s: float, frame: int | None = None):
        """(MAV_RESULT, [STATUSTEXT]) for a gimbal command, None for any other command.
        ``frame``: the COMMAND_INT frame (its x / y are then degE7), None for COMMAND_LONG."""
        ACC, FAIL = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
        g = self.gimbal
        if cmd == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            self.primary_control = _control_ids(p[0], p[1], self.primary_control, src)
            self.secondary_control = _control_ids(p[2], p[3], self.secondary_control, src)
            return ACC, []
        if cmd == mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            pitch_deg, yaw_deg, pitch_rate, yaw_rate = p[0], p[1], p[2], p[3]
            flags = int(p[4]) if math.isfinite(p[4]) else 0
            earth = _yaw_earth(flags)
            if flags & 1:  # GIMBAL_MANAGER_FLAGS_RETRACT
                self.roi = None
                g.set_retract()
                return ACC, []
            if flags & 2:  # GIMBAL_MANAGER_FLAGS_NEUTRAL
                self.roi = None
                g.set_neutral()
                return ACC, []
            if math.isfinite(pitch_deg) and math.isfinite(yaw_deg):
                if abs(pitch_deg) > 90 or abs(yaw_deg) > 360:
                    return FAIL, []
                self.roi = None
                g.set_angles(math.radians(pitch_deg), math.radians(yaw_deg), earth)
                return ACC, []
            if math.isfinite(pitch_rate) and math.isfinite(yaw_rate):
                self.roi = None
                g.set_rates(t_s, math.radians(pitch_rate), math.radians(yaw_rate), earth)
                return ACC, []
            return FAIL, []
        if cmd == mavlink.MAV_CMD_DO_MOUNT_CONTROL:
            mode = int(p[6]) if math.isfinite(p[6]) else -1
            if mode == mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING:
                pitch_deg, roll_deg, yaw_deg = p[0], p[1], p[2]
                if not all(math.isfinite(v) for v in (pitch_deg, roll_deg, yaw_deg)) or abs(pitch_deg) > 90 \
                        or abs(roll_deg) > 180 or abs(yaw_deg) > 360:
                    return FAIL, [INVALID_ANGLE_TEXT]
                self.roi = None
                g.set_angles(math.radians(pitch_deg), math.radians(yaw_deg), yaw_earth=False,
                             roll_rad=math.radians(roll_deg))
                return ACC, []
            if mode == mavlink.MAV_MOUNT_MODE_RETRACT:
                self.roi = None
                g.set_retract()
                return ACC, []
            if mode == mavlink.MAV_MOUNT_MODE_NEUTRAL:
                self.roi = None
                g.set_neutral()
                return ACC, []
            return mavlink.MAV_RESULT_DENIED, []
        if cmd == mavlink.MAV_CMD_DO_SET_ROI_LOCATION:
            if frame is None:  # COMMAND_LONG: deg, deg, m above home (as ArduPilot reads it)
                lat, lon, alt, rel = p[4], p[5], p[6], True
            else:
                lat, lon, alt = p[4] * 1e-7, p[5] * 1e-7, p[6]
                rel = frame not in (MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT)
            if not all(math.isfinite(v) for v in (lat, lon, alt)) or abs(lat) > 90 or abs(lon) > 180:
                return FAIL, []
            self.roi = (float(lat), float(lon), float(alt), rel)
            return ACC, []
        if cmd == mavlink.MAV_CMD_DO_SET_ROI_NONE:
            self.roi = None  # the mount keeps the last ROI angles (earth-frame yaw) until a new target
            return ACC, []
        return None

    def message(self, m, t_s: float) -> bool:
        """GIMBAL_MANAGER_SET_ATTITUDE / SET_PITCHYAW; True when ``m`` was one of them."""
        mtype = m.get_type()
        g = self.gimbal
        if mtype == "GIMBAL_MANAGER_SET_ATTITUDE":
            q = list(m.q)
            earth = _yaw_earth(m.flags)
            self.roi = None
            if all(math.isfinite(v) for v in q) and any(abs(v) > 0 for v in q):
                roll, pitch, yaw = euler_from_quat(q)
                g.set_angles(pitch, yaw, earth, roll_rad=roll)
            else:
                wy = m.angular_velocity_y if math.isfinite(m.angular_velocity_y) else 0.0
                wz = m.angular_velocity_z if math.isfinite(m.angular_velocity_z) else 0.0
                g.set_rates(t_s, wy, wz, earth)
            return True
        if mtype == "GIMBAL_MANAGER_SET_PITCHYAW":
            earth = _yaw_earth(m.flags)
            if math.isfinite(m.pitch) and math.isfinite(m.yaw):
                self.roi = None
                g.set_angles(m.pitch, m.yaw, earth)
            elif math.isfinite(m.pitch_rate) and math.isfinite(m.yaw_rate):
                self.roi = None
                g.set_rates(t_s, m.pitch_rate, m.yaw_rate, earth)
            return True
        return False

    def steer_to_roi(self, vehicle_lat_deg: float, vehicle_lon_deg: float, vehicle_alt_amsl_m: float,
                     home_alt_amsl_m: float) -> None:
        """While a ROI is set: an earth-frame angle target towards it (call before each gimbal step)."""
        if self.roi is None:
            return
        lat, lon, alt, rel = self.roi
        d = ned_from_geodetic(lat, lon, alt + (home_alt_amsl_m if rel else 0.0),
                              GeodeticOrigin(vehicle_lat_deg, vehicle_lon_deg, vehicle_alt_amsl_m))
        horiz = math.hypot(d[0], d[1])
        if horiz < 1e-3 and abs(d[2]) < 1e-3:
            return
        g = self.gimbal
        commands = g.commands
        g.set_angles(math.atan2(-d[2], horiz), math.atan2(d[1], d[0]), yaw_earth=True)
        g.commands = commands  # the autopilot's own targeting, not a command

    def reported_quaternion(self, vehicle_roll_rad: float, vehicle_pitch_rad: float, vehicle_yaw_rad: float):
        """GIMBAL_DEVICE_ATTITUDE_STATUS.q (w, x, y, z) for the configured ``report``."""
        g = self.gimbal
        if self.report == "stabilised":
            return g.quaternion()
        if g.neutral or g.retract:
            return [1.0, 0.0, 0.0, 0.0]
        roll, pitch, yaw = g.earth_angles(vehicle_yaw_rad)
        return servo_joint_quaternion(R_ned_from_body_euler(roll, pitch, yaw),
                                      R_ned_from_body_euler(vehicle_roll_rad, vehicle_pitch_rad, vehicle_yaw_rad))


class ReportedGimbal:
    """What the telemetry builders read: the manager's reported quaternion and flags for the
    vehicle attitude ``s`` (anything with ``roll_rad``, ``pitch_rad``, ``yaw_rad``)."""

    def __init__(self, manager: GimbalManager, s) -> None:
        self._m, self._s = manager, s
        self.device_flags = manager.device_flags
        self.limits = manager.gimbal.limits

    def quaternion(self):
        return self._m.reported_quaternion(self._s.roll_rad, self._s.pitch_rad, self._s.yaw_rad)


def _control_ids(sys_p: float, comp_p: float, current, src):
    s, c = int(sys_p), int(comp_p)
    if s == -1 or c == -1:
        return current
    if s == -2:
        return tuple(src)
    if s == -3:
        return (0, 0) if current == tuple(src) else current
    return (max(s, 0), max(c, 0))


def gimbal_from_truth(truth: Truth, k: int) -> _GimbalSnapshot:
    return _GimbalSnapshot(float(truth.gimbal_roll_rad[k]), float(truth.gimbal_pitch_rad[k]),
                           float(truth.gimbal_yaw_body_rad[k]), truth.gimbal_flags[k])



class FakeAutopilot:
    """Fake ArduCopter + gimbal manager on UDP ``bind`` (host, port; port 0 = any free port).

    Args:
        truth: the UAV trajectory to fly (gimbal fields are ignored: the gimbal is live).
        origin: the world's GeodeticOrigin (EKF origin / home).
        peers: addresses to stream to from the start (like ArduPilot's ``--out udp:HOST:PORT``);
            every address that sends us a packet is added too (like a ``udpin`` server).
        gimbal_rate_timeout_s: rate targets decay to zero this long after the last rate command;
            ``None`` = keep turning until told otherwise (the measured 4.7 SITL behaviour).
        gps_denied_windows_s: (t0, t1) windows in which the simulated receiver reports fix_type 0.
        gps1, gps2: what GPS1 / GPS2 are: ``"gps_input"`` (GPS1 only: the MAVLink GPS fed by
            GPS_INPUT, echoed in GPS_RAW_INT), ``"receiver"`` (the simulated receiver) or
            ``"none"`` (GPS2 only); default GPS1 = GPS_INPUT, GPS2 = the receiver.
        gimbal_device_compid: 1 (ArduPilot servo mount, the default, as measured) or 154.
        gimbal_report: what GIMBAL_DEVICE_ATTITUDE_STATUS.q carries: ``"stabilised"``
            (horizon-referenced roll/pitch, vehicle-frame yaw: Siyi, Gremsy, ...) or
            ``"servo_joints"`` (an ArduPilot servo mount: the body-frame joint demand, yaw -> roll ->
            pitch, which includes the vehicle's lean).
        assets, uav_intrinsics: for :meth:`render_uav_frame`.
    """

    def __init__(self, truth: Truth, origin, bind=("127.0.0.1", 0), peers=(), gimbal_rate_timeout_s: float | None = 3.0,
                 gps_denied_windows_s=(), streams=telemetry.STREAMS_COPTER, gimbal_device_compid: int = 1,
                 assets=None, uav_intrinsics=None, seed: int = 0, sysid: int = 1, gimbal_report: str = "stabilised",
                 gps1: str = "gps_input", gps2: str = "receiver", gps_accept_delay_s: float = 10.0):
        if gps1 not in ("gps_input", "receiver") or gps2 not in ("receiver", "none") or \
                (gps1 == "receiver") == (gps2 == "receiver"):
            raise ValueError(f"GPS wiring gps1={gps1!r}, gps2={gps2!r}: need GPS1 'gps_input' or 'receiver', GPS2 "
                             f"'receiver' or 'none', and exactly one simulated receiver")
        self.gps1, self.gps2 = gps1, gps2
        self.gps_input_last: tuple[float, dict] | None = None  # (t_s, GPS_INPUT fields) taken by GPS1
        self.gps_input_dropped = 0  # GPS_INPUT for an instance that is not type 14
        self.rtc_offset_us: int | None = None
        """AP_RTC: UTC (µs) minus the simulated time (µs); None = unset (SYSTEM_TIME.time_unix_usec 0)."""
        self.rtc_source: str | None = None  # "receiver" or "gps_input"
        self.ekf = EkfSources(gps_accept_delay_s)  # what the EKF would use of our feed (measured rules)
        self.gps = MavlinkGps((GPS_TYPE_MAV, 1) if gps1 == "gps_input" else (1, 0))  # GPS1_TYPE, GPS2_TYPE
        self.gimbal = GimbalModel(rate_timeout_s=gimbal_rate_timeout_s)
        self.manager = GimbalManager(self.gimbal, gimbal_report, gimbal_device_compid)
        self.gimbal_report = gimbal_report
        self.truth = truth
        self.origin = origin
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.peers: list = [tuple(p) for p in peers]
        self.gimbal_device_compid = gimbal_device_compid
        self.gimbal_device_id = 1 if gimbal_device_compid == 1 else gimbal_device_compid
        self.tel = telemetry.VehicleTelemetry(origin, "copter", gps_denied_windows_s, np.random.default_rng([seed, 41]))
        self.mav = telemetry.new_encoder(sysid, 1)
        self.mav_gimbal = telemetry.new_encoder(sysid, MAV_COMP_ID_GIMBAL)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.intervals_s = {name: 1.0 / hz for name, hz in streams}
        if gps2 == "receiver" and "GPS_RAW_INT" in self.intervals_s:
            self.intervals_s.setdefault("GPS2_RAW", self.intervals_s["GPS_RAW_INT"])  # EXT_STAT: both GPSes
        self.default_intervals_s = dict(self.intervals_s)
        if gimbal_device_compid != 1:
            self.intervals_s.setdefault("GIMBAL_HEARTBEAT", 1.0)
        self.next_due_s = {name: 0.0 for name in self.intervals_s}
        self.t_s = 0.0
        self.armed = False
        self.unsimulated_intervals_s: dict[int, float | None] = {}  # accepted, but no builder here
        self.received: dict[str, list] = {"GPS_INPUT": [], "VISION_POSITION_ESTIMATE": [], "ODOMETRY": []}
        self.command_log: list[tuple[float, str, tuple]] = []
        self._deferred: list = []  # REQUEST_MESSAGE answers for the end of this poll
        self.sent_count = 0
        self.assets = assets
        self.uav_intrinsics = uav_intrinsics
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.started_wall_s: float | None = None

    @property
    def primary_control(self) -> tuple[int, int]:
        return self.manager.primary_control

    @property
    def secondary_control(self) -> tuple[int, int]:
        return self.manager.secondary_control

    # ---- addresses / time -------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def index(self, t_s: float) -> int:
        return self.truth.index(t_s)

    def state(self, t_s: float | None = None) -> VehicleState:
        """The UAV state at ``t_s`` (default now), holding the last truth sample after its end."""
        k = self.index(self.t_s if t_s is None else t_s)
        s = uav_state(self.truth, k)
        s.t_s = self.t_s if t_s is None else t_s
        return s

    def camera_pose(self):
        """Camera pose now: UAV position, gimbal earth-frame angles."""
        from sitl.render import CameraPose

        k = self.index(self.t_s)
        roll, pitch, yaw = self.gimbal.earth_angles(float(self.truth.uav_yaw_rad[k]))
        return CameraPose(self.truth.uav_pos_enu[k].copy(), yaw, pitch, roll)

    def render_uav_frame(self):
        """Render the UAV camera now (needs ``assets`` and ``uav_intrinsics``): RenderResult."""
        if self.assets is None or self.uav_intrinsics is None:
            raise RuntimeError("FakeAutopilot was built without assets / uav_intrinsics: cannot render")
        k = self.index(self.t_s)
        with self._lock:
            pose = self.camera_pose()
        vp = self.assets.vehicle_planes(self.truth.ground_pos_enu[k], float(self.truth.ground_yaw_rad[k]))
        return self.assets.uav_renderer.render(pose, self.uav_intrinsics, vp)

    # ---- I/O ------------------------------------------------------------------------------
    def _send(self, msg, gimbal_component: bool = False, to=None) -> None:
        buf = telemetry.encode(self.mav_gimbal if gimbal_component else self.mav, msg)
        for peer in ([to] if to else self.peers):
            try:
                self.sock.sendto(buf, peer)
            except OSError as exc:  # peer gone: keep running, like a real autopilot
                log.debug("send to %s failed: %s", peer, exc)
        self.sent_count += 1

    def _poll(self) -> None:
        self._poll_packets()
        deferred, self._deferred = self._deferred, []
        for send in deferred:  # REQUEST_MESSAGE answers, after the ACKs of everything that came with them
            send()

    def _poll_packets(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if addr not in self.peers:
                self.peers.append(addr)
                log.info("new peer %s", addr)
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink.MAVError as exc:
                log.debug("bad packet from %s: %s", addr, exc)
                continue
            for m in msgs:
                self._handle(m, addr)

    # ---- simulation ---------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        """Advance the simulated clock to ``t_s``: read incoming packets, move the gimbal,
        send the streams that are due."""
        with self._lock:
            self._poll()
            # simulated time lives on a 1 ns grid (no float drift across stream boundaries); a
            # target off that grid (wall-clock differences at a large time.monotonic()) must not
            # make the loop spin on a step that rounds back to where it is
            while self.t_s < t_s - 5e-10:
                dt = min(DT_S, t_s - self.t_s)
                new_t_s = round(self.t_s + dt, 9)
                if new_t_s <= self.t_s:
                    break
                self.t_s = new_t_s
                k = self.index(self.t_s)
                yaw = float(self.truth.uav_yaw_rad[k])
                k1 = min(k + 1, len(self.truth.t_s) - 1)
                yaw_rate = (math.remainder(float(self.truth.uav_yaw_rad[k1]) - yaw, 2 * math.pi) / DT_S
                            if k1 > k else 0.0)
                if self.manager.roi is not None:
                    lat, lon, alt = geodetic_from_enu(self.truth.uav_pos_enu[k], self.origin)
                    self.manager.steer_to_roi(float(lat), float(lon), float(alt), self.origin.alt_m)
                self.gimbal.step(self.t_s, dt, yaw, yaw_rate)
            self.ekf.step(self.t_s)
            if self.rtc_offset_us is None and not self.tel.gps_denied(self.t_s):
                self._set_rtc(telemetry.unix_us(self.t_s), "receiver")  # the receiver's 3-D fix and time
            self._emit_streams()

    def _set_rtc(self, utc_us: int, source: str) -> None:
        if self.rtc_offset_us is not None:  # AP_RTC: set once (armed it never moves again)
            return
        self.rtc_offset_us = int(utc_us) - int(round(self.t_s * 1e6))
        self.rtc_source = source
        log.info("fake RTC set from the %s at t=%.2f s", source, self.t_s)

    def system_time(self):
        """SYSTEM_TIME: the RTC's UTC, 0 while it is unset (as ArduPilot)."""
        t_us = int(round(self.t_s * 1e6))
        unix_us = 0 if self.rtc_offset_us is None else t_us + self.rtc_offset_us
        return mavlink.MAVLink_system_time_message(unix_us, telemetry.time_boot_ms(self.t_s))

    def _emit_streams(self) -> None:
        s = self.state()
        for name, interval in self.intervals_s.items():
            if interval is None or self.t_s + 1e-9 < self.next_due_s[name]:
                continue
            self.next_due_s[name] += interval
            if self.next_due_s[name] <= self.t_s:
                self.next_due_s[name] = self.t_s + interval
            self._send_stream(name, s)

    def _send_stream(self, name: str, s: VehicleState, to=None) -> None:
        if name == "GIMBAL_HEARTBEAT":
            hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   mavlink.MAV_STATE_ACTIVE, 3)
            self._send(hb, gimbal_component=True, to=to)
            return
        device_id = self.gimbal_device_id
        if name == "GIMBAL_DEVICE_ATTITUDE_STATUS" and self.gimbal_device_compid != 1:
            device_id = 0  # MAVLink: 0 when the gimbal device is its own component
        if name == "GPS2_RAW" and self.gps2 == "none":
            return  # ArduPilot sends GPS2_RAW only when there is a second GPS
        extra = self._extra_stream(name, s)
        if extra is not None:
            self._send(extra, to=to)
            return
        gimbal = ReportedGimbal(self.manager, s)
        msg = telemetry.build_stream_message(self.tel, name, s, gimbal, self.primary_control, device_id)
        self._send(msg, gimbal_component=(name == "GIMBAL_DEVICE_ATTITUDE_STATUS" and self.gimbal_device_compid != 1),
                   to=to)

    def start(self, rate_hz: float = 200.0) -> None:
        """Run :meth:`step` in a background thread against the wall clock."""
        if self._thread is not None:
            raise RuntimeError("already started")
        self._stop.clear()
        self.started_wall_s = time.monotonic() - self.t_s

        def loop():
            period = 1.0 / rate_hz
            while not self._stop.is_set():
                self.step(time.monotonic() - self.started_wall_s)
                self._stop.wait(period)

        self._thread = threading.Thread(target=loop, name="fake-autopilot", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- message handling ---------------------------------------------------------------
    def _ack(self, m, result: int, addr) -> None:
        ack = mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(ack, to=addr)

    def _statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_ERROR, to=None) -> None:
        self._send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]), to=to)

    def _handle(self, m, addr) -> None:
        mtype = m.get_type()
        if mtype in self.received:
            fields = m.to_dict()
            self.received[mtype].append({"t_s": self.t_s, "src": (m.get_srcSystem(), m.get_srcComponent()), **fields})
            if mtype == "GPS_INPUT":
                if self.gps.take(self.t_s, fields):
                    self.gps_input_last = (self.t_s, fields)
                    self.ekf.on_gps_input(self.t_s, fields)
                    if int(m.fix_type) >= 3 and int(m.time_week) > 0:
                        utc_s = GPS_EPOCH_UNIX_S + int(m.time_week) * 604_800 + int(m.time_week_ms) * 1e-3 \
                            - GPS_LEAP_SECONDS
                        self._set_rtc(int(round(utc_s * 1e6)), "gps_input")
                else:
                    self.gps_input_dropped += 1  # no GPS of type 14 at that instance: dropped, as measured
            elif mtype == "VISION_POSITION_ESTIMATE":
                self.ekf.on_vision(self.t_s, fields)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            target = getattr(m, "target_system", 0)
            if target not in (0, self.sysid):
                return
            self._handle_command(m, command_params(m), addr)
        elif self.manager.message(m, self.t_s):
            return
        elif mtype == "PARAM_REQUEST_READ" and getattr(m, "target_system", 0) in (0, self.sysid):
            if decode_param_id(m) == "MNT1_TYPE":  # the only parameter this fake has
                self._send(mavlink.MAVLink_param_value_message(b"MNT1_TYPE", float(self.mnt1_type), 2, 1, 0), to=addr)
        elif mtype == "TIMESYNC":
            if m.tc1 == 0:
                now_ns = int(round((telemetry.BOOT_OFFSET_S + self.t_s) * 1e9))
                self._send(mavlink.MAVLink_timesync_message(now_ns, m.ts1, m.get_srcSystem(), m.get_srcComponent()),
                           to=addr)

    def _handle_command(self, m, p, addr) -> None:
        cmd = m.command
        name = mavlink.enums["MAV_CMD"][cmd].name if cmd in mavlink.enums["MAV_CMD"] else str(cmd)
        self.command_log.append((self.t_s, name, tuple(p)))
        ACC, FAIL, UNSUP = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED
        answer = self.manager.command_from(m, p, self.t_s)
        if answer is not None:
            result, texts = answer
            self._ack(m, result, addr)
            for text in texts:
                self._statustext(text, to=addr)
            return
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            # ArduPilot ACKs at once and sends the message in a later slot: asked back to back on
            # ArduCopter 4.7 SITL, ACK(280) at 2.5 ms, ACK(283) at 3.3 ms, GIMBAL_MANAGER_INFORMATION at
            # 5.0 ms. So the answers here go out after the ACKs of all that arrived in the same step.
            msg_id = int(p[0])
            later = self._deferred.append
            if msg_id == 148:
                self._ack(m, ACC, addr)
                later(lambda: self._send(_autopilot_version(), to=addr))
            elif msg_id == 283:  # GIMBAL_DEVICE_INFORMATION: a servo mount has none (FAILED, measured)
                if self.gimbal_device_compid == 1:
                    self._ack(m, FAIL, addr)
                else:
                    self._ack(m, ACC, addr)
                    later(lambda: self._send(self._gimbal_device_information(), gimbal_component=True, to=addr))
            elif msg_id == 242:
                self._ack(m, ACC, addr)
                later(lambda: self._send(self._home_position(), to=addr))
            elif msg_id in MSG_NAMES and (MSG_NAMES[msg_id] in self.default_intervals_s
                                          or msg_id == MSG_IDS["GIMBAL_MANAGER_INFORMATION"]) \
                    or msg_id in EXTRA_STREAM_IDS:
                self._ack(m, ACC, addr)
                name = MSG_NAMES.get(msg_id) or EXTRA_STREAM_IDS[msg_id]
                later(lambda: self._send_stream(name, self.state(), to=addr))
            else:
                self._ack(m, UNSUP, addr)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            name = MSG_NAMES.get(msg_id) or EXTRA_STREAM_IDS.get(msg_id)
            if name == "GIMBAL_MANAGER_INFORMATION" or msg_id not in mavlink.mavlink_map:
                self._ack(m, UNSUP, addr)
                return
            interval_s = None if interval_us < 0 else (
                self.default_intervals_s.get(name, 1.0) if interval_us == 0 else interval_us * 1e-6)
            if name is None:  # a real message ArduPilot would stream; this fake has no builder for it
                if msg_id not in self.unsimulated_intervals_s:
                    log.info("SET_MESSAGE_INTERVAL(%d) accepted, but this fake does not simulate that message", msg_id)
                self.unsimulated_intervals_s[msg_id] = interval_s
            else:
                self.intervals_s[name] = interval_s
                self.next_due_s[name] = self.t_s
            self._ack(m, ACC, addr)
        elif cmd == mavlink.MAV_CMD_DO_SEND_BANNER:
            self._ack(m, ACC, addr)
            for text in BANNER:
                self._statustext(text, mavlink.MAV_SEVERITY_INFO, to=addr)
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = bool(p[0] >= 0.5)
            self._ack(m, ACC, addr)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            self._ack(m, ACC if self.armed else FAIL, addr)  # the flight itself is the scripted truth
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            self._ack(m, ACC if int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else UNSUP, addr)
        elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            self._ack(m, ACC if math.isfinite(p[1]) and p[1] >= -2 else FAIL, addr)
        else:
            self._ack(m, UNSUP, addr)

    GPS_TIMEOUT_S = MavlinkGps.TIMEOUT_S
    """ArduPilot's GPS driver timeout: no GPS_INPUT this long -> the instance reports NO_FIX."""

    def gps_echo(self):
        """GPS_RAW_INT of a MAVLink GPS (GPS1_TYPE 14): the last GPS_INPUT, as ArduPilot reports it."""
        return self.gps.gps_raw_int(self.t_s, telemetry.time_usec(self.t_s))

    def _gps_receiver(self, s: VehicleState, instance: int):
        """The simulated receiver's report as GPS_RAW_INT (instance 1) or GPS2_RAW (instance 2)."""
        m = self.tel.gps_raw_int(s)
        if instance == 1:
            return m
        return mavlink.MAVLink_gps2_raw_message(m.time_usec, m.fix_type, m.lat, m.lon, m.alt, m.eph, m.epv, m.vel,
                                                m.cog, m.satellites_visible, 0, 0, 0, m.alt_ellipsoid, m.h_acc,
                                                m.v_acc, m.vel_acc, m.hdg_acc)

    def _extra_stream(self, name: str, s: VehicleState):
        """Streams ArduPilot sends that the shared telemetry builders do not cover (None: not one)."""
        if name == "HOME_POSITION":
            return self._home_position()
        if name == "SYSTEM_TIME":
            return self.system_time()
        if name == "GPS_RAW_INT":
            return self.gps_echo() if self.gps1 == "gps_input" else self._gps_receiver(s, 1)
        if name == "GPS2_RAW":
            return self._gps_receiver(s, 2)
        if name not in EXTRA_STREAM_IDS.values():
            return None
        boot_ms = telemetry.time_boot_ms(s.t_s)
        q = [float(c) for c in quat_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad)]
        w = [float(c) for c in s.omega_body_rad_s]
        v_ned = [float(s.vel_enu_mps[1]), float(s.vel_enu_mps[0]), -float(s.vel_enu_mps[2])]
        if name == "ATTITUDE_QUATERNION":
            return mavlink.MAVLink_attitude_quaternion_message(boot_ms, *q, *w, [0.0, 0.0, 0.0, 0.0])
        if name == "VFR_HUD":
            hdg = int(round(math.degrees(s.yaw_rad))) % 360
            gs = math.hypot(v_ned[0], v_ned[1])
            return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, 50, float(s.pos_enu_m[2]) + self.origin.alt_m,
                                                   -v_ned[2])
        if name == "SYS_STATUS":
            return mavlink.MAVLink_sys_status_message(0, 0, 0, 100, 12600, 1000, 90, 0, 0, 0, 0, 0, 0)
        if name == "EKF_STATUS_REPORT":
            return mavlink.MAVLink_ekf_status_report_message(self.ekf_flags(s.t_s), 0.01, 0.01, 0.01, 0.01, 0.0, 0.0)
        if name == "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE":
            return mavlink.MAVLink_autopilot_state_for_gimbal_device_message(
                0, 0, telemetry.time_usec(s.t_s), q, 0, *v_ned, 0, w[2], 0, 2, w[2])
        lat, lon, alt = geodetic_from_enu(np.asarray(s.pos_enu_m, float), self.origin)  # SIM_STATE: the truth
        a = [float(c) for c in s.f_body_mps2]
        return mavlink.MAVLink_sim_state_message(*q, s.roll_rad, s.pitch_rad, s.yaw_rad, *a, *w, float(lat),
                                                 float(lon), float(alt), 0.0, 0.0, *v_ned,
                                                 int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)))

    def ekf_flags(self, t_s: float) -> int:
        """EKF_STATUS_REPORT flags: 831 while the EKF has an absolute position (the simulated
        receiver with a fix, or our feed once :class:`EkfSources` says it is used), else 167 (37
        once it lost our feed)."""
        receiver_ok = self._gps_receiver(self.state(t_s), 1).fix_type >= 3
        return self.ekf.flags(t_s, other_position=receiver_ok)

    @property
    def mnt1_type(self) -> int:
        """ArduPilot's mount type for this fake's gimbal: 1 = servo mount (``servo_joints`` reports),
        6 = a MAVLink gimbal device (own component), 8 = Siyi (stabilised, via the autopilot)."""
        if self.gimbal_report == "servo_joints":
            return 1
        return 6 if self.gimbal_device_compid != 1 else 8

    def _gimbal_device_information(self):
        lim = self.gimbal.limits
        return mavlink.MAVLink_gimbal_device_information_message(
            telemetry.time_boot_ms(self.t_s), b"scenefix", b"sitl-gimbal", b"", 1, 1, 1,
            4095 & ~0, 0, -lim.roll_max_rad, lim.roll_max_rad, lim.pitch_min_rad, lim.pitch_max_rad, -math.pi, math.pi,
            self.gimbal_device_id)

    def _home_position(self):
        o = self.origin
        return mavlink.MAVLink_home_position_message(int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)),
                                                     int(round(o.alt_m * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                     0.0, 0.0, 0.0, telemetry.time_usec(self.t_s))


def _yaw_earth(flags: int) -> bool:
    """Gimbal manager flags -> yaw target in the earth frame? (YAW_LOCK 16 or YAW_IN_EARTH_FRAME 64,
    unless YAW_IN_VEHICLE_FRAME 32 is set)."""
    flags = int(flags)
    if flags & 32:
        return False
    return bool(flags & 16 or flags & 64)


def command_params(m) -> list:
    """A COMMAND_LONG's or COMMAND_INT's seven parameters (COMMAND_INT's x, y as floats), as a
    command handler reads them."""
    if m.get_type() == "COMMAND_INT":
        return [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
    return [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]


def _autopilot_version():
    caps = 64495  # as ArduPilot 4.7 (measured): MAVLINK2, MISSION_INT, COMMAND_INT, ...
    return mavlink.MAVLink_autopilot_version_message(caps, 67567616, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0,
                                                     [0] * 18)
