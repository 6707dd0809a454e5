"""Issue #21 item 3: ``gimbal.model = "auto"`` (the default) asks the autopilot which attitude
model the gimbal's reports need: ArduPilot's MNT1_TYPE (1 = servo mount -> servo_joints, as
measured on ArduCopter 4.7 SITL, ``../shared/data/mavlink/ardupilot_sitl_gimbal_recordings.README.txt``),
a gimbal device answering GIMBAL_DEVICE_INFORMATION -> stabilised; a configured model wins."""

from __future__ import annotations

import logging
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from companion.config import CompanionConfig, GimbalConfig  # noqa: E402
from companion.gimbal_model_detect import GimbalModelSource  # noqa: E402
from shared.mavlink.gimbal_models import GimbalAttitudeModel  # noqa: E402


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _src(msg, sysid=1, compid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    msg.pack(mav)
    return msg


def _param(name: str, value: float, sysid=1):
    return _src(mavlink.MAVLink_param_value_message(name.encode(), value, 2, 1398, 65535), sysid)


def _device_info(compid=154):
    return _src(mavlink.MAVLink_gimbal_device_information_message(
        0, b"SIYI", b"A8 mini", b"", 1, 1, 1, 0, 0, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1, 1), 1, compid)


def _source(configured="auto"):
    sent, clock = [], _Clock()
    src = GimbalModelSource(configured, lambda name, fields: sent.append((name, fields)), clock, 1, 1, 1.5, 3)
    return src, sent, clock


def test_auto_is_the_default_and_parses():
    assert GimbalConfig().model == "auto" and CompanionConfig().gimbal.model == "auto"
    src, sent, _ = _source(GimbalConfig(model="servo_joints").model)  # configured: known at once, nothing asked
    src.start()
    assert src.known and src.model is GimbalAttitudeModel.SERVO_JOINTS and sent == []
    with pytest.raises(ValueError, match="auto"):
        GimbalConfig(model="servo")


def test_servo_mount_type_gives_servo_joints_logged_once(caplog):
    src, sent, _ = _source()
    src.start()
    assert [n for n, _ in sent] == ["PARAM_REQUEST_READ", "COMMAND_LONG"]
    assert sent[0][1]["param_id"] == b"MNT1_TYPE" and sent[1][1]["param1"] == 283
    assert not src.known
    with caplog.at_level(logging.INFO, logger="companion.gimbal_model_detect"):
        src.handle(_param("MNT1_TYPE", 1.0))
        src.handle(_param("MNT1_TYPE", 1.0))  # again (a retry's answer): not logged again
        src.handle(_device_info())  # decided: a later message does not change it
    assert src.known and src.model is GimbalAttitudeModel.SERVO_JOINTS
    assert [r.getMessage() for r in caplog.records] == [
        "gimbal model servo_joints: MNT1_TYPE = 1 (ArduPilot servo mount: its reports are body-frame servo demands)"]


def test_unsolicited_param_value_counts_and_other_systems_do_not():
    src, _, _ = _source()
    src.handle(_param("MNT1_TYPE", 1.0, sysid=7))  # not our autopilot
    assert not src.known
    src.handle(_param("MNT_TYPE", 8.0))  # ArduPilot < 4.3 name; 8 = Siyi, stabilises itself
    assert src.known and src.model is GimbalAttitudeModel.STABILISED and "MNT_TYPE = 8" in src.reason


def test_gimbal_device_information_gives_stabilised():
    src, _, _ = _source()
    src.start()
    src.handle(_param("MNT1_TYPE", 0.0))  # no mount on the autopilot: not decisive
    assert not src.known
    src.handle(_device_info())
    assert src.model is GimbalAttitudeModel.STABILISED and "GIMBAL_DEVICE_INFORMATION (SIYI A8 mini" in src.reason


def test_no_answer_falls_back_to_stabilised_then_a_late_answer_replaces_it():
    src, sent, clock = _source()
    src.start()
    for _ in range(10):
        clock.t += 1.0
        src.tick()
    assert sum(1 for n, _ in sent if n == "PARAM_REQUEST_READ") == 3  # the retries
    assert src.known and not src.decisive and src.model is GimbalAttitudeModel.STABILISED
    assert "assuming a stabilised gimbal" in src.reason
    src.handle(_param("MNT1_TYPE", 1.0))
    assert src.decisive and src.model is GimbalAttitudeModel.SERVO_JOINTS


def test_a_configured_model_wins_and_nothing_is_asked():
    src, sent, _ = _source("stabilised")
    src.start()
    src.handle(_param("MNT1_TYPE", 1.0))
    assert src.model is GimbalAttitudeModel.STABILISED and src.reason == "configured (gimbal.model)" and not sent
