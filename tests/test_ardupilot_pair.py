"""Both vehicles on the real firmware at once (:mod:`sitl.ardupilot_pair`, ``scenefix-sitl ardupilot
--vehicle pair``): the parts that need no SITL binary. The run itself (two SITL processes, both scenefix
processes and two cameras in real time: about 2.5 min of wall time) is not in the suite; its measurements
are in sitl/README.md."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, geodetic_from_enu
from sitl.ardupilot_pair import PairRun, pair_ok, write_pair_truth_csv

ORIGIN = GeodeticOrigin(32.06, 118.79, 10.0)


def _track(t_s, enu_fn):
    rows = []
    for t in t_s:
        lat, lon, alt = geodetic_from_enu(np.asarray(enu_fn(t), float), ORIGIN)
        rows.append((float(t), float(lat), float(lon), float(alt)))
    return rows


def test_each_vehicle_keeps_its_own_clock_in_the_pairs_truth(tmp_path):
    """The rover's SIM_STATE on its boot clock, the copter's on its own (here 9.4 s behind): on the shared
    grid, the row at t carries the rover where it was at its time t and the copter where it was at its
    time t, as each vehicle's tlogs are stamped; the rover drives 2 m/s north, the copter 5 m/s east."""
    rover = _track(np.arange(50.0, 80.0, 0.02), lambda t: (1.0, 2.0 * (t - 50.0), 0.0))
    copter = _track(np.arange(40.6, 70.6, 0.1), lambda t: (5.0 * (t - 40.6), -8.0, 40.0))
    path = tmp_path / "truth.csv"
    write_pair_truth_csv(path, rover, copter, ORIGIN)
    rows = list(csv.DictReader(path.open()))
    t = np.array([float(r["t_s"]) for r in rows])
    # both tracks whole: from the copter's first to the rover's last (each held outside its own)
    assert t[0] == pytest.approx(40.6, abs=0.02) and t[-1] == pytest.approx(79.98, abs=0.03)
    for r in rows[::100]:
        tt = float(r["t_s"])
        assert float(r["ground_n_m"]) == pytest.approx(2.0 * (min(max(tt, 50.0), 79.98) - 50.0), abs=0.01)
        assert float(r["ground_e_m"]) == pytest.approx(1.0, abs=0.01)
        assert float(r["uav_e_m"]) == pytest.approx(5.0 * (min(tt, 70.5) - 40.6), abs=0.01)
        assert float(r["uav_u_m"]) == pytest.approx(40.0, abs=0.01)
    k = len(rows) // 2  # the ground's velocity and heading from its own track: north, 2 m/s
    assert float(rows[k]["ground_vn_mps"]) == pytest.approx(2.0, abs=0.01)
    assert float(rows[k]["ground_ve_mps"]) == pytest.approx(0.0, abs=0.01)
    assert float(rows[k]["ground_yaw_rad"]) == pytest.approx(0.0, abs=0.01) or \
        float(rows[k]["ground_yaw_rad"]) == pytest.approx(2 * math.pi, abs=0.01)
    e, n, _ = enu_from_geodetic(rover[0][1], rover[0][2], rover[0][3], ORIGIN)
    assert (float(e), float(n)) == pytest.approx((1.0, 0.0), abs=1e-6)


@pytest.mark.parametrize("bad", [dict(legs=0), dict(dwell_s=2.5), dict(track_s=0.0), dict(min_boot_s=math.nan),
                                 dict(wall_timeout_s=math.inf)])
def test_pair_settings_are_checked(bad):
    with pytest.raises(ValueError):
        PairRun(**bad)


def test_the_pairs_verdict():
    ground = {"ekf_first_accept_s": 13.9, "ekf_kept_share": 1.0, "stops_reached": 1, "stops_asked": 1}
    uav = {"uav_gps_cut": True, "gps1_first_3d_fix_s": 1.7, "ekf_kept_share": 1.0, "land_mode": False,
           "disarmed_in_rtl": True}
    assert pair_ok({"ground": ground, "uav": uav})
    assert not pair_ok({"ground": ground, "uav": {**uav, "ekf_kept_share": 0.18}})  # the copter lost ours
    assert not pair_ok({"ground": {**ground, "ekf_kept_share": 0.28}, "uav": uav})  # the rover lost ours
    assert not pair_ok({"ground": ground, "uav": {**uav, "disarmed_in_rtl": False}})  # landed elsewhere
    assert not pair_ok({"ground": ground, "uav": {**uav, "failsafe_texts": [[105.0, "EKF variance"]]}})
    assert not pair_ok({"ground": {**ground, "failsafe_texts": ["EKF failsafe"]}, "uav": uav})
    # its own GPS kept: nothing of ours to keep on the copter, the rest as before
    assert pair_ok({"ground": ground, "uav": {"uav_gps_cut": False, "gps1_first_3d_fix_s": None,
                                              "disarmed_in_rtl": True}})


@pytest.mark.parametrize("argv", [["--vehicle", "pair", "--firmware-flown"], ["--vehicle", "pair", "--truth-driven"],
                                  ["--vehicle", "pair", "--no-uav"], ["--vehicle", "copter", "--keep-uav-gps"],
                                  ["--vehicle", "rover", "--set-uav", "noise.sigma_partner_position_m=1"],
                                  ["--vehicle", "copter", "--truth-driven", "--duration-s", "10"]])
def test_the_command_refuses_what_does_not_apply(tmp_path, argv, capsys):
    from sitl.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["ardupilot", "--out", str(tmp_path / "run"), *argv])
    assert exc.value.code == 2 and "error:" in capsys.readouterr().err


def test_each_vehicles_window_stays_inside_its_own_truth():
    from sitl.ardupilot_pair import own_span

    rover = [(50.0, 0, 0, 0), (80.0, 0, 0, 0)]
    assert own_span(rover, 55.0, 120.0) == (55.0, 80.0)  # the copter landed at 120 s of its clock
    assert own_span(rover, 40.0, 60.0) == (50.0, 60.0)
    assert own_span([], 40.0, 60.0) == (40.0, 60.0)


def test_the_looks_of_a_pair_run_are_refused(tmp_path):
    import json

    from sitl.ardupilot_copter import look_errors

    (tmp_path / "run.json").write_text(json.dumps({"ardupilot": {"pair": {}, "uav": {}}, "summary": {}}))
    with pytest.raises(ValueError, match="own firmware's clock"):
        look_errors(tmp_path)


def test_how_long_the_rover_has_been_without_our_position():
    from types import SimpleNamespace

    from sitl.ardupilot_pair import lost_for

    # EKF_STATUS_REPORT flags: 831 uses a horizontal position, 167 / 37 do not
    s = SimpleNamespace(ekf=[(10.0, 831), (11.0, 831), (12.0, 167), (13.0, 37), (14.0, 167)])
    assert lost_for(s, 20.0) == pytest.approx(8.0)  # since the first report without it, 12 s
    assert lost_for(SimpleNamespace(ekf=[*s.ekf, (15.0, 831)]), 20.0) == 0.0
    assert lost_for(SimpleNamespace(ekf=[]), 20.0) == 0.0


def test_the_pairs_aerial_database_holds_the_scenes_near_the_legs_with_sizes(tmp_path):
    """``PairRun.uav_aerial``: the aerial database of the scenes within 50 m of the rover's legs (a leg past
    SC03 here), surveyed at the flight's height, with the signs' sizes the aerial ranging needs (Eq. 9-10);
    built once per folder and height, and refused with the reason when no scene is near."""
    from shared.scenedb.store import SceneDatabase
    from sitl.ardupilot_pair import AERIAL_SCENES_M, pair_aerial_database
    from sitl.assets import WorldAssets
    from sitl.render import uav_intrinsics
    from sitl.world import generate_world

    world = generate_world(0, "street")
    assets = WorldAssets(world)
    sc = next(s for s in world.scenes if s["scene_id"] == "SC03")
    e, n = (float(v) for v in sc["node_en_m"])
    legs = [[(e + 30.0, n), (e + 45.0, n)]]  # 30-45 m east of SC03's node
    intr = uav_intrinsics(1280, 720)
    db, ids = pair_aerial_database(world, assets, tmp_path, legs, 30.0, intr)
    assert "SC03" in ids
    for s in world.scenes:  # exactly the scenes near the leg
        near = min(math.hypot(px - s["node_en_m"][0], py - s["node_en_m"][1]) for px, py in legs[0])
        assert (s["scene_id"] in ids) == (near <= AERIAL_SCENES_M), (s["scene_id"], near)
    d = SceneDatabase(db)
    try:
        assert d.photos and {d.scenes[p.scene_index].scene_id for p in d.photos} <= set(ids)
        assert any(f.has_size for p in d.photos for f in p.features)
    finally:
        d.close()
    mtime = db.stat().st_mtime_ns
    assert pair_aerial_database(world, assets, tmp_path, legs, 30.0, intr)[0].stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="no scene within"):
        pair_aerial_database(world, assets, tmp_path, [[(e + 5000.0, n)]], 30.0, intr)
