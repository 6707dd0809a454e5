"""The vehicles' install without matplotlib (issue #24, install size): ``requirements/vehicle.txt`` is
pyproject's dependencies minus filterpy (installed ``--no-deps``: it declares matplotlib, its Kalman
filters never import it), and both vehicle processes start with matplotlib, torch, onnx, dask and
FAISS unimportable."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def _requirements(lines) -> set[str]:
    return {ln.split("#")[0].strip() for ln in lines if ln.split("#")[0].strip()}


def test_vehicle_requirements_are_pyprojects_dependencies_without_filterpy():
    deps = _requirements(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"])
    vehicle = _requirements((ROOT / "requirements" / "vehicle.txt").read_text().splitlines())
    filterpy = {d for d in deps if d.lower().startswith("filterpy")}
    assert len(filterpy) == 1, deps
    assert vehicle == deps - filterpy, (sorted(vehicle ^ (deps - filterpy)), "keep requirements/vehicle.txt in step")
    readme = (ROOT / "README.md").read_text()
    assert "pip install -r requirements/vehicle.txt" in readme and "--no-deps filterpy" in readme


BLOCKED = ("matplotlib", "torch", "onnx", "dask", "distributed", "faiss")


def test_both_vehicle_processes_start_without_the_training_and_plotting_libraries():
    """In a fresh interpreter where those packages cannot be imported (as after the vehicle install):
    both processes' modules import, each CLI checks its example config, the EKF runs a predict and an
    update, the detector loads its ONNX model and runs, and none of them was loaded."""
    code = textwrap.dedent(f"""
        import sys

        class NotInstalled:  # import raises ModuleNotFoundError, as when the package is not installed
            @staticmethod
            def find_spec(name, path=None, target=None):
                if name.split(".")[0] in {BLOCKED!r}:
                    raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: the vehicle install)")
                return None

        sys.meta_path.insert(0, NotInstalled)
        import numpy as np
        from companion.cli import main as companion_main
        from ground.cli import main as ground_main
        from shared.estimation.ins_ekf import InsNoise
        from shared.estimation.ground_ins import GroundInsEkf
        from shared.detector.backends import load_detector
        ekf = GroundInsEkf(InsNoise(0.05, 0.003, 0.002, 0.0001), 0.999)
        ekf.initialise((0.0, 0.0), 0.0, 1.0, 0.1, (0.0, 0.0), 1.0, 0.1, 0.01)
        assert ekf.predict(np.zeros(2), 0.0, 0.01)
        assert ekf.update_position(np.array([0.1, 0.0]), np.eye(2)).accepted
        det = load_detector()
        found = det.detect(np.zeros((480, 640, 3), np.uint8))  # onnxruntime ran the shipped model
        assert found.boxes.shape == (len(found), 4) and found.image_size == (640, 480), found
        import companion.app, ground.app, ground.scene_fix, shared.scenedb.recognise  # noqa: F401, E401
        # the example configs: the companion's would start; the ground's names this machine's missing
        # database and serial port (exit 2), after reading and checking all of it
        rc = [ground_main(["--config", "ground/ground.example.toml", "--check-config"]),
              companion_main(["--config", "companion/uav.example.toml", "--check-config"])]
        assert rc == [2, 0], rc
        # the finder refuses the blocked imports above; this catches one that came in another way
        # (already imported before the finder was put first, or loaded by a C extension)
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r})
        assert not loaded, loaded
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
