"""``gimbal.model = "auto"``: which attitude model (:mod:`shared.mavlink.gimbal_models`) the gimbal's
reports need, asked of the autopilot.

- ArduPilot's mount type, parameter ``MNT1_TYPE`` (``MNT_TYPE`` before 4.3), read with
  PARAM_REQUEST_READ / PARAM_VALUE: 1 = servo mount -> ``servo_joints`` (its reports are the
  body-frame servo demand, measured on ArduCopter 4.7 SITL); any other mount type (Siyi 8,
  Gremsy 6, SToRM32 4/5, brushless PWM 7, ...) stabilises itself -> ``stabilised``; 0 = no mount
  on the autopilot: the answer is left to the next rule.
- A gimbal device that answers MAV_CMD_REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION) -> ``stabilised``
  (a servo mount has no device information: ArduPilot answers FAILED, measured).
- Neither after the retries -> ``stabilised`` (the model of most MAVLink gimbals), said so.

A PARAM_VALUE the autopilot sends without being asked counts the same (a replayed recording
carries the parameters its recorder read). A configured model (``servo_joints`` / ``stabilised``)
always wins: nothing is asked. The decision is logged once, with its reason; a decisive answer
that arrives after the fallback replaces it (logged too).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from shared.mavlink import gimbal_commands as gc
from shared.mavlink.gimbal_models import GimbalAttitudeModel
from shared.mavlink.mavlink_decode import decode_param_id

log = logging.getLogger(__name__)

AUTO = "auto"
MOUNT_TYPE_PARAMS = ("MNT1_TYPE", "MNT_TYPE")
MNT_TYPE_NONE = 0
MNT_TYPE_SERVO = 1
MSG_GIMBAL_DEVICE_INFORMATION = 283


class GimbalModelSource:
    """The attitude model in use (``model``) and why (``reason``); ``known`` once decided.

    ``configured``: ``"auto"`` or a :class:`GimbalAttitudeModel` value. ``send(msg_name, fields)``
    and ``now_s()`` as :class:`companion.gimbal_client.GimbalClient`."""

    READS = frozenset({"PARAM_VALUE", "GIMBAL_DEVICE_INFORMATION"})
    """The messages :meth:`handle` reads."""

    def __init__(self, configured: str, send: Callable[[str, dict], None], now_s: Callable[[], float],
                 target_system: int = 1, target_component: int = 1, answer_timeout_s: float = 1.5,
                 retries: int = 3) -> None:
        self.auto = configured == AUTO
        self._send = send
        self._now = now_s
        self.target = (target_system, target_component)
        self.answer_timeout_s = answer_timeout_s
        self.retries = retries
        self._tries = 0
        self._asked_at: float | None = None
        self.mount_type: int | None = None
        self.decisive = False  # an answer from the autopilot / gimbal (not the fallback)
        self.events: list[str] = []
        if self.auto:
            self.model = GimbalAttitudeModel.STABILISED  # provisional, until an answer (``known`` False)
            self.known = False
            self.reason = "not known yet (asking the autopilot)"
        else:
            self.model = GimbalAttitudeModel.parse(configured)
            self.known = True
            self.decisive = True
            self.reason = "configured (gimbal.model)"
            self._log()

    def _log(self) -> None:
        text = f"gimbal model {self.model.value}: {self.reason}"
        log.info(text)
        self.events.append(text)

    def _decide(self, model: GimbalAttitudeModel, reason: str, decisive: bool = True) -> None:
        if self.decisive or (self.known and not decisive):
            return
        self.model, self.reason, self.known, self.decisive = model, reason, True, decisive
        self._log()

    # --- asking ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Ask (on the link handshake): PARAM_REQUEST_READ(MNT1_TYPE) and REQUEST_MESSAGE(283)."""
        if not self.auto or self.decisive:
            return
        self._tries = 0
        self._ask()

    def _ask(self) -> None:
        self._tries += 1
        self._asked_at = self._now()
        if self.mount_type is None:
            self._send("PARAM_REQUEST_READ", {"target_system": self.target[0], "target_component": self.target[1],
                                              "param_id": MOUNT_TYPE_PARAMS[0].encode(), "param_index": -1})
        self._send("COMMAND_LONG", gc.request_message_command(*self.target, MSG_GIMBAL_DEVICE_INFORMATION))

    def tick(self) -> None:
        """Retries, then the fallback; call at the loop rate."""
        waiting = self._asked_at is not None and self._now() - self._asked_at < self.answer_timeout_s
        if not self.auto or self.known or self._asked_at is None or waiting:
            return
        if self._tries < self.retries:
            return self._ask()
        mount = "no mount on the autopilot (MNT1_TYPE 0)" if self.mount_type == MNT_TYPE_NONE else \
            "no MNT1_TYPE"
        self._decide(GimbalAttitudeModel.STABILISED,
                     f"{mount} and no GIMBAL_DEVICE_INFORMATION after {self.retries} tries: assuming a stabilised "
                     "gimbal (set gimbal.model to be sure)", decisive=False)

    # --- answers --------------------------------------------------------------------------------
    def handle(self, msg) -> None:
        """Feed every message from the autopilot's system (any component)."""
        if not self.auto or self.decisive or msg.get_srcSystem() != self.target[0]:
            return
        kind = msg.get_type()
        if kind == "PARAM_VALUE" and decode_param_id(msg) in MOUNT_TYPE_PARAMS:
            v = float(msg.param_value)
            if not math.isfinite(v):
                return
            self.mount_type = int(round(v))
            name = decode_param_id(msg)
            if self.mount_type == MNT_TYPE_SERVO:
                self._decide(GimbalAttitudeModel.SERVO_JOINTS,
                             f"{name} = 1 (ArduPilot servo mount: its reports are body-frame servo demands)")
            elif self.mount_type != MNT_TYPE_NONE:
                self._decide(GimbalAttitudeModel.STABILISED,
                             f"{name} = {self.mount_type} (a gimbal that stabilises itself)")
        elif kind == "GIMBAL_DEVICE_INFORMATION":
            vendor = getattr(msg, "vendor_name", b"")
            vendor = vendor.decode("ascii", "replace") if isinstance(vendor, bytes) else str(vendor)
            model = getattr(msg, "model_name", b"")
            model = model.decode("ascii", "replace") if isinstance(model, bytes) else str(model)
            who = " ".join(s.rstrip("\x00") for s in (vendor, model) if s.rstrip("\x00")) or "unnamed"
            self._decide(GimbalAttitudeModel.STABILISED,
                         f"a gimbal device answers GIMBAL_DEVICE_INFORMATION ({who}, component "
                         f"{msg.get_srcComponent()})")
