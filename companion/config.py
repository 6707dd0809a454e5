"""The companion's typed configuration (``scenefix-companion --config uav.toml``).

Loaded with :func:`shared.process.config.load_config`: unknown keys, wrong types and values refused by a
``__post_init__`` stop the process at start-up with the key named. Human-facing angles are in
degrees (``*_deg``) and converted once by the ``*_rad`` properties; everything inside is SI.
See ``uav.example.toml`` beside this file for a commented example.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

from companion.estimates import MAX_SIGMA_VEL_MPS, VELOCITY_FLOOR_SIGMA_MPS
from companion.looks import LOOK_CORRELATION_S
from shared.estimation.tracking import PiGains
from shared.geometry.validation import require_positive
from shared.mavlink.gimbal_commands import GimbalLimits
from shared.mavlink.gimbal_models import GimbalAttitudeModel
from shared.process.config import load_config, mavlink_ids, one_of, signing_key_file
from shared.process.health import FixHealthPolicy


@dataclass(frozen=True)
class AutopilotConfig:
    """The link to the UAV's autopilot: a pymavlink connection string (``udpin:0.0.0.0:14550``,
    ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``/dev/ttyAMA0,921600``); our own ids (an onboard
    computer on the vehicle's system, compid 191) and the autopilot's."""

    connection: str = "udpin:0.0.0.0:14550"
    source_system: int = 1
    source_component: int = 191
    target_system: int = 1
    target_component: int = 1
    heartbeat_timeout_s: float = 3.0
    stream_check_s: float = 2.0
    signing_key_file: str = ""
    """MAVLink 2 signing towards the autopilot (its key, 0600; ``scenefix-companion keygen FILE``);
    empty = unsigned (ArduPilot accepts unsigned until a key is set on its side)."""

    def __post_init__(self) -> None:
        if not self.connection:
            raise ValueError("connection must not be empty")
        signing_key_file(self.signing_key_file)
        mavlink_ids("our ids", self.source_system, self.source_component)
        mavlink_ids("autopilot ids", self.target_system, self.target_component)
        require_positive(heartbeat_timeout_s=self.heartbeat_timeout_s, stream_check_s=self.stream_check_s)


@dataclass(frozen=True)
class StreamsConfig:
    """Rates (Hz) asked with MAV_CMD_SET_MESSAGE_INTERVAL; 0 = do not ask for that stream."""

    attitude_hz: float = 50.0
    global_position_int_hz: float = 10.0
    gps_raw_int_hz: float = 0.0
    """GPS1: with ``output.mode = "gps_input"`` that is our own feed echoed back (not asked by default)."""
    gps2_raw_hz: float = 5.0
    """GPS2: the UAV's real receiver when scenefix feeds GPS1 (``fallback.own_fix_message``)."""
    highres_imu_hz: float = 50.0
    scaled_imu_hz: float = 0.0
    gimbal_device_attitude_status_hz: float = 20.0
    distance_sensor_hz: float = 10.0
    system_time_hz: float = 1.0

    def __post_init__(self) -> None:
        for name, hz in self.rates_hz().items():
            if not (math.isfinite(hz) and 0 <= hz <= 400):
                raise ValueError(f"{name}_hz must be in [0, 400], got {hz!r}")
        if self.attitude_hz <= 0 or self.gimbal_device_attitude_status_hz <= 0:
            raise ValueError("attitude_hz and gimbal_device_attitude_status_hz are needed (> 0)")
        if self.highres_imu_hz <= 0 and self.scaled_imu_hz <= 0:
            raise ValueError("one of highres_imu_hz / scaled_imu_hz must be > 0 (Eq. 17-18 need the IMU)")

    def rates_hz(self) -> dict[str, float]:
        """MAVLink message name -> requested rate (Hz)."""
        return {"ATTITUDE": self.attitude_hz, "GLOBAL_POSITION_INT": self.global_position_int_hz,
                "GPS_RAW_INT": self.gps_raw_int_hz, "GPS2_RAW": self.gps2_raw_hz, "HIGHRES_IMU": self.highres_imu_hz,
                "SCALED_IMU": self.scaled_imu_hz,
                "GIMBAL_DEVICE_ATTITUDE_STATUS": self.gimbal_device_attitude_status_hz,
                "DISTANCE_SENSOR": self.distance_sensor_hz, "SYSTEM_TIME": self.system_time_hz}


@dataclass(frozen=True)
class GimbalConfig:
    """Gimbal control: attitude model of the reports (``auto``: asked of the autopilot, see
    :mod:`companion.gimbal_model_detect`; or ``stabilised`` | ``servo_joints``), the
    setpoint message (``set_attitude`` = GIMBAL_MANAGER_SET_ATTITUDE, ArduPilot and PX4;
    ``set_pitchyaw`` = GIMBAL_MANAGER_SET_PITCHYAW, ArduPilot >= 4.4), setpoint rate 20-50 Hz,
    angle and rate limits (deg, deg/s), yaw lock (earth-frame yaw, flags 28) or follow (12).
    ``backend``: ``pymavlink`` (Protocol v2 over the autopilot link, DO_MOUNT_CONTROL fallback) or
    ``mavsdk`` (the mavsdk package's Gimbal plugin on its own connection ``mavsdk_connection``
    with ids ``mavsdk_system`` / ``mavsdk_component``; for PX4)."""

    backend: str = "pymavlink"
    mavsdk_connection: str = "udpout://127.0.0.1:14540"
    mavsdk_system: int = 1
    mavsdk_component: int = 190
    model: str = "auto"
    setpoint_message: str = "set_attitude"
    setpoint_rate_hz: float = 25.0
    pitch_min_deg: float = -90.0
    pitch_max_deg: float = 20.0
    yaw_min_deg: float = -180.0
    yaw_max_deg: float = 180.0
    rate_max_deg_s: float = 30.0
    yaw_lock: bool = True
    answer_timeout_s: float = 1.5
    retries: int = 3

    def __post_init__(self) -> None:
        one_of("backend", self.backend, ("pymavlink", "mavsdk"))
        mavlink_ids("mavsdk ids", self.mavsdk_system, self.mavsdk_component)
        if self.backend == "mavsdk" and self.setpoint_message != "set_attitude":
            raise ValueError("the mavsdk backend sends GIMBAL_MANAGER_SET_ATTITUDE only (setpoint_message)")
        if self.model != "auto":
            try:
                GimbalAttitudeModel.parse(self.model)
            except ValueError as exc:
                raise ValueError(f"{exc} (or \"auto\": asked of the autopilot)") from None
        one_of("setpoint_message", self.setpoint_message, ("set_attitude", "set_pitchyaw"))
        if not 20.0 <= self.setpoint_rate_hz <= 50.0:
            raise ValueError(f"setpoint_rate_hz must be 20..50 (ArduPilot zeroes rate targets after a gap), "
                             f"got {self.setpoint_rate_hz}")
        if not -90.0 <= self.pitch_min_deg < self.pitch_max_deg <= 90.0:
            raise ValueError("need -90 <= pitch_min_deg < pitch_max_deg <= 90")
        if not -180.0 <= self.yaw_min_deg < self.yaw_max_deg <= 180.0:
            raise ValueError("need -180 <= yaw_min_deg < yaw_max_deg <= 180")
        if not 0.0 < self.rate_max_deg_s <= 180.0:
            raise ValueError(f"rate_max_deg_s must be in (0, 180], got {self.rate_max_deg_s}")
        require_positive(answer_timeout_s=self.answer_timeout_s)
        if self.retries < 1:
            raise ValueError("retries must be >= 1")

    @property
    def limits(self) -> GimbalLimits:
        return GimbalLimits(math.radians(self.pitch_min_deg), math.radians(self.pitch_max_deg),
                            math.radians(self.yaw_min_deg), math.radians(self.yaw_max_deg),
                            math.radians(self.rate_max_deg_s))


@dataclass(frozen=True)
class TrackerConfig:
    """Target tracking: ArUco marker (dictionary, id), pixel track, PI + feed-forward gains (the
    proportional gain is bounded by ``loop_delay_s``: kp * delay <= 0.8), search pattern."""

    detector: str = "aruco"
    """"aruco" (the roof marker) or "vehicle_class" (the sign detector's ground_vehicle class)."""
    detector_model: str = ""
    """ONNX / .pt model for "vehicle_class"; empty = the shipped model."""
    detector_min_confidence: float = 0.4
    marker_dictionary: str = "4x4_50"
    marker_id: int = 7
    target_height_m: float = 1.5
    kp_per_s: float = 2.5
    ki_per_s2: float = 0.5
    i_limit_deg_s: float = 10.0
    feed_forward: bool = True
    los_rate_tau_s: float = 0.3
    loop_delay_s: float = 0.25
    lost_after_s: float = 1.0
    search_sweep_rate_deg_s: float = 15.0
    search_half_width_deg: float = 90.0
    search_period_s: float = 6.0
    search_kp_per_s: float = 1.5

    def __post_init__(self) -> None:
        one_of("detector", self.detector, ("aruco", "vehicle_class"))
        if not 0.0 < self.detector_min_confidence < 1.0:
            raise ValueError("detector_min_confidence must be in (0, 1)")
        if self.marker_id < 0:
            raise ValueError("marker_id must be >= 0")
        if not 0.0 <= self.target_height_m < 10.0:
            raise ValueError("target_height_m must be in [0, 10)")
        require_positive(kp_per_s=self.kp_per_s, los_rate_tau_s=self.los_rate_tau_s, loop_delay_s=self.loop_delay_s,
                  lost_after_s=self.lost_after_s, search_sweep_rate_deg_s=self.search_sweep_rate_deg_s,
                  search_half_width_deg=self.search_half_width_deg, search_period_s=self.search_period_s,
                  search_kp_per_s=self.search_kp_per_s)
        if self.ki_per_s2 < 0 or self.i_limit_deg_s < 0:
            raise ValueError("ki_per_s2 and i_limit_deg_s must be >= 0")

    @property
    def gains(self) -> PiGains:
        return PiGains(self.kp_per_s, self.ki_per_s2, math.radians(self.i_limit_deg_s))


@dataclass(frozen=True)
class CameraConfig:
    """The gimbal camera: ``source`` (an OpenCV device index ``"0"``, a file or GStreamer
    pipeline; ``"external"`` when the caller hands a camera to the app, as ``sitl`` does), image
    size, horizontal FOV or calibrated intrinsics (fx_px > 0 overrides the FOV). ``"none"``: no
    camera (bring-up: link and gimbal negotiation only)."""

    source: str = "0"
    width_px: int = 1280
    height_px: int = 720
    hfov_deg: float = 70.0
    fx_px: float = 0.0
    fy_px: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    max_frame_age_s: float = 0.5
    fov_status_hz: float = 5.0
    """CAMERA_FOV_STATUS rate (1..50 Hz; 0 = not sent): camera position, image-centre ground point."""

    def __post_init__(self) -> None:
        if not (self.fov_status_hz == 0 or 1.0 <= self.fov_status_hz <= 50.0):
            raise ValueError(f"fov_status_hz must be 0 (off) or 1..50, got {self.fov_status_hz}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("width_px and height_px must be > 0")
        if not 1.0 <= self.hfov_deg < 179.0:
            raise ValueError(f"hfov_deg must be in [1, 179), got {self.hfov_deg}")
        if self.fx_px < 0 or self.fy_px < 0:
            raise ValueError("fx_px / fy_px must be >= 0 (0 = use hfov_deg)")
        require_positive(max_frame_age_s=self.max_frame_age_s)

    @property
    def intrinsics(self):
        from shared.geometry.camera import CameraIntrinsics

        if self.fx_px > 0:
            fy = self.fy_px if self.fy_px > 0 else self.fx_px
            cx = self.cx_px if self.cx_px > 0 else self.width_px / 2.0
            cy = self.cy_px if self.cy_px > 0 else self.height_px / 2.0
            return CameraIntrinsics(self.fx_px, fy, cx, cy, self.width_px, self.height_px)
        return CameraIntrinsics.from_hfov(self.width_px, self.height_px, math.radians(self.hfov_deg))


@dataclass(frozen=True)
class PartnerConfig:
    """The ground unit: its link (empty = it arrives on the autopilot link, e.g. routed by the
    telemetry radio) and the only sysid whose FOLLOW_TARGET is accepted."""

    connection: str = ""
    sysid: int = 2
    publish_rate_hz: float = 5.0
    signing_key_file: str = ""
    """MAVLink 2 signing on the vehicle-to-vehicle link (the same key file on both vehicles, 0600):
    unsigned, wrongly signed and replayed messages are then dropped and counted."""

    def __post_init__(self) -> None:
        signing_key_file(self.signing_key_file)
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"partner sysid must be 1..255, got {self.sysid}")
        require_positive(publish_rate_hz=self.publish_rate_hz)


@dataclass(frozen=True)
class OutputConfig:
    """What goes to the UAV autopilot when the UAV is positioned from the ground unit:
    ``gps_input`` (ArduPilot GPS1_TYPE = 14), ``vision`` (SET_GPS_GLOBAL_ORIGIN +
    VISION_POSITION_ESTIMATE) or ``none``; rate >= 5 Hz (GPS_INPUT health) / 4 Hz (vision)."""

    mode: str = "gps_input"
    rate_hz: float = 10.0
    satellites_visible: int = 10
    max_fix_age_s: float = 2.0
    """Beyond this age of the last measured UAV fix nothing is claimed (LOST)."""
    healthy_max_hacc_m: float = 2.5
    """A 3-D fix only within this DRMS (m; EKF3's HDOP gate is 2.5 at 1 m per HDOP unit)."""
    lost_max_hacc_m: float = 10.0
    healthy_max_fix_age_s: float = 1.0
    """A 3-D fix only while a measured UAV fix (a look at the ground unit, an aerial sign) is at most
    this old; positions propagated between looks (Eq. 18) do not make it younger."""

    @property
    def health_policy(self) -> FixHealthPolicy:
        """The fix-type rule both processes share (:class:`shared.process.health.FixHealthPolicy`)."""
        return FixHealthPolicy(self.healthy_max_hacc_m, self.lost_max_hacc_m, self.healthy_max_fix_age_s,
                               self.max_fix_age_s)

    def __post_init__(self) -> None:
        if not self.max_fix_age_s >= self.healthy_max_fix_age_s:
            raise ValueError(f"max_fix_age_s ({self.max_fix_age_s}) must be >= healthy_max_fix_age_s "
                             f"({self.healthy_max_fix_age_s})")
        self.health_policy  # noqa: B018 - validates (shared.process.health.FixHealthPolicy says what is wrong)
        one_of("mode", self.mode, ("gps_input", "vision", "odometry", "none"))
        if not 5.0 <= self.rate_hz <= 50.0:
            raise ValueError(f"rate_hz must be 5..50 (ArduPilot marks slower feeds unhealthy), got {self.rate_hz}")
        if not 6 <= self.satellites_visible <= 255:
            raise ValueError("satellites_visible must be >= 6 (EKF3 alignment check)")
        require_positive(max_fix_age_s=self.max_fix_age_s)


@dataclass(frozen=True)
class NoiseConfig:
    """1-sigma input errors used for the Eq. 16 covariance (and the error-budget table)."""

    sigma_pitch_deg: float = 0.5
    sigma_yaw_deg: float = 1.0
    sigma_height_m: float = 0.5
    sigma_partner_position_m: float = 0.5
    accel_noise_mps2_rthz: float = 0.1
    sigma_velocity_floor_mps: float = VELOCITY_FLOOR_SIGMA_MPS
    """The UAV's velocity is never claimed better than this (1 sigma per horizontal axis; GPS_INPUT
    speed_accuracy, the ODOMETRY velocity covariance). The UAV EKF integrates the IMU levelled with the
    autopilot's own ATTITUDE, whose tilt errors (0.2-0.6 deg on ArduCopter 4.7 SITL flying on our
    feed) read as g x tilt of acceleration for tens of seconds, an error its covariance does not hold
    and that the autopilot's EKF shares (see :data:`companion.estimates.VELOCITY_FLOOR_SIGMA_MPS`).
    0 = the EKF's own covariance."""
    look_correlation_s: float = LOOK_CORRELATION_S
    """Averaging time of the Eq. 16 looks' own errors (s; gimbal angles, height, detection): within it
    the looks share one error, so while they position the UAV the accuracy it claims (GPS_INPUT
    horiz_accuracy) is never better than the mean own covariance of the looks of this time (then the
    partner's reported accuracy is added): it grows as the look flattens (Eq. 16's height sensitivity,
    the cotangent of the depression) in the final descent. Each look is still fused into the UAV EKF
    at its own weight. Measured on the real ArduCopter 4.7 SITL flight with its servo gimbal
    (:data:`companion.positions.LOOK_CORRELATION_S`): 3.6-5.7 s median, 2.4-6.9 s quartiles. 0 = white
    (no floor)."""

    def __post_init__(self) -> None:
        require_positive(sigma_pitch_deg=self.sigma_pitch_deg, sigma_yaw_deg=self.sigma_yaw_deg,
                  sigma_height_m=self.sigma_height_m, sigma_partner_position_m=self.sigma_partner_position_m,
                  accel_noise_mps2_rthz=self.accel_noise_mps2_rthz)
        floor = self.sigma_velocity_floor_mps
        if not (math.isfinite(floor) and 0.0 <= floor <= MAX_SIGMA_VEL_MPS):
            raise ValueError(f"sigma_velocity_floor_mps must be 0..{MAX_SIGMA_VEL_MPS} m/s (above it the velocity is "
                             f"reported unknown), got {self.sigma_velocity_floor_mps}")
        if not (math.isfinite(self.look_correlation_s) and 0.0 <= self.look_correlation_s <= 120.0):
            raise ValueError(f"look_correlation_s must be 0..120 s (0 = white errors), got {self.look_correlation_s}")


@dataclass(frozen=True)
class FreshnessConfig:
    """Maximum ages (s) of the inputs to one Eq. 16 fix; older -> no fix, logged."""

    gimbal_status_max_age_s: float = 0.25
    attitude_max_age_s: float = 0.25
    height_max_age_s: float = 0.5
    position_max_age_s: float = 0.5
    follow_target_max_age_s: float = 0.5
    max_propagation_s: float = 3.0

    def __post_init__(self) -> None:
        require_positive(gimbal_status_max_age_s=self.gimbal_status_max_age_s,
                  attitude_max_age_s=self.attitude_max_age_s,
                  height_max_age_s=self.height_max_age_s, position_max_age_s=self.position_max_age_s,
                  follow_target_max_age_s=self.follow_target_max_age_s, max_propagation_s=self.max_propagation_s)


@dataclass(frozen=True)
class FallbackConfig:
    """Who positions whom. ``role`` = ``auto`` (switch with hysteresis), or forced
    ``uav_positions_ground`` / ``ground_positions_uav``. ``own_fix_lost_s``: the UAV's own fix
    must be bad this long before the ground unit positions the UAV; ``own_fix_back_s``: good this
    long before it switches back. ``own_fix_message``: where the UAV's *own* receiver reports
    (GPS_RAW_INT = GPS1, GPS2_RAW = GPS2). ArduPilot takes GPS_INPUT only as GPS1 (gps_id 0) and
    then reports exactly our feed in GPS_RAW_INT (measured on ArduPilot 4.7 SITL), so with
    ``output.mode = "gps_input"`` and ``role = "auto"`` the receiver must be GPS2 (GPS2_RAW): the
    other combination is refused at start (:class:`CompanionConfig`). ``echo_tolerance_m`` /
    ``echo_window_s``: an own-fix sample within this distance of a GPS_INPUT we sent in the last
    ``echo_window_s`` is our own echo, never taken as the UAV's GPS (logged, counted)."""

    role: str = "auto"
    own_fix_lost_s: float = 1.0
    own_fix_back_s: float = 5.0
    min_fix_type: int = 3
    own_fix_message: str = "GPS2_RAW"
    echo_tolerance_m: float = 0.05
    echo_window_s: float = 2.0

    def __post_init__(self) -> None:
        one_of("role", self.role, ("auto", "uav_positions_ground", "ground_positions_uav"))
        one_of("own_fix_message", self.own_fix_message, ("GPS_RAW_INT", "GPS2_RAW"))
        require_positive(own_fix_lost_s=self.own_fix_lost_s, own_fix_back_s=self.own_fix_back_s,
                         echo_tolerance_m=self.echo_tolerance_m, echo_window_s=self.echo_window_s)
        if not 2 <= self.min_fix_type <= 6:
            raise ValueError("min_fix_type must be 2..6")
        if self.echo_tolerance_m > 5.0 or self.echo_window_s > 10.0:
            raise ValueError("echo_tolerance_m must be <= 5 and echo_window_s <= 10 (wider would call a real "
                             "receiver our echo)")


@dataclass(frozen=True)
class HeightConfig:
    """The Eq. 16 height above the target is cross-checked at every look: the one used (a fresh
    downward DISTANCE_SENSOR, else GLOBAL_POSITION_INT.alt minus the ground unit's FOLLOW_TARGET
    altitude, i.e. its ``vehicle.ground_alt_amsl_m`` datum) must agree with another one
    (GLOBAL_POSITION_INT.relative_alt, the height above home, or the other of the two) within
    ``max_disagreement_m`` + ``max_disagreement_frac`` of the height; a height no other source
    confirms is refused (logged why, counted ``height_disagree``). Home and the ground vehicle's
    street must therefore be within about this of each other in altitude."""

    max_disagreement_m: float = 5.0
    max_disagreement_frac: float = 0.15

    def __post_init__(self) -> None:
        require_positive(max_disagreement_m=self.max_disagreement_m)
        if not (math.isfinite(self.max_disagreement_frac) and 0.0 <= self.max_disagreement_frac <= 0.5):
            raise ValueError(f"max_disagreement_frac must be in [0, 0.5], got {self.max_disagreement_frac}")


@dataclass(frozen=True)
class TelemetryConfig:
    """Where the UAV's state comes from: ``pymavlink`` (the autopilot link's ATTITUDE,
    GLOBAL_POSITION_INT, IMU, DISTANCE_SENSOR, GPS_RAW_INT, GIMBAL_DEVICE_ATTITUDE_STATUS) or
    ``mavsdk`` (the mavsdk package's Telemetry plugin and the Gimbal plugin's attitude, on its own
    connection ``mavsdk_connection`` with ids ``mavsdk_system`` / ``mavsdk_component``; for PX4).
    Outputs (GPS_INPUT, CAMERA_FOV_STATUS, ...) always go over the pymavlink link."""

    backend: str = "pymavlink"
    mavsdk_connection: str = "udpout://127.0.0.1:14540"
    mavsdk_system: int = 1
    mavsdk_component: int = 189

    def __post_init__(self) -> None:
        one_of("backend", self.backend, ("pymavlink", "mavsdk"))
        mavlink_ids("mavsdk ids", self.mavsdk_system, self.mavsdk_component)
        if not self.mavsdk_connection:
            raise ValueError("mavsdk_connection must not be empty")


@dataclass(frozen=True)
class AerialConfig:
    """Aerial ranging of recognised signs by their size (Eq. 9-10): another position source of
    the UAV (``aerial_signs``), fused into its EKF while the UAV has no GPS. Off by default.

    ``database``: an aerial scene database with feature sizes (``scenefix-db build --aerial
    --sizes-from GROUND.sqlite``); refused at start when it has none (schema 1). ``rate_hz``: frames
    recognised per second, at most (each takes about 0.5 s on 2 cores at 1280 x 720; it runs in
    its own thread). ``geofence_radius_m``: scenes searched around the UAV's current estimate.
    ``frame_match_max_side_px``: 0 = SIFT on the full frame (small signs need it).
    ``detector_boxes``: run the sign detector first and recognise inside its boxes (else the
    recogniser's box-less path; from above the detector rarely finds signs). Gates: the line of
    sight at least ``min_depression_deg`` below the horizon, |cos| to the sign's normal at least
    ``min_facing_cos``, the fix's horizontal 1-sigma at most ``max_sigma_m``, its height within
    ``altitude_gate_m`` (or 3 sigma) of the autopilot's; the EKF's chi-square gate after that.
    Noise (1-sigma): outline corners ``sigma_outline_px``, sign size ``sigma_size_rel``, stored
    normal ``sigma_normal_deg``, the sign's surveyed position ``sigma_sign_position_m``; the
    gimbal attitude is ``[noise] sigma_pitch_deg / sigma_yaw_deg``."""

    enabled: bool = False
    database: str = ""
    rate_hz: float = 1.0
    geofence_radius_m: float = 150.0
    frame_match_max_side_px: int = 0
    detector_boxes: bool = False
    detector_model: str = ""
    min_depression_deg: float = 2.0
    min_facing_cos: float = 0.25
    max_sigma_m: float = 5.0
    altitude_gate_m: float = 5.0
    sigma_outline_px: float = 2.0
    sigma_size_rel: float = 0.03
    sigma_normal_deg: float = 3.0
    sigma_sign_position_m: float = 0.3

    def __post_init__(self) -> None:
        if self.enabled and not self.database:
            raise ValueError("aerial.enabled needs aerial.database (an aerial scene database with sizes)")
        require_positive(rate_hz=self.rate_hz, geofence_radius_m=self.geofence_radius_m,
                         max_sigma_m=self.max_sigma_m, altitude_gate_m=self.altitude_gate_m,
                         sigma_outline_px=self.sigma_outline_px, sigma_size_rel=self.sigma_size_rel,
                         sigma_normal_deg=self.sigma_normal_deg, sigma_sign_position_m=self.sigma_sign_position_m)
        if self.rate_hz > 30:
            raise ValueError(f"rate_hz must be <= 30, got {self.rate_hz}")
        if self.frame_match_max_side_px < 0:
            raise ValueError("frame_match_max_side_px must be >= 0 (0 = full resolution)")
        if not (math.isfinite(self.min_depression_deg) and 0 <= self.min_depression_deg < 90):
            raise ValueError(f"min_depression_deg must be in [0, 90), got {self.min_depression_deg}")
        if not (math.isfinite(self.min_facing_cos) and 0 < self.min_facing_cos <= 1):
            raise ValueError(f"min_facing_cos must be in (0, 1], got {self.min_facing_cos}")


def video_file_name(source: str) -> bool:
    """Whether a ``camera.source`` names a video file (taken from the config file's folder when
    relative), not an OpenCV device index, a URL, a GStreamer pipeline or a keyword."""
    return not (source.isdigit() or source in ("external", "none") or "://" in source or "!" in source
                or source.startswith("/dev/"))


@dataclass(frozen=True)
class CompanionConfig:
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    streams: StreamsConfig = field(default_factory=StreamsConfig)
    gimbal: GimbalConfig = field(default_factory=GimbalConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    partner: PartnerConfig = field(default_factory=PartnerConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    freshness: FreshnessConfig = field(default_factory=FreshnessConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    aerial: AerialConfig = field(default_factory=AerialConfig)
    height: HeightConfig = field(default_factory=HeightConfig)

    config_path_keys: ClassVar[tuple] = (
        "autopilot.signing_key_file", "partner.signing_key_file", "tracker.detector_model",
        "aerial.database", "aerial.detector_model", ("camera.source", video_file_name))
    """The keys that are paths: relative ones in the TOML file are taken from the file's folder
    (:func:`shared.process.config.resolve_config_paths`), those on the command line from the current one;
    ``camera.source`` only when it names a video file (not a device index, URL or pipeline)."""

    def __post_init__(self) -> None:
        if self.output.mode == "gps_input" and self.fallback.role == "auto" \
                and self.fallback.own_fix_message == "GPS_RAW_INT":
            raise ValueError(
                "output.mode = 'gps_input' with fallback.role = 'auto' and fallback.own_fix_message = 'GPS_RAW_INT' "
                "would take our own feed for the UAV's GPS: ArduPilot takes GPS_INPUT as GPS1 and reports it back "
                "in GPS_RAW_INT. Wire the real receiver as GPS2 and set fallback.own_fix_message = 'GPS2_RAW' "
                "(with streams.gps2_raw_hz > 0), or use output.mode = 'vision' / 'odometry', or force "
                "fallback.role")
        t = self.telemetry
        if t.backend == "mavsdk" and (t.mavsdk_system, t.mavsdk_component) in (
                (self.autopilot.source_system, self.autopilot.source_component),
                (self.gimbal.mavsdk_system, self.gimbal.mavsdk_component)):
            raise ValueError("telemetry.mavsdk_component must differ from autopilot.source_component and "
                             "gimbal.mavsdk_component (separate MAVLink clients)")
        if self.partner.connection and self.partner.connection == self.autopilot.connection:
            raise ValueError("partner.connection equals autopilot.connection: leave it empty to share the link")
        if self.gimbal.backend == "mavsdk" and (self.gimbal.mavsdk_system, self.gimbal.mavsdk_component) == (
                self.autopilot.source_system, self.autopilot.source_component):
            raise ValueError("gimbal.mavsdk_component must differ from autopilot.source_component "
                             "(two MAVLink clients)")
        if self.partner.sysid == self.autopilot.target_system:
            raise ValueError("partner.sysid must differ from the autopilot's system id")
        own_hz = self.streams.gps_raw_int_hz if self.fallback.own_fix_message == "GPS_RAW_INT" \
            else self.streams.gps2_raw_hz
        if self.fallback.role == "auto" and own_hz <= 0:
            raise ValueError(f"fallback.role = 'auto' needs the {self.fallback.own_fix_message} stream (rate > 0)")


def load_companion_config(path=None, overrides=()) -> CompanionConfig:
    """The companion's configuration from a TOML file plus ``section.key=value`` overrides."""
    return load_config(CompanionConfig, path, overrides)
