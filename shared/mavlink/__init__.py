"""The MAVLink boundary: ``link`` (the only pymavlink socket), ``signing`` (MAVLink 2 signing keys),
``mavlink_decode`` (units, ranges, flags, once at the boundary), the autopilot feed's field sets
(GPS_INPUT, vision), their conformance check, gimbal commands and attitude models. May import
:mod:`shared.geometry` and :mod:`shared.process.log_once`; pymavlink only in ``link``."""
