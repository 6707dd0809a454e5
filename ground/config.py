"""The ground unit's typed configuration (``scenefix-ground --config ground.toml``).

Loaded with :func:`shared.process.config.load_config`: unknown keys, wrong types and values refused by a
``__post_init__`` stop the process at start-up with the key named. Human-facing angles are in
degrees (``*_deg``) and converted once by ``*_rad`` properties; everything inside is SI.
``ground.example.toml`` beside this file is a commented example.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

from shared.geometry.validation import require_positive
from shared.process.config import load_config, mavlink_ids, one_of, signing_key_file
from shared.process.health import FixHealthPolicy


@dataclass(frozen=True)
class CameraConfig:
    """The D435i: ``source`` = ``realsense`` (live, optional ``serial``), ``bag`` (a recording at
    ``bag_path``), ``scenario`` (a simulator scenario folder ``scenario_dir``, paced by the process
    clock), ``frames`` (a folder of photos ``frames_dir``, no depth and no IMU: a phone walk;
    ``scenefix-ground --frames DIR``) or ``external`` (handed to the app by the caller). A read that
    delivers nothing for ``stall_timeout_s`` counts as a stall; a device error closes it and reopens with exponential
    back-off between ``reconnect_min_s`` and ``reconnect_max_s``."""

    source: str = "realsense"
    serial: str = ""
    bag_path: str = ""
    scenario_dir: str = ""
    frames_dir: str = ""
    frames_timestamps: str = ""
    """With ``source = 'frames'``: a CSV with ``image,t_s`` columns; empty = ``frames_dir/timestamps.csv``
    when it exists, else every photo's EXIF DateTimeOriginal, else ``frames_rate_hz``."""
    frames_rate_hz: float = 0.2
    """Photos without times are taken this often: one every 5 s (a walker's ~7 m, a survey's spacing).
    Without an IMU the position sigma grows by ``ekf.blind_speed_mps`` per second between fixes, so
    the time between photos decides which fixes the estimator can take."""
    frames_hfov_deg: float = 65.0
    """Horizontal field of view of the photos' camera (intrinsics: a phone's main camera is ~65-70 deg)."""
    width_px: int = 640
    height_px: int = 480
    fps: int = 30
    read_timeout_s: float = 0.5
    stall_timeout_s: float = 2.0
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 2.0
    mount_yaw_deg: float = 0.0
    """Camera boresight relative to the vehicle's forward axis (clockwise, deg); 0 = looking ahead. The
    EKF's heading is the camera's; its no-side-slip constraint holds across heading - mount_yaw, and
    the depth odometer (``ekf.depth_odometry``) needs it within ``MAX_ODOMETRY_MOUNT_YAW_DEG``."""

    def __post_init__(self) -> None:
        one_of("source", self.source, ("realsense", "bag", "scenario", "frames", "external"))
        if self.source == "bag" and not self.bag_path:
            raise ValueError("source = 'bag' needs bag_path")
        if self.source == "scenario" and not self.scenario_dir:
            raise ValueError("source = 'scenario' needs scenario_dir (or --scenario DIR)")
        if self.source == "frames" and not self.frames_dir:
            raise ValueError("source = 'frames' needs frames_dir (or --frames DIR)")
        if not (0.01 <= self.frames_rate_hz <= 100.0 and 10.0 <= self.frames_hfov_deg <= 170.0):
            raise ValueError("frames_rate_hz must be 0.01..100 and frames_hfov_deg 10..170")
        if self.width_px <= 0 or self.height_px <= 0 or not 1 <= self.fps <= 90:
            raise ValueError("width_px/height_px must be > 0 and fps 1..90")
        require_positive(read_timeout_s=self.read_timeout_s, stall_timeout_s=self.stall_timeout_s,
                  reconnect_min_s=self.reconnect_min_s, reconnect_max_s=self.reconnect_max_s)
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be >= reconnect_min_s")
        if not -180.0 <= self.mount_yaw_deg <= 180.0:
            raise ValueError("mount_yaw_deg must be in [-180, 180]")


@dataclass(frozen=True)
class SceneConfig:
    """Scene fixes: the scene database (``scenefix-db build``), the sign detector (``onnx`` = the
    shipped model or ``detector_model``; ``off`` = whole-frame matching), the geofence around the
    current estimate, ranging (Eq. 6-7: median depth in a ``depth_window_px`` square), and the
    fix covariance (``sigma_floor_m`` plus the depth noise and the heading error times range)."""

    database: str = ""
    detector: str = "onnx"
    """On by default: on the street scenario (120 s) it halved the median error (1.1 vs 2.7 m) and cut
    p95 from 7.5 to 5.7 m against whole-frame matching; the first 3D fix came 8 s later."""
    detector_model: str = ""
    detector_min_confidence: float = 0.15
    """The detector's confidence floor for the boxes handed to the scene recogniser; 0 = the model's
    calibrated per-class thresholds (its metadata, each class's F1 peak: road 0.53, shop 0.38 for
    the shipped model); > 0 = one threshold for every class. A box is only a place to look for the
    database's keypoints (every fix is still verified by RANSAC and the Eq. 4 gates), so recall
    matters more than precision here: 0.15 was chosen (of 0.15-0.3 and the model's thresholds), with
    the detector then shipped (stage C), on the views of worlds 3-5 and the drives of world 11; on the
    held-out worlds 9 and 13 (geofenced) it took the covered views from 96.2 to 97.3 % correct and the
    driven frames from 91.9 / 88.6 to 92.8 / 91.9 %, and on three fresh worlds (31-33, run once after
    the choice) from 95.0 to 97.9 %, precision 100 % throughout (benchmarks/README_scenedb.md). With
    the current detector (stage I, not re-tuned) the views of worlds 3-5, 9 and 13 are at 97.4 %.
    With a model of your own whose calibrated thresholds are lower than this, set 0 (its thresholds)
    or a lower floor."""
    detector_max_regions: int = 10
    """At most this many sign boxes per frame (best first), which bounds the matching time."""
    max_keypoints: int = 1000
    whole_frame_fallback: bool = False
    """A frame whose detector boxes give no scene is matched again as a whole frame (a sign the
    detector missed). Off by default: on simulator frames (geofenced) it added 1 correct fix of 283
    frames on the tuning worlds and 1 of 416 on the held-out ones, for a p50 recognition time of 86
    instead of 48-51 ms (benchmarks/README_scenedb.md)."""
    geofence_radius_m: float = 80.0
    """Only scenes within this distance of the estimate (plus its uncertainty) are searched; 0 = off."""
    tile_window_m: float = 600.0
    """A tiled ``database`` (a folder from ``scenefix-db build --tiles``): the tiles within this
    distance of the estimate stay loaded, swapped in the background as the vehicle moves; with no
    estimate yet every tile is loaded. 0 = load every tile once (no window)."""
    every_n_frames: int = 1
    depth_window_px: int = 7
    min_depth_m: float = 0.3
    max_depth_m: float = 16.0
    depth_sigma_at_1m_m: float = 0.0026
    """RealSense depth RMS error ~ z^2 * this (m); 0.0026 = D435 (2 % at 7.7 m)."""
    sigma_floor_m: float = 0.4
    sigma_heading_deg: float = 3.0
    """Heading uncertainty taken for Eq. 8 when the EKF is better than this (the Eq. 8 error is range x heading)."""
    min_inliers: int = 10
    reference_poses: str = ""
    """Optional CSV of the survey (``image,lat_deg,lon_deg,heading_deg``, e.g. the manifest the
    database was built from): the matched reference photo's heading -> the camera's heading."""
    heading_init_sigma_deg: float = 6.0
    size_ranging: bool = False
    """When no matched sign has a valid depth (beyond the D435's range, or all-invalid depth): range
    them by their size from the database instead (Eq. 10 on the ground camera: a level camera sees a
    vertical sign's height unforeshortened), with the larger covariance that has. Off by default:
    the survey's sign boxes are bounding boxes (a slant error of 15-30 % on near oblique signs, hence
    ``size_range_min_m``), and the far fixes it gives are weak (2.7-4.1 m off at 20-30 m, within
    their sigma, tests/test_ground_loop.py); the sign's outline in the survey photo would fix that."""
    size_range_min_m: float = 12.0
    """Size ranges nearer than this are not taken: the survey box's slant error grows as the sign
    nears (depth covers these ranges when it is valid)."""
    size_range_max_m: float = 40.0
    size_range_min_px: float = 10.0
    """Sign height in the frame (px) below which no size range is taken (1.5 px is 15 % of it)."""
    size_range_sigma_px: float = 3.0
    """1-sigma of each mapped edge of the sign's box in the frame (px): the survey box is the visible
    part's bounding box and tiny-sign homographies are loose (measured on street: 1.5 px left fixes
    3.2 sigma off)."""

    def __post_init__(self) -> None:
        one_of("detector", self.detector, ("onnx", "off"))
        if not 0.0 <= self.detector_min_confidence < 1.0:
            raise ValueError("detector_min_confidence must be in [0, 1) (0 = the model's per-class thresholds)")
        if self.detector_max_regions < 1:
            raise ValueError("detector_max_regions must be >= 1")
        if self.max_keypoints < 50:
            raise ValueError("max_keypoints must be >= 50")
        if self.geofence_radius_m < 0:
            raise ValueError("geofence_radius_m must be >= 0 (0 = off)")
        if self.tile_window_m < 0 or (0 < self.tile_window_m < self.geofence_radius_m):
            raise ValueError("tile_window_m must be 0 (off) or >= geofence_radius_m (the window must hold the "
                             "geofence)")
        if self.every_n_frames < 1:
            raise ValueError("every_n_frames must be >= 1")
        if self.depth_window_px < 1 or self.depth_window_px % 2 == 0:
            raise ValueError("depth_window_px must be an odd number >= 1")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ValueError("need 0 < min_depth_m < max_depth_m")
        require_positive(depth_sigma_at_1m_m=self.depth_sigma_at_1m_m, sigma_floor_m=self.sigma_floor_m,
                  sigma_heading_deg=self.sigma_heading_deg, heading_init_sigma_deg=self.heading_init_sigma_deg)
        if self.min_inliers < 4:
            raise ValueError("min_inliers must be >= 4 (a homography)")
        if not 0.0 <= self.size_range_min_m < self.size_range_max_m:
            raise ValueError("need 0 <= size_range_min_m < size_range_max_m")
        require_positive(size_range_max_m=self.size_range_max_m, size_range_min_px=self.size_range_min_px,
                         size_range_sigma_px=self.size_range_sigma_px)


MAX_ODOMETRY_MOUNT_YAW_DEG = 30.0
"""The depth odometer only with the camera within this of the vehicle's axis (measured on rendered
frames: up to 30 deg its speeds are as good as at 0; at 45-150 deg most are wrong)."""


@dataclass(frozen=True)
class EkfConfig:
    """The INS EKF (:mod:`shared.estimation.ground_ins`): IMU noise densities, the Mahalanobis gate, the
    no-side-slip constraint, and when the output is trusted. ``healthy_max_hacc_m``: above this
    horizontal accuracy (DRMS, m) fix_type drops to 2; ``lost_max_hacc_m``: above it, to 1 (no fix;
    ArduPilot ignores it). ``max_fix_age_s``: no scene or UAV fix for this long -> degraded (10 s: on
    the street scenario the coasting filter drifted ~0.5 m/s while its covariance stayed ~1.5 m, so
    a healthy fix is only claimed as long as the drift is verified to stay under 3 m; that was the
    odometer before its gyro and depth models, 2026-12-21: while it is fused, ``max_odometry_coast_s``)."""

    accel_noise_mps2_rthz: float = 0.05
    gyro_noise_rad_s_rthz: float = 0.003
    accel_bias_rw_mps3_rthz: float = 0.002
    gyro_bias_rw_rad_s2_rthz: float = 0.0001
    gate_probability: float = 0.999
    no_sideslip_sigma_mps: float = 0.1
    no_sideslip_rate_hz: float = 10.0
    init_sigma_vel_mps: float = 1.0
    init_sigma_accel_bias_mps2: float = 0.1
    init_sigma_gyro_bias_rad_s: float = 0.01
    healthy_max_hacc_m: float = 2.5
    lost_max_hacc_m: float = 10.0
    max_fix_age_s: float = 10.0
    max_odometry_coast_s: float = 60.0
    """While the depth odometer's speeds keep being fused, a 3-D fix outlives ``max_fix_age_s`` up to this
    long after the last scene or UAV fix; its horizontal accuracy (``healthy_max_hacc_m``) still ends it
    (:meth:`ground.fusion.FixFusion.health_fix_age_s`: the claim measured honest coasting on the odometer,
    error / claim at most 1.47 in four drives of the firmware-flown rover).
    ``max_fix_age_s`` or less: off (the age rule alone)."""
    max_imu_gap_s: float = 0.25
    blind_speed_mps: float = 2.0
    """While no IMU arrives (camera unplugged), the position sigma grows by this speed (m/s)."""
    depth_odometry: bool = True
    """Forward speed from consecutive RGB-D frames + gyro (a visual wheel odometer) as an EKF update."""
    odometry_gyro_bias_sigma_rad_s: float = 0.01
    """The gyro's bias the odometer allows for (1-sigma, rad/s, about the camera's pitch and yaw axes;
    the EKF estimates only the yaw rate's): between two frames the gyro's rotation is known to this
    times the interval and the image corrects it. The D435i's BMI055 specifies a zero-rate offset of
    +-1 deg/s (0.017 rad/s) uncalibrated. Trusted as it was, the simulator's 0.002 rad/s bias alone
    (0.001 rad of pitch over a frame pair) made ArduRover backing at 0.35 m/s onto its waypoint read
    0.17 m/s, and every standing frame 0.05-0.2 m/s of false motion. 0 (with the time's 0): the gyro
    trusted."""
    odometry_gyro_time_sigma_s: float = 0.005
    """... and to this much of its rate (1-sigma, s: the IMU's and the frame's clocks)."""
    max_speed_mps: float = 10.0
    odometry_correlation_s: float = 1.5
    """How long the depth odometer's speed errors stay correlated (s): each speed is fused with its
    variance times (this / the time since the previous speed), one independent speed's information
    per correlation time (:class:`shared.estimation.ins_ekf.CorrelatedStream`). Measured against the truth on
    the street scenario's rendered frames (seed 0, 120 s): accepted speeds err 0.15 m/s rms,
    autocorrelation 0.55 at 0.2 s, 0.36 at 1 s, 0.18 at 2 s; their 5 s means spread 0.082 m/s
    where white errors would give 0.030 (a variance 7.6x larger: about 1.5 s at 5 Hz). Fused as white
    the velocity's NEES was 4.2 (2 expected) and the published accuracy about 2x too small. 0 = white."""
    zupt_sigma_mps: float = 0.05
    """Standing (the depth odometer's speeds since it last said "standing" average under
    ``ground.evidence.STILL_SPEED_MPS``, the IMU live, not just after a blind interval:
    ``ground.start_policy.StandingConfirmation.standing``): a zero-velocity update with this 1-sigma
    per axis replaces the odometer's speed (which read 0.1-0.17 m/s of false motion while the
    head panned at a stop: the gyro's bias, corrected since, ``odometry_gyro_bias_sigma_rad_s``).
    0 = off (the speed is fused as while moving)."""
    max_jerk_mps3: float = 5.0
    """How fast the vehicle's acceleration may change (m/s^3): the published velocity is the state's
    carried to the present with the IMU's acceleration (the state is as old as the frame whose IMU
    came last: 0.1-0.3 s), and what that acceleration may have become meanwhile widens its accuracy by
    1/2 J dt^2 per axis. A rover braking from 4 m/s reaches -1.2 m/s^2 in ~0.25 s (ArduRover SITL):
    about 5 m/s^3."""
    tilt_calibration_s: float = 1.0
    """Roll/pitch of the camera head from the mean specific force over the first seconds of IMU
    (the vehicle standing); afterwards the accelerometer bias state absorbs slow tilt changes."""

    def __post_init__(self) -> None:
        require_positive(accel_noise_mps2_rthz=self.accel_noise_mps2_rthz,
                  gyro_noise_rad_s_rthz=self.gyro_noise_rad_s_rthz,
                  accel_bias_rw_mps3_rthz=self.accel_bias_rw_mps3_rthz,
                  gyro_bias_rw_rad_s2_rthz=self.gyro_bias_rw_rad_s2_rthz,
                  no_sideslip_sigma_mps=self.no_sideslip_sigma_mps, no_sideslip_rate_hz=self.no_sideslip_rate_hz,
                  init_sigma_vel_mps=self.init_sigma_vel_mps,
                  init_sigma_accel_bias_mps2=self.init_sigma_accel_bias_mps2,
                  init_sigma_gyro_bias_rad_s=self.init_sigma_gyro_bias_rad_s,
                  healthy_max_hacc_m=self.healthy_max_hacc_m, lost_max_hacc_m=self.lost_max_hacc_m,
                  max_fix_age_s=self.max_fix_age_s, max_odometry_coast_s=self.max_odometry_coast_s,
                  max_imu_gap_s=self.max_imu_gap_s,
                  blind_speed_mps=self.blind_speed_mps, max_speed_mps=self.max_speed_mps,
                  tilt_calibration_s=self.tilt_calibration_s, max_jerk_mps3=self.max_jerk_mps3)
        if not (math.isfinite(self.zupt_sigma_mps) and 0.0 <= self.zupt_sigma_mps <= 1.0):
            raise ValueError("zupt_sigma_mps must be 0..1 m/s (0 = no zero-velocity update)")
        for name in ("odometry_gyro_bias_sigma_rad_s", "odometry_gyro_time_sigma_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be 0..1 (0 = the gyro trusted)")
        if not (math.isfinite(self.odometry_correlation_s) and 0.0 <= self.odometry_correlation_s <= 60.0):
            raise ValueError("odometry_correlation_s must be 0..60 s (0 = white errors)")
        if not 0.5 < self.gate_probability < 1.0:
            raise ValueError("gate_probability must be in (0.5, 1)")
        self.health_policy  # noqa: B018 - validates (shared.process.health.FixHealthPolicy says what is wrong)

    @property
    def health_policy(self) -> FixHealthPolicy:
        """The fix-type rule both processes share (:class:`shared.process.health.FixHealthPolicy`): a measured
        fix within ``max_fix_age_s`` for HEALTHY; DEGRADED whatever the age up to ``lost_max_hacc_m``
        (the IMU-propagated covariance says how far it may have gone)."""
        return FixHealthPolicy(self.healthy_max_hacc_m, self.lost_max_hacc_m, self.max_fix_age_s)


@dataclass(frozen=True)
class VehicleConfig:
    """Where the vehicle is vertically and where the EKF origin is. ``ground_alt_amsl_m``: street
    level AMSL (the D435i has no altimeter; without it GPS_INPUT carries no altitude and at most
    a 2D fix); required whenever ``partner.connection`` is set (the UAV's Eq. 16 height);
    ``camera_height_m``: camera above the ground reference point. ``origin_*``: the
    local tangent-plane origin announced with SET_GPS_GLOBAL_ORIGIN; unset (lat = lon = 0) =
    the first fix."""

    ground_alt_amsl_m: float | None = None
    camera_height_m: float = 1.6
    origin_lat_deg: float = 0.0
    origin_lon_deg: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.camera_height_m < 5.0:
            raise ValueError("camera_height_m must be in [0, 5)")
        if self.ground_alt_amsl_m is not None and not (math.isfinite(self.ground_alt_amsl_m)
                                                       and -500.0 <= self.ground_alt_amsl_m <= 9000.0):
            raise ValueError(f"ground_alt_amsl_m must be a street level in [-500, 9000] m AMSL, "
                             f"got {self.ground_alt_amsl_m}")
        if not (-90 <= self.origin_lat_deg <= 90 and -180 <= self.origin_lon_deg <= 180):
            raise ValueError("origin_lat_deg/origin_lon_deg out of range")

    @property
    def has_origin(self) -> bool:
        return not (self.origin_lat_deg == 0.0 and self.origin_lon_deg == 0.0)


@dataclass(frozen=True)
class AutopilotConfig:
    """The rover autopilot: a pymavlink connection string (``udpout:127.0.0.1:14550``,
    ``/dev/ttyACM0,921600``, ...), our ids (an onboard computer, compid 191, on the rover's
    system) and the autopilot's. ``mode``: ``gps_input`` (ArduPilot GPS1_TYPE = 14), ``vision``
    (SET_GPS_GLOBAL_ORIGIN + VISION_POSITION_ESTIMATE), ``odometry`` (ODOMETRY 20/12) or ``none``.
    ``satellites_visible``: there are none; ArduPilot's EKF3 refuses a GPS with < 6, so a healthy
    fix claims ``satellites_visible`` (>= 6) and a lost one 0."""

    connection: str = "udpout:127.0.0.1:14550"
    source_system: int = 2
    source_component: int = 191
    target_system: int = 2
    target_component: int = 1
    mode: str = "gps_input"
    rate_hz: float = 10.0
    satellites_visible: int = 10
    heartbeat_timeout_s: float = 3.0
    gps_id: int = 0
    """GPS_INPUT.gps_id: 0 when scenefix is the autopilot's GPS1 (GPS1_TYPE = 14), 1 when GPS2
    (GPS2_TYPE = 14); ArduPilot drops a GPS_INPUT whose gps_id is not a GPS of type 14."""
    signing_key_file: str = ""
    """MAVLink 2 signing towards the autopilot (its key file, 0600; ``scenefix-ground keygen FILE``);
    empty = unsigned (ArduPilot accepts unsigned messages until a key is set on its side)."""

    def __post_init__(self) -> None:
        if not self.connection:
            raise ValueError("connection must not be empty")
        signing_key_file(self.signing_key_file)
        mavlink_ids("our ids", self.source_system, self.source_component)
        mavlink_ids("autopilot ids", self.target_system, self.target_component)
        one_of("mode", self.mode, ("gps_input", "vision", "odometry", "none"))
        if not 5.0 <= self.rate_hz <= 50.0:
            raise ValueError(f"rate_hz must be 5..50 (ArduPilot marks GPS_INPUT unhealthy after ~215 ms), "
                             f"got {self.rate_hz}")
        if not 6 <= self.satellites_visible <= 255:
            raise ValueError("satellites_visible must be >= 6 (EKF3 alignment check)")
        if self.gps_id not in (0, 1):
            raise ValueError(f"gps_id must be 0 (GPS1_TYPE = 14) or 1 (GPS2_TYPE = 14), got {self.gps_id}")
        require_positive(heartbeat_timeout_s=self.heartbeat_timeout_s)


@dataclass(frozen=True)
class PartnerConfig:
    """The UAV: its link (empty = none), the sysid whose CAMERA_TRACKING_GEO_STATUS is accepted,
    FOLLOW_TARGET rate (>= 10 Hz: the UAV's Eq. 17-18 integrate our acceleration), and how its
    cross fixes are fused (``fuse_uav_fixes``; at most every ``uav_fix_min_interval_s``; taken at
    their arrival, brought to the EKF's time with its velocity; accuracy clamped to
    [``uav_fix_min_sigma_m``, ``uav_fix_max_sigma_m``])."""

    connection: str = ""
    uav_sysid: int = 1
    follow_target_rate_hz: float = 10.0
    fuse_uav_fixes: bool = True
    fuse_uav_velocity: bool = True
    uav_fix_min_interval_s: float = 0.2
    uav_fix_min_sigma_m: float = 0.5
    uav_fix_max_sigma_m: float = 10.0
    uav_fix_correlation_s: float = 5.0
    """Averaging time of the UAV's cross-fix errors (s; :class:`shared.estimation.ins_ekf.CorrelatedStream`): each
    fix is fused with its covariance times (this / the time since the previous one): the look and
    gimbal errors of consecutive looks, smoothed by the UAV's relative filter. What lives longer (the
    UAV's own position error: on the street scenario the fixes' errors correlate 0.94 at 5 s, 0.75 at
    10 s) no number of fixes averages away: while the cross fixes position us the claimed accuracy is
    never better than one fix's (``ground.uav_fusion.UavFusion.floor_cov``). 0 = white."""
    uav_velocity_correlation_s: float = 0.8
    """The same for the cross fixes' velocity (their vel_acc: the UAV's relative filter's): measured on
    the street scenario, autocorrelation 0.73 at 0.2 s, 0.23 at 0.6 s (a 1/e time of about 0.4 s, an
    averaging time of twice that)."""
    signing_key_file: str = ""
    """MAVLink 2 signing on the vehicle-to-vehicle link (the same key file on both vehicles, 0600):
    unsigned, wrongly signed and replayed messages are then dropped and counted."""

    def __post_init__(self) -> None:
        signing_key_file(self.signing_key_file)
        if not 1 <= self.uav_sysid <= 255:
            raise ValueError("uav_sysid must be 1..255")
        if not 10.0 <= self.follow_target_rate_hz <= 50.0:
            raise ValueError("follow_target_rate_hz must be 10..50 (the UAV needs our acceleration at >= 10 Hz)")
        for name in ("uav_fix_correlation_s", "uav_velocity_correlation_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 120.0):
                raise ValueError(f"{name} must be 0..120 s (0 = white errors), got {v}")
        require_positive(uav_fix_min_interval_s=self.uav_fix_min_interval_s,
                  uav_fix_min_sigma_m=self.uav_fix_min_sigma_m, uav_fix_max_sigma_m=self.uav_fix_max_sigma_m)


@dataclass(frozen=True)
class GroundConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    partner: PartnerConfig = field(default_factory=PartnerConfig)

    config_path_keys: ClassVar[tuple[str, ...]] = (
        "camera.bag_path", "camera.scenario_dir", "camera.frames_dir", "camera.frames_timestamps",
        "scene.database", "scene.detector_model", "scene.reference_poses",
        "autopilot.signing_key_file", "partner.signing_key_file")
    """The keys that are paths: relative ones in the TOML file are taken from the file's folder
    (:func:`shared.process.config.resolve_config_paths`), those on the command line from the current one."""

    def __post_init__(self) -> None:
        if self.partner.connection and self.partner.connection == self.autopilot.connection:
            raise ValueError("partner.connection equals autopilot.connection: give the UAV its own link")
        if self.partner.uav_sysid == self.autopilot.source_system:
            raise ValueError("partner.uav_sysid must differ from our own system id")
        if self.partner.connection and self.vehicle.ground_alt_amsl_m is None:
            # FOLLOW_TARGET would carry alt = 0 m AMSL: the UAV's Eq. 16 height would be its whole
            # altitude above the sea (about 12x too long a range at 50 m above a street at 584 m)
            raise ValueError("vehicle.ground_alt_amsl_m (street level, m AMSL) is required with partner.connection: "
                             "the UAV computes its height above us from it (FOLLOW_TARGET.alt)")
        if self.ekf.depth_odometry and self.camera.source != "frames" \
                and abs(self.camera.mount_yaw_deg) > MAX_ODOMETRY_MOUNT_YAW_DEG:
            # the odometer's 1-D search assumes the camera moves along its optical axis; turned further,
            # its speeds were measured wrong by up to 4 m/s at a claimed 0.2 (tests/test_mount_yaw.py)
            raise ValueError(f"ekf.depth_odometry with camera.mount_yaw_deg = {self.camera.mount_yaw_deg:g}: the "
                             f"depth odometer measures motion along the camera's axis, which is more than "
                             f"{MAX_ODOMETRY_MOUNT_YAW_DEG:g} deg off the vehicle's: set ekf.depth_odometry = false, "
                             f"or mount the camera looking ahead (the no-side-slip constraint takes the mount yaw "
                             f"into account either way)")


def load_ground_config(path=None, overrides=()) -> GroundConfig:
    """The ground unit's configuration from a TOML file plus ``section.key=value`` overrides."""
    return load_config(GroundConfig, path, overrides)
