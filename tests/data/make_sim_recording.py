"""Regenerate ``sim_uav_12s.tlog`` (the small simulator recording the replay tests use) with the
project's own generator, ``sitl.scenario.write_tlogs`` (what ``scenefix-sitl scenario`` writes as
``uav.tlog``): world seed 5, 12 s, UAV at 50 m, the scenario's gimbal tracking the ground vehicle,
GPS-denied windows 3.6-6.0 s and 8.4-10.2 s. Deterministic: the same bytes every time.

    .venv/bin/python tests/data/make_sim_recording.py
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from sitl.scenario import gps_denied_windows, track_with_gimbal, write_tlogs
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

SEED, DURATION_S, ALTITUDE_M = 5, 12.0, 50.0
HERE = Path(__file__).resolve().parent


def main() -> None:
    world = generate_world(SEED, "street")
    truth = simulate_truth(world, DURATION_S, ALTITUDE_M, SEED)
    track_with_gimbal(truth)
    with tempfile.TemporaryDirectory() as tmp:
        write_tlogs(Path(tmp), truth, world, gps_denied_windows(DURATION_S), SEED)
        shutil.copyfile(Path(tmp) / "uav.tlog", HERE / "sim_uav_12s.tlog")
    print(f"wrote {HERE / 'sim_uav_12s.tlog'} ({(HERE / 'sim_uav_12s.tlog').stat().st_size} bytes)")


if __name__ == "__main__":
    main()
