"""Record the real ArduPilot 4.7 SITL firmware taking a hand-made GPS_INPUT stream (what
``tests/test_fake_firmware_vs_sitl.py`` compares the fake autopilots with), with
:func:`sitl.ardupilot.run_gps_input_probe`: the vehicle standing still at the SITL test field (JSON
physics, lock-step), the stream on serial 1, the firmware's EKF_STATUS_REPORT (10 Hz), GPS_RAW_INT
(5 Hz), GLOBAL_POSITION_INT and STATUSTEXT on serial 0, all in one tlog on the scenario epoch +
physics time since boot; gzip-compressed, with a ``.json`` summary beside it (phases, wall time,
what the firmware streams unasked on serial 1).

- ``ardupilot47_gps_input_rules_rover.tlog.gz``: ArduRover, :data:`sitl.ardupilot.RULES_PROBE`
- ``ardupilot47_gps_input_cold_rover.tlog.gz``: ArduRover, ``COLD_BOOT_PROBE``
- ``ardupilot47_gps_input_rules_copter.tlog.gz``: ArduCopter, ``RULES_PROBE``
- ``ardupilot47_gps_input_extnav_rover.tlog.gz``: ArduRover, ``COLD_BOOT_PROBE`` with ``EK3_SRC1_POSXY 6``,
  ``EK3_SRC1_VELXY 0`` (external navigation as the position source: GPS_INPUT sets the origin, is never used)

About 45 s of wall time in all; needs the binaries (``../shared/tools/ardupilot-sitl/bin`` or
``$SCENEFIX_ARDUPILOT_BIN``). The firmware's own noise makes a new recording differ by a report or
two (0.1 s), not in what the tests check.

    .venv/bin/python tests/data/make_ardupilot_rules_recordings.py [NAME ...]
"""

from __future__ import annotations

import gzip
import json
import shutil
import tempfile
from pathlib import Path

from sitl.ardupilot import COLD_BOOT_PROBE, RULES_PROBE, run_gps_input_probe

HERE = Path(__file__).resolve().parent
RECORDINGS = {"ardupilot47_gps_input_rules_rover": ("rover", RULES_PROBE, None),
              "ardupilot47_gps_input_cold_rover": ("rover", COLD_BOOT_PROBE, None),
              "ardupilot47_gps_input_rules_copter": ("copter", RULES_PROBE, None),
              "ardupilot47_gps_input_extnav_rover": ("rover", COLD_BOOT_PROBE, {"EK3_SRC1_POSXY": 6,
                                                                                 "EK3_SRC1_VELXY": 0})}


def main(only=()) -> None:
    """All recordings, or those named in ``only`` (command line: their names)."""
    with tempfile.TemporaryDirectory() as tmp:
        for name, (vehicle, phases, params) in RECORDINGS.items():
            if only and name not in only:
                continue
            raw = Path(tmp) / f"{name}.tlog"
            summary = run_gps_input_probe(raw, phases, vehicle=vehicle, params=params)
            summary["params"] = params
            with raw.open("rb") as src, gzip.GzipFile(HERE / f"{name}.tlog.gz", "wb", mtime=0) as dst:
                shutil.copyfileobj(src, dst)
            summary.pop("binary")
            (HERE / f"{name}.json").write_text(json.dumps(summary, indent=1) + "\n")
            print(f"wrote {name}.tlog.gz ({(HERE / f'{name}.tlog.gz').stat().st_size} bytes), "
                  f"{summary['wall_s']:.1f} s wall")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
