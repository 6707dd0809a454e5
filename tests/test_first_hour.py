"""Issue #24, a new user's first hour: start-up checks (files, connection strings) with one-line
errors, SIGTERM handled like Ctrl-C only when run as a program, negative option values, one
``-v`` / ``-q`` / ``--version`` convention, and product processes that start without torch."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import typing
from pathlib import Path

import pytest

from shared.process.cli_common import (
    add_verbose_to_subcommands,
    negative_values,
    sigterm_as_interrupt,
    stop_on_signals,
)
from shared.process.preflight import check_connection, check_file

ROOT = Path(__file__).resolve().parents[1]


# --- connection strings and files ------------------------------------------------------------------
@pytest.mark.parametrize("text", ["udpin:0.0.0.0:14550", "udp:127.0.0.1:14550", "udpout:192.168.1.10:14550",
                                  "tcp:127.0.0.1:5760", "tcpin:0.0.0.0:5760", "udpbcast:192.168.1.255:14550"])
def test_good_connection_strings_pass(text):
    assert check_connection("autopilot.connection", text) is None


@pytest.mark.parametrize("text", ["blah://nonsense", "udpout:host", "tcp:127.0.0.1:99999", "udpout::14550",
                                  "/dev/ttyACM0,fast", ""])
def test_bad_connection_strings_name_the_key_and_the_accepted_forms(text):
    why = check_connection("autopilot.connection", text)
    assert why.startswith("autopilot.connection = ")
    if "baud" not in why:
        assert "accepted forms: udpin:HOST:PORT" in why and "/dev/SERIAL,BAUD" in why


def test_serial_needs_pyserial_and_an_existing_device():
    import serial  # noqa: F401 - a dependency now (pymavlink opens serial ports with it)

    why = check_connection("autopilot.connection", "/dev/ttyNOPE0,921600")
    assert why == "autopilot.connection = '/dev/ttyNOPE0,921600': serial device /dev/ttyNOPE0 does not exist"
    assert check_connection("gimbal.mavsdk_connection", "udpout://127.0.0.1:14540", mavsdk=True) is None
    assert "accepted forms: udp://" in check_connection("gimbal.mavsdk_connection", "udpout:1.2.3.4:5", mavsdk=True)


def test_missing_files_are_one_line_naming_key_and_path(tmp_path):
    assert check_file("scene.database", "") is None
    assert check_file("scene.database", str(tmp_path), label="scene database").startswith(
        f"scene database {tmp_path} is not a file")
    why = check_file("scene.database", "nope.sqlite", label="scene database")
    assert why.startswith("scene database not found: nope.sqlite (scene.database; a relative path is taken from")


def test_ground_check_config_fails_for_missing_files_and_bad_connections(tmp_path, capsys):
    from ground.cli import main

    cfg = tmp_path / "ground.toml"
    cfg.write_text(textwrap.dedent(f"""
        [camera]
        source = "bag"
        bag_path = "{tmp_path / 'drive.bag'}"
        [scene]
        database = "{tmp_path / 'scenes.sqlite'}"
        reference_poses = "{tmp_path / 'survey.csv'}"
        [autopilot]
        connection = "blah://nonsense"
        """))
    assert main(["--config", str(cfg), "--check-config"]) == 2
    err = capsys.readouterr().err
    assert "4 problems" in err and "Traceback" not in err
    for words in ("scene database not found", "reference poses (survey CSV) not found",
                  "RealSense recording not found", "autopilot.connection = 'blah://nonsense'"):
        assert words in err
    # the same checks stop the process itself, before anything is opened
    assert main(["--config", str(cfg)]) == 2
    assert "RealSense recording not found" in capsys.readouterr().err
    for name in ("drive.bag", "scenes.sqlite", "survey.csv"):
        (tmp_path / name).write_bytes(b"")
    assert main(["--config", str(cfg), "--check-config", "--set", 'autopilot.connection="tcp:127.0.0.1:5760"']) == 0


def test_companion_check_config_checks_the_aerial_database_and_connections(tmp_path, capsys):
    from companion.cli import main

    cfg = tmp_path / "uav.toml"
    cfg.write_text('[autopilot]\nconnection = "udpin:0.0.0.0:14550"\n[aerial]\nenabled = true\n'
                   f'database = "{tmp_path / "aerial.sqlite"}"\n')
    assert main(["--config", str(cfg), "--check-config"]) == 2
    assert "aerial scene database not found" in capsys.readouterr().err
    assert main(["--config", str(cfg), "--check-config", "--set", "aerial.enabled=false",
                 "--set", 'autopilot.connection="udpin:0.0.0.0"']) == 2
    assert "expected HOST:PORT" in capsys.readouterr().err
    assert main(["--config", str(cfg), "--check-config", "--set", "aerial.enabled=false"]) == 0


# --- command-line conventions -----------------------------------------------------------------------
def test_negative_numbers_as_option_values(capsys):
    from ground.cli import main

    assert negative_values(["--feature", "-35.36,149.16", "--json", "-v"]) == ["--feature=-35.36,149.16", "--json",
                                                                               "-v"]
    assert main(["centroid", "--feature", "-35.36,149.16", "--feature", "-35.37,149.17", "--json"]) == 0
    assert '"scene_lat_deg": -35.36' in capsys.readouterr().out


def test_verbose_quiet_after_the_subcommand_and_version(capsys):
    from companion.cli import build_parser
    from shared.scenedb.cli import _parser

    p = add_verbose_to_subcommands(build_parser())
    assert p.parse_args(["geolocate", "-v", "--uav-lat-deg", "1", "--uav-lon-deg", "2", "--uav-alt-m", "3",
                         "--ground-alt-m", "0", "--gimbal-yaw-deg", "0", "--gimbal-pitch-deg", "-45"]).verbose == 1
    assert p.parse_args(["-q", "run", "--config", "x"]).quiet_log == 1
    assert add_verbose_to_subcommands(_parser()).parse_args(["info", "db", "-vv"]).verbose == 2
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("scenefix-companion 0.")


# --- signals ----------------------------------------------------------------------------------------
def test_no_handler_is_left_installed_when_called_as_a_library(tmp_path):
    from shared.scenedb.cli import main

    before = signal.getsignal(signal.SIGTERM)
    main(["info", str(tmp_path / "none.sqlite")])
    assert signal.getsignal(signal.SIGTERM) is before
    with sigterm_as_interrupt(enabled=False):
        assert signal.getsignal(signal.SIGTERM) is before
    with sigterm_as_interrupt():
        assert signal.getsignal(signal.SIGTERM) is not before
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs in the main thread, here
            for _ in range(1000):
                pass
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_signal_stops_a_running_loop_without_raising_into_it():
    """``scenefix-companion`` / ``scenefix-ground`` run: SIGTERM or Ctrl-C calls the app's stop from a
    watcher thread; the main thread, inside ``Event.wait`` when it comes, sees no exception (raised
    there, one left the Event's lock released twice in CI: ``RuntimeError: release unlocked lock``,
    exit 1) and leaves its loop as after its duration; a second signal still forces a stop."""
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    for sig in (signal.SIGTERM, signal.SIGINT):
        stopped = threading.Event()
        calls = []
        threading.Timer(0.2, os.kill, (os.getpid(), sig)).start()
        with stop_on_signals(lambda calls=calls, stopped=stopped: (calls.append(1), stopped.set())):
            waits = 0
            while not stopped.wait(0.0005):  # the loop's own wait, as the apps' 5 ms one
                waits += 1
                assert waits < 20000, "the signal never stopped the loop"
            with pytest.raises(KeyboardInterrupt):  # the second one: forced
                os.kill(os.getpid(), sig)
                for _ in range(100000):
                    pass
        assert calls == [1]
    assert {sig: signal.getsignal(sig) for sig in before} == before
    with stop_on_signals(lambda: None, enabled=False):
        assert signal.getsignal(signal.SIGTERM) is before[signal.SIGTERM]


def test_product_processes_import_without_torch_onnx_matplotlib():
    """A Raspberry Pi installs without the [train] and [report] extras: the processes must start."""
    code = textwrap.dedent("""
        import sys

        class Blocker:  # as if not installed
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "onnx", "matplotlib"):
                    raise ModuleNotFoundError(f"No module named {name!r} (blocked)")

        sys.meta_path.insert(0, Blocker())
        import companion.app, companion.cli, ground.app, ground.cli, shared.scenedb.cli  # noqa
        import shared.detector.backends, shared.detector.cli  # noqa
        from shared.detector.backends import load_detector
        load_detector(None)  # the shipped ONNX model through onnxruntime
        for p in (companion.cli.build_parser(), ground.cli.build_parser()):
            p.format_help()
        print("ok")
        """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


# --- recordings: no retrying for ever, a clear end -------------------------------------------------
class _EndedRecording:
    def __init__(self, exc):
        self.exc, self.reads = exc, 0

    def read(self, timeout_s):
        self.reads += 1
        raise self.exc

    def close(self):
        pass


def test_reconnecting_camera_does_not_retry_a_final_error():
    from ground.camera import CameraUnavailable, EndOfRecording, FinalCameraError
    from ground.sources import ReconnectingCamera

    def missing():
        raise FinalCameraError("RealSense recording not found: /nope.bag")

    with pytest.raises(FinalCameraError, match="not found"):
        ReconnectingCamera(missing, lambda: 0.0).read(0.0)
    cam = ReconnectingCamera(lambda: _EndedRecording(EndOfRecording("end of recording x.bag")), lambda: 0.0)
    with pytest.raises(EndOfRecording):
        cam.read(0.0)

    def flaky():
        raise CameraUnavailable("unplugged")

    cam = ReconnectingCamera(flaky, lambda: 0.0)
    assert cam.read(0.0) is None and cam.failed_opens == 1  # an ordinary outage is still retried


def _ground_app(camera):
    from ground.app import GroundApp
    from ground.config import load_ground_config

    cfg = load_ground_config(None, ['camera.source="external"', 'autopilot.connection="udpout:127.0.0.1:9"',
                                    'partner.connection=""'])
    return GroundApp(cfg, camera=camera)


def test_ground_process_stops_at_the_end_of_a_recording():
    from ground.camera import EndOfRecording

    app = _ground_app(_EndedRecording(EndOfRecording("end of recording drive.bag")))
    try:
        app.run(duration_s=600.0)  # returns at the end of the recording, not after 600 s
    finally:
        app.close()
    assert app.ended == "end of recording drive.bag"


def test_ground_process_fails_on_a_missing_recording():
    from ground.camera import FinalCameraError

    app = _ground_app(_EndedRecording(FinalCameraError("RealSense recording not found: /nope.bag")))
    try:
        with pytest.raises(FinalCameraError, match="not found"):
            app.run(duration_s=600.0)
    finally:
        app.close()
    assert app.ended is None


class _Frames:
    """A camera that always has a (tiny, blank) frame."""

    def __init__(self):
        self.t = 0.0

    def read(self, timeout_s):
        import numpy as np

        from ground.camera import Frame

        time.sleep(0.01)
        self.t += 0.01
        return Frame(self.t, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), 0.001, None, ())

    def close(self):
        pass


@pytest.mark.parametrize("thread", ["vision", "scene"])
def test_a_worker_thread_that_dies_of_a_defect_stops_the_ground_process(caplog, thread):
    """Found in a firmware-flown rover run (2026-12-22) when a study script wrapped the odometer's fusion
    with an old signature: the TypeError killed the vision thread, the process went on (its output loop
    publishing a state no frame moved any more) and looked alive to its service. Now :meth:`GroundApp.run`
    stops and raises it, logged critical with the thread's name (a camera's own errors stay outages:
    :class:`ground.sources.ReconnectingCamera`); without it the run would go on to its 600 s."""
    import logging

    app = _ground_app(_Frames())
    defect = TypeError("add() takes from 4 to 6 positional arguments but 7 were given")

    def broken(*_args, **_kw):
        raise defect

    if thread == "vision":
        app.process_frame = broken
    else:  # the real vision thread hands every frame to the scene thread, whose stage is broken
        app.fixer = object()
        app._scene_fix = broken
    t0 = time.monotonic()
    try:
        with caplog.at_level(logging.CRITICAL, logger="ground.app"), pytest.raises(TypeError, match="positional"):
            app.run(duration_s=600.0)
    finally:
        app.close()
    assert time.monotonic() - t0 < 60.0
    assert any(r.levelno == logging.CRITICAL and f"{thread} thread failed" in r.getMessage() for r in caplog.records)


def test_ctrl_c_during_the_demo_is_one_line_not_a_traceback(tmp_path):
    """SIGINT while the demo generates its scenario: 'interrupted', exit 130, no traceback."""
    cmd = [sys.executable, "-m", "sitl", "demo", "--out", str(tmp_path / "run"), "--duration-s", "20"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        for _ in range(200):  # the geometry tables come first: then the closed loop starts
            line = proc.stdout.readline()
            if not line or "Eq. 16" in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "scenefix-sitl demo: interrupted" in err


# --- log levels: normal events are INFO, the configuration dump DEBUG --------------------------------
def test_a_role_change_is_info_not_a_warning(caplog):
    import logging

    from companion.positions import GROUND_POSITIONS_UAV, RoleSelector

    roles = RoleSelector("auto", lost_s=1.0, back_s=5.0)
    with caplog.at_level(logging.DEBUG, logger="companion.positions"):
        roles.update(0.0, False, "own GPS lost")
        assert roles.update(1.5, False, "own GPS lost") == GROUND_POSITIONS_UAV
    switch = [r for r in caplog.records if "role:" in r.getMessage()]
    assert switch and all(r.levelno == logging.INFO for r in switch)


def test_a_clean_companion_start_logs_no_warning_and_the_config_only_at_debug(caplog):
    import logging

    from companion.app import CompanionApp
    from companion.config import load_companion_config

    cfg = load_companion_config(None, ['autopilot.connection="udpout:127.0.0.1:9"', 'camera.source="none"'])
    with caplog.at_level(logging.DEBUG):
        app = CompanionApp(cfg)
        app.close()
    dump = [r for r in caplog.records if r.getMessage().startswith("config: ")]
    assert len(dump) > 20 and all(r.levelno == logging.DEBUG for r in dump)
    assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


# --- --help is fast: no heavy import before a command runs ------------------------------------------
def test_help_imports_no_heavy_library():
    code = textwrap.dedent("""
        import sys
        import companion.cli, ground.cli, shared.scenedb.cli, sitl.cli, shared.detector.cli
        for p in (companion.cli.build_parser(), ground.cli.build_parser(), shared.scenedb.cli._parser(),
                  sitl.cli.build_parser(), shared.detector.cli.build_parser()):
            p.format_help()
        heavy = ("numpy", "cv2", "scipy", "torch", "onnxruntime", "matplotlib", "pymavlink", "sqlite3")
        print(sorted(m for m in heavy if m in sys.modules))
        """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr[-2000:])


def test_help_defaults_agree_with_the_configs():
    from shared.detector import cli as detector_cli
    from shared.detector.data import AugmentConfig
    from shared.scenedb import cli as db_cli
    from shared.scenedb.features import FeatureConfig
    from shared.scenedb.recognise import RecogniserConfig

    assert db_cli.DEFAULT_MAX_KEYPOINTS == FeatureConfig.max_keypoints
    assert db_cli.DEFAULT_TOP_K == RecogniserConfig.shortlist_k
    assert detector_cli.DEFAULT_MIN_VISIBLE == AugmentConfig.min_visible


def test_degrees_in_degrees_out(capsys):
    from companion.cli import main as companion_main
    from ground.cli import main as ground_main

    args = ["geolocate", "--uav-lat-deg", "-35.36", "--uav-lon-deg", "149.16", "--uav-alt-m", "634",
            "--ground-alt-m", "584", "--gimbal-yaw-deg", "90", "--gimbal-pitch-deg"]
    with pytest.raises(SystemExit):
        companion_main([*args, "-100"])
    assert "argument --gimbal-pitch-deg: must be within [-90, 90] degrees, got -100" in capsys.readouterr().err
    assert companion_main([*args, "-45", "--json"]) == 0
    with pytest.raises(SystemExit):
        ground_main(["fix", "--landmark-lat-deg", "100", "--landmark-lon-deg", "1", "--range-m", "5",
                     "--heading-deg", "0"])
    assert "argument --landmark-lat-deg: must be within [-90, 90] degrees, got 100" in capsys.readouterr().err


# --- systemd units ------------------------------------------------------------------------------------
@pytest.mark.parametrize("module,program", [("companion.cli", "scenefix-companion"), ("ground.cli", "scenefix-ground")])
def test_install_service_writes_the_unit_for_this_machine(module, program, tmp_path, capsys):
    import importlib

    main = importlib.import_module(module).main
    cfg = tmp_path / "etc" / "x.toml"
    assert main(["install-service", "--config", str(cfg), "--user", "nobody-here-42", "--workdir",
                 str(tmp_path / "var"), "--dest", str(tmp_path)]) == 0
    unit = (tmp_path / f"{program}.service").read_text()
    out = capsys.readouterr().out
    assert f"ExecStart={Path(sys.executable).parent.absolute() / program} --config {cfg}" in unit
    assert "User=nobody-here-42" in unit and f"WorkingDirectory={tmp_path / 'var'}" in unit
    assert "[Install]" in unit and "Restart=on-failure" in unit and "/opt/scenefix" not in unit
    assert "no user 'nobody-here-42' yet" in out and "no config" in out and "systemctl enable --now" in out


def test_scenefix_db_info_takes_db_as_everywhere_else(tmp_path, capsys):
    from shared.scenedb.cli import main

    assert main(["info", "--db", str(tmp_path / "none.sqlite")]) == 1
    assert "none.sqlite" in capsys.readouterr().err
    assert main(["info"]) == 2 and "give the database once" in capsys.readouterr().err


def test_the_ground_configuration_dump_is_debug(caplog):
    import logging

    with caplog.at_level(logging.DEBUG):
        app = _ground_app(_EndedRecording(RuntimeError("unused")))
        app.close()
    dump = [r for r in caplog.records if r.getMessage().startswith("config: ")]
    assert len(dump) > 20 and all(r.levelno == logging.DEBUG for r in dump)


# --- paths in a config file ---------------------------------------------------------------------------
def test_relative_paths_in_a_ground_config_are_taken_from_its_folder(tmp_path, monkeypatch, capsys):
    """A config and its files moved together work from any current folder (a service's
    WorkingDirectory, a shell elsewhere); absolute paths are kept; command-line paths stay as given."""
    from ground.cli import main
    from ground.config import load_ground_config
    from shared.mavlink.signing import generate_key

    site = tmp_path / "site"
    (site / "survey").mkdir(parents=True)
    (tmp_path / "rec").mkdir()
    for name in ("scenes.sqlite", "survey/manifest.csv", "../rec/drive.bag"):
        (site / name).write_bytes(b"")
    generate_key(site / "partner.key")
    model = tmp_path / "abs_model.onnx"
    model.write_bytes(b"")
    cfg = site / "ground.toml"
    cfg.write_text(textwrap.dedent(f"""
        [camera]
        source = "bag"
        bag_path = "../rec/drive.bag"
        [scene]
        database = "scenes.sqlite"
        reference_poses = "survey/manifest.csv"
        detector_model = "{model}"
        [vehicle]
        ground_alt_amsl_m = 584.0
        [autopilot]
        connection = "tcp:127.0.0.1:5760"
        [partner]
        connection = "udpout:127.0.0.1:14551"
        signing_key_file = "partner.key"
        """))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    loaded = load_ground_config(os.path.relpath(cfg, elsewhere))  # the config itself named relative to the cwd
    assert loaded.scene.database == str(site / "scenes.sqlite")
    assert loaded.scene.reference_poses == str(site / "survey" / "manifest.csv")
    assert loaded.camera.bag_path == str(tmp_path / "rec" / "drive.bag")  # ".." normalised
    assert loaded.partner.signing_key_file == str(site / "partner.key")  # checked (0600) at load, found
    assert loaded.scene.detector_model == str(model) and loaded.autopilot.signing_key_file == ""
    assert main(["--config", str(cfg), "--check-config"]) == 0
    assert f"scene.database = '{site / 'scenes.sqlite'}'" in capsys.readouterr().out
    # on the command line a path is the user's, from the current folder
    over = load_ground_config(cfg, ['scene.database="here.sqlite"'])
    assert over.scene.database == "here.sqlite" and over.scene.reference_poses == str(site / "survey" / "manifest.csv")
    assert main(["--config", str(cfg), "--check-config", "--set", 'scene.database="here.sqlite"']) == 2
    assert f"scene database not found: here.sqlite (scene.database; a relative path is taken from the current " \
           f"folder, {elsewhere})" in capsys.readouterr().err
    # a missing file named relative in the config is reported where it was looked for
    cfg.write_text(cfg.read_text().replace('"scenes.sqlite"', '"gone.sqlite"'))
    assert main(["--config", str(cfg), "--check-config"]) == 2
    assert f"scene database not found: {site / 'gone.sqlite'} (scene.database)" in capsys.readouterr().err


def test_relative_paths_in_a_companion_config_are_taken_from_its_folder(tmp_path, monkeypatch):
    from companion.config import load_companion_config

    site = tmp_path / "uav"
    site.mkdir()
    (site / "aerial.sqlite").write_bytes(b"")
    cfg = site / "uav.toml"
    body = ('[camera]\nsource = "{src}"\n[aerial]\nenabled = true\ndatabase = "aerial.sqlite"\n'
            '[tracker]\ndetector_model = "models/car.onnx"\n')
    monkeypatch.chdir(tmp_path)
    cfg.write_text(body.format(src="flight.mp4"))
    loaded = load_companion_config(cfg)
    assert loaded.aerial.database == str(site / "aerial.sqlite")
    assert loaded.tracker.detector_model == str(site / "models" / "car.onnx")
    assert loaded.camera.source == str(site / "flight.mp4")  # a video file
    for src in ("0", "none", "rtsp://10.0.0.2/live", "v4l2src ! videoconvert ! appsink", "/dev/video0",
                "/data/flight.mp4"):  # device index, keyword, URL, pipeline, device, absolute: as written
        cfg.write_text(body.format(src=src))
        assert load_companion_config(cfg).camera.source == src



def test_companion_check_config_names_a_missing_file_where_it_was_looked_for(tmp_path, monkeypatch, capsys):
    from companion.cli import main

    site = tmp_path / "uav"
    site.mkdir()
    (site / "uav.toml").write_text('[camera]\nsource = "none"\n[aerial]\nenabled = true\ndatabase = "aerial.sqlite"\n')
    monkeypatch.chdir(tmp_path)
    assert main(["--config", "uav/uav.toml", "--check-config"]) == 2
    assert f"aerial scene database not found: {site / 'aerial.sqlite'} (aerial.database)" in capsys.readouterr().err
    (site / "aerial.sqlite").write_bytes(b"")
    assert main(["--config", "uav/uav.toml", "--check-config"]) == 0


def test_every_path_key_of_both_configs_is_resolved_and_names_a_real_field():
    """A new path key (..._file, ..._dir, ..._path, database, model, poses) must be in
    config_path_keys, or a relative value would silently be taken from the current folder."""
    from companion.config import CompanionConfig
    from ground.config import GroundConfig
    from shared.process.config import resolve_config_paths

    def str_keys(root):
        for f in dataclasses.fields(root):
            sub = typing.get_type_hints(root)[f.name]
            for g in dataclasses.fields(sub):
                if typing.get_type_hints(sub)[g.name] is str:
                    yield f"{f.name}.{g.name}"

    for root in (GroundConfig, CompanionConfig):
        listed = {e if isinstance(e, str) else e[0] for e in root.config_path_keys}
        pathlike = {k for k in str_keys(root)
                    if k.endswith(("_file", "_dir", "_path", "database", "_model", "_poses", "_timestamps"))}
        assert pathlike and pathlike <= listed, pathlike - listed
        assert listed <= set(str_keys(root)) | {"camera.source"}
    with pytest.raises(TypeError, match="sub.n is not a str field"):
        resolve_config_paths(_BadPathKeys, {}, Path("."))


@dataclasses.dataclass(frozen=True)
class _Sub:
    path: str = ""
    n: int = 0


@dataclasses.dataclass(frozen=True)
class _BadPathKeys:
    sub: _Sub = dataclasses.field(default_factory=_Sub)
    config_path_keys: typing.ClassVar[tuple] = ("sub.n",)


# --- one convention for every command ------------------------------------------------------------------
_CLIS = [("ground.cli", "build_parser", "scenefix-ground"), ("companion.cli", "build_parser", "scenefix-companion"),
         ("sitl.cli", "build_parser", "scenefix-sitl"), ("shared.scenedb.cli", "_parser", "scenefix-db"),
         ("shared.detector.cli", "build_parser", "scenefix-detector")]


@pytest.mark.parametrize("module,factory,prog", _CLIS)
def test_every_command_follows_one_convention(module, factory, prog, capsys):
    """-v / -q after every subcommand, --version, and every --out may be a folder: a command writing
    several files says it is one (DIR), one writing a single file (NAME.ext) says "a folder (the file
    is then ... in it), or the file itself"; the top-level --help states the convention."""
    import argparse
    import importlib

    from shared.process.cli_common import CONVENTIONS

    mod = importlib.import_module(module)
    with pytest.raises(SystemExit) as exc:
        mod.main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith(f"{prog} 0.")
    with pytest.raises(SystemExit):
        mod.main(["--help"])
    # whitespace aside: argparse wraps lines, also after a hyphen (scenefix-|sitl)
    assert "".join(CONVENTIONS.split()) in "".join(capsys.readouterr().out.split())
    top = add_verbose_to_subcommands(getattr(mod, factory)())
    subs = {name: p for a in top._actions if isinstance(a, argparse._SubParsersAction) for name, p in a.choices.items()}
    assert subs
    outs = 0
    for name, p in [("", top), *subs.items()]:
        opts = {s: a for a in p._actions for s in a.option_strings}
        assert {"-v", "-q"} <= set(opts), f"{prog} {name}"
        assert opts["-v"].dest == "verbose"
        if "--out" in opts:
            outs += 1
            meta, words = opts["--out"].metavar or "", " ".join((opts["--out"].help or "").split())
            folder = "DIR" in meta
            assert folder or meta.rsplit(".", 1)[-1] in ("sqlite", "pt", "onnx"), f"{prog} {name} --out {meta!r}"
            assert "folder" in words, f"{prog} {name} --out: {words!r}"
            if not folder:
                assert "a folder (the file is then " in words and ", or the file itself" in words, words
    assert outs or prog == "scenefix-companion"


def test_minus_q_after_a_subcommand_quiets_its_progress(tmp_path):
    """-q means warnings only and no progress lines, wherever it is given (the scenario's own -q was
    progress only, the top-level one log only: each left half of the output)."""
    for i, argv in enumerate((["-q", "scenario"], ["scenario", "-q"], ["scenario"])):
        r = subprocess.run([sys.executable, "-m", "sitl", *argv, "--out", str(tmp_path / f"sc{i}"), "--duration-s",
                            "2", "--ground-fps", "1", "--uav-fps", "1", "--no-survey"],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        if "-q" in argv:
            assert r.stderr.strip() == "", (argv, r.stderr)
        else:
            assert "ground frames" in r.stderr and "scenario written" in r.stderr


def test_out_file_a_folder_gets_the_default_name(tmp_path, monkeypatch):
    """Where a command writes one file, --out may be the file or a folder: an existing one, or a
    name ending in '/' (created later, with the file), gets the file's default name inside it."""
    from shared.process.cli_common import out_file

    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()
    assert out_file("models", "signs.pt") == Path("models") / "signs.pt"  # an existing folder
    assert out_file(str(tmp_path / "models"), "signs.pt") == tmp_path / "models" / "signs.pt"
    assert out_file("new/", "signs.pt") == Path("new") / "signs.pt"  # not there yet, but a folder by its '/'
    assert out_file("new/mine.pt", "signs.pt") == Path("new") / "mine.pt"  # the file itself
    assert out_file("mine", "signs.pt") == Path("mine")  # no such folder, no '/': a file without a suffix
    assert not (tmp_path / "new").exists()  # nothing is created by the resolution


def test_detector_commands_take_a_folder_for_out(tmp_path, monkeypatch, capsys):
    """train, calibrate and export write one file each: --out DIR/ puts it there under its default
    name (train: signs.pt, calibrate: the --model file's name, export: the model's stem + .onnx)."""
    import types

    import shared.detector.data as data
    import shared.detector.export as export
    import shared.detector.train as train
    from shared.detector.cli import main

    got = {}

    def fake_train(cfg, resume=False):
        got["train"] = cfg.out
        return types.SimpleNamespace(best_metrics={"map50": 0.0, "map50_95": 0.0, "f1": 0.0}, best_epoch=0,
                                     out=cfg.out, params=1, wall_s=0.0)

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(train, "calibrate_checkpoint", lambda path, samples, out, *a, **k: got.setdefault("cal", out)
                        and {})
    monkeypatch.setattr(data, "load_data_yaml", lambda p: None)
    monkeypatch.setattr(data, "load_split", lambda spec, split: [])
    monkeypatch.setattr(data, "check_images", lambda samples: None)
    meta = types.SimpleNamespace(input_size=(640, 480), class_names=("a",))
    monkeypatch.setattr(export, "export_onnx", lambda model, out: (got.setdefault("export", Path(out)), meta, 0.0))
    (tmp_path / "runs").mkdir()
    assert main(["train", "--data", "d.yaml", "--out", str(tmp_path / "runs"), "--no-progress"]) == 0
    assert got["train"] == str(tmp_path / "runs" / "signs.pt")
    assert main(["calibrate", "--model", "old/mine.pt", "--data", "d.yaml", "--out", f"{tmp_path}/cal/"]) == 0
    assert got["cal"] == str(tmp_path / "cal" / "mine.pt")
    assert main(["export", "--model", "old/mine.pt", "--out", str(tmp_path / "runs")]) == 0
    assert got["export"] == tmp_path / "runs" / "mine.onnx"
    got.clear()
    assert main(["train", "--data", "d.yaml", "--out", str(tmp_path / "x.pt"), "--no-progress"]) == 0
    assert main(["export", "--model", "m.pt", "--out", str(tmp_path / "y.onnx")]) == 0
    assert got == {"train": str(tmp_path / "x.pt"), "export": tmp_path / "y.onnx"}  # a file stays that file


def test_replay_record_takes_a_folder(tmp_path, monkeypatch, capsys):
    import types

    import sitl.replay as replay
    from sitl.cli import main

    got = []
    monkeypatch.setattr(replay, "run_replay", lambda log, to, record, **kw: got.append(record)
                        or types.SimpleNamespace(format=lambda: "ok"))
    assert main(["replay", "flight.tlog", "--to", "companion", "--record", f"{tmp_path}/out/"]) == 0
    assert got == [str(tmp_path / "out" / "flight.companion.tlog")] and (tmp_path / "out").is_dir()


def test_ground_takes_db_with_a_config_too(tmp_path, monkeypatch, capsys):
    """--db names the scene database wherever one is given: with --config (and --scenario) as with
    --frames, instead of scene.database, from the current folder."""
    from ground.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "scenes.sqlite").write_bytes(b"")
    (tmp_path / "cfg" / "ground.toml").write_text('[scene]\ndatabase = "scenes.sqlite"\n'
                                                  '[camera]\nsource = "external"\n')
    assert main(["--config", "cfg/ground.toml", "--check-config"]) == 0
    assert f"scene.database = '{tmp_path / 'cfg' / 'scenes.sqlite'}'" in capsys.readouterr().out
    assert main(["--config", "cfg/ground.toml", "--db", "other.sqlite", "--check-config"]) == 2
    out, err = capsys.readouterr()
    assert "scene.database = 'other.sqlite'" in out
    assert f"scene database not found: other.sqlite (scene.database; a relative path is taken from the current " \
           f"folder, {tmp_path})" in err
