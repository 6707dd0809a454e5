"""Console scripts explain themselves; the demo's numbers hold against its own analytic truth."""

import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli import main as companion_main
from ground.cli import main as ground_main
from sitl import geometry_demo

BIN = Path(sys.executable).parent

SCRIPTS = ["scenefix-companion", "scenefix-ground", "scenefix-sitl", "scenefix-detector"]
MODULES = ["companion", "ground", "sitl"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_console_script_help(script):
    exe = BIN / script
    if not exe.exists():
        pytest.skip(f"{script} not installed in {BIN} (run the tests through `make test`)")
    res = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "scenefix" in res.stdout and "usage:" in res.stdout


@pytest.mark.parametrize("module", MODULES)
def test_python_m_help(module):
    res = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "usage:" in res.stdout


def test_companion_geolocate_json(capsys):
    rc = companion_main(["geolocate", "--uav-lat-deg", "-35.3632621", "--uav-lon-deg", "149.1652374",
                         "--uav-alt-m", "634", "--ground-alt-m", "584", "--gimbal-yaw-deg", "450",
                         "--gimbal-pitch-deg", "-45", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    # 50 m East (yaw 450 deg normalised to 90): longitude grows, latitude stays
    assert out["target_lat_deg"] == pytest.approx(-35.3632621, abs=1e-6)
    assert (out["target_lon_deg"] - 149.1652374) * 111320 * 0.8155 == pytest.approx(50.0, abs=0.2)
    rc = companion_main(["locate-uav", "--target-lat-deg", str(out["target_lat_deg"]), "--target-lon-deg",
                         str(out["target_lon_deg"]), "--uav-alt-m", "634", "--ground-alt-m", "584",
                         "--gimbal-yaw-deg", "90", "--gimbal-pitch-deg", "-45", "--json"])
    back = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert back["uav_lat_deg"] == pytest.approx(-35.3632621, abs=1e-8)
    assert back["uav_lon_deg"] == pytest.approx(149.1652374, abs=1e-8)


def test_companion_rejects_horizon_and_nan(capsys):
    base = ["geolocate", "--uav-lat-deg", "0", "--uav-lon-deg", "0", "--uav-alt-m", "50", "--ground-alt-m",
            "0", "--gimbal-yaw-deg", "0"]
    assert companion_main(base + ["--gimbal-pitch-deg", "0"]) == 3
    assert "horizon" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        companion_main(base + ["--gimbal-pitch-deg", "nan"])
    assert exc.value.code == 2


def test_ground_fix_and_centroid(capsys):
    assert ground_main(["fix", "--landmark-lat-deg", "10", "--landmark-lon-deg", "20", "--range-m", "100",
                        "--heading-deg", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["camera_lon_deg"] == pytest.approx(20.0, abs=1e-9)
    assert (10.0 - out["camera_lat_deg"]) * 110_600 == pytest.approx(100.0, abs=0.5)  # 100 m south
    assert ground_main(["centroid", "--feature", "10,20", "--feature", "10.001,20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scene_lat_deg"] == pytest.approx(10.0005, abs=1e-7) and out["features"] == 2


def test_demo_tables():
    buf = io.StringIO()
    assert geometry_demo.run(seed=0, out=buf) == 0
    text = buf.getvalue()
    rows = re.findall(r"^\s*([\d.]+)\s+(.+?)\s+(-?[\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)\s+([\d.]+)$",
                      text, flags=re.M)
    by_method = {}
    for r in rows:
        by_method.setdefault(r[1].split(",")[0].split(" from")[0].strip(), []).append(float(r[6]))
    exact = [e for m, es in by_method.items() if m.startswith("Eq.16") for e in es]
    assert len(exact) >= 12
    # degE7 + mm quantisation only: centimetre level; 0.2 deg gimbal noise at ~50-90 m: decimetres
    assert max(by_method["Eq.16 target<-UAV"]) < 0.5
    assert max(by_method["Eq.16 UAV<-target (ground fix)"]) < 0.02
    assert max(by_method["Eq.18 propagated 2.5s"]) < 0.1
    assert min(by_method["(stale Eq.16 look"]) > 1.0
    assert max(by_method["Eq.8 exact"]) < 1e-3
    mm = float(re.search(r"max ([\d.]+) mm", text).group(1))
    assert mm < 1.0
    for expected in ("0.87", "1.16", "1.75", "3.49"):
        assert re.search(rf"^\s+\d+\s+[\d.]+\s+{re.escape(expected)}\s", text, flags=re.M), expected
