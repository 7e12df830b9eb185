"""What every KURL vehicle component answers on MAVLink, whatever else it does.

A ground station that connects (QGroundControl, Mission Planner, MAVProxy) asks each component the same things: it
sends commands and expects a COMMAND_ACK for every one addressed to the component (UNSUPPORTED where it does not
apply), requests messages (MAV_CMD_REQUEST_MESSAGE) and stream rates (MAV_CMD_SET_MESSAGE_INTERVAL,
MAV_CMD_GET_MESSAGE_INTERVAL), and reads and sets parameters (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET,
each answered with PARAM_VALUE). `VehicleComponent` answers all of that; the autopilot (sim_bridge) and the
gimbal/camera (firmware_sim) add their own commands, messages and parameters on top. Like kurl_msgs.mavlink it needs
pymavlink, so import it explicitly.

Addressing: a command for this component (system, component) is answered whatever it is; a broadcast one
(component 0) only when this component has something to say, so that the component it is meant for answers alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from kurl_msgs.mavlink import (
    DatagramParser,
    Periodic,
    VehicleEndpoint,
    char_field,
    command_params,
    decode_param_value,
    encode_param_value,
    is_integer_param,
    mavlink,
)

PARAM_ID_LEN = 16  # PARAM_VALUE.param_id: 16 characters, NUL-terminated only when shorter
# A prepared reply: called after the COMMAND_ACK went out, it sends the requested message.
Send = Callable[[], None]


def whole(value: float, invalid: int = -1) -> int:
    """A float command parameter that carries an integer (an id, an enum, flags); `invalid` for NaN or ±inf, which
    int() would raise on: a peer's packet must never raise out of `poll`."""
    return int(value) if math.isfinite(value) else invalid


# ---- parameters ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: its name (at most 16 characters), MAV_PARAM_TYPE, default and the values it may be set to."""

    name: str
    param_type: int
    default: float
    minimum: float
    maximum: float
    description: str = ""

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= PARAM_ID_LEN:
            raise ValueError(f"parameter name must be 1-{PARAM_ID_LEN} characters, got {self.name!r}")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]")

    def admits(self, value: float) -> bool:
        if not (math.isfinite(value) and self.minimum <= value <= self.maximum):
            return False
        return value == int(value) if is_integer_param(self.param_type) else True


class ParameterTable:
    """A component's parameters in a fixed order (the protocol's indices) with their current values."""

    def __init__(self, specs: Sequence[ParameterSpec]) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names in {names}")
        self.specs = tuple(specs)
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self._values = {s.name: float(s.default) for s in self.specs}

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def spec(self, name: str) -> ParameterSpec:
        return self.specs[self._index[name]]

    def value(self, name: str) -> float:
        return self._values[name]

    def set(self, name: str, value: float) -> bool:
        """Set `name` to `value` if its spec admits it; False (and nothing changed) otherwise."""
        if name not in self._index or not self.spec(name).admits(value):
            return False
        self._values[name] = float(value)
        return True

    def report(self, name: str, value: float) -> None:
        """Record the value the component holds, whatever the spec admits from a ground station (e.g. "unknown")."""
        self._values[name] = float(value)


# ---- message rates ---------------------------------------------------------------------------------------------------
class MessageSchedule:
    """Which messages a component streams and how often, by simulation time, as MAV_CMD_SET_MESSAGE_INTERVAL sets.

    `defaults` maps each streamable message id to its default interval in µs (None: off unless asked for). A component
    sends at most once per control step, so intervals shorter than `step_us` stream once per step and are reported so.
    """

    def __init__(self, defaults: Mapping[int, int | None], step_us: int = 100_000) -> None:
        self.step_us = step_us
        self._defaults = dict(defaults)
        self._timers: dict[int, Periodic | None] = {}
        for msg_id in self._defaults:
            self.set_interval(msg_id, 0)

    def streamable(self, msg_id: int) -> bool:
        return msg_id in self._defaults

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """-1 stops the stream, 0 restores the default, > 0 sets the interval; False for an id not streamed here or
        a value the command does not define (the stream is left as it was)."""
        if (
            msg_id not in self._defaults
            or not math.isfinite(interval_us)
            or not (interval_us >= 0 or interval_us == -1)
        ):
            return False
        period = self._defaults[msg_id] if interval_us == 0 else None if interval_us < 0 else round(interval_us)
        self._timers[msg_id] = None if period is None else Periodic(max(period, 1))
        return True

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us: -1 stopped, 0 not available from this component, else the interval."""
        if msg_id not in self._defaults:
            return 0
        timer = self._timers[msg_id]
        return -1 if timer is None else max(timer.period_us, self.step_us)

    def due(self, msg_id: int, sim_time_us: int) -> bool:
        timer = self._timers.get(msg_id)
        return timer is not None and timer.due(sim_time_us)


# ---- the component ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Answer:
    """A component's answer to a command: the COMMAND_ACK result, the message to send after it (a request's), and
    what the component's owner must do (an operator command), if anything."""

    result: int
    then: Send | None = None
    effect: Any = None


class VehicleComponent:
    """One vehicle component's MAVLink side: its UDP endpoint, the parser with the signature rule, the command,
    message-request, message-interval and parameter services. Subclasses add `_command` (their own commands),
    `_message` (other messages), `_parameter_changed` and fill `requestable` and `schedule`.

    `requestable` maps a message id to a function of the request's seven parameters that prepares the message, or
    returns None when it cannot be sent now (no data yet: the request is TEMPORARILY_REJECTED).
    """

    # the pre-REQUEST_MESSAGE commands that ask for one message; ground stations of the QGroundControl 4 era send them
    LEGACY_REQUESTS: Mapping[int, int] = {}

    def __init__(
        self, url: str, system_id: int, component_id: int, signing_key: bytes | None,
        parameters: ParameterTable | None, schedule: MessageSchedule,
    ) -> None:  # fmt: skip
        self.system_id = system_id
        self.component_id = component_id
        self._endpoint = VehicleEndpoint(url, system_id, component_id, signing_key)
        self._mav: mavlink.MAVLink = self._endpoint.mav
        self.signed = self._endpoint.signed
        self._parser = DatagramParser(self._mav.signing)  # checks signatures with the sender's key and streams
        self.parameters = parameters
        self.schedule = schedule
        self.requestable: dict[int, Callable[[tuple[float, ...]], Send | None]] = {}
        self.time_boot_ms = 0
        # counters (public: the owner reports them)
        self.rejected_unsigned = 0  # commands refused for want of a valid signature (unsigned or wrong)
        self.rejected_bad_signature = 0  # the part of rejected_unsigned that carried a wrong signature
        self.malformed = 0
        self.commands_accepted = 0
        self.commands_refused = 0  # valid commands answered with something other than MAV_RESULT_ACCEPTED

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this component sends from: where a ground station's replies arrive."""
        return self._endpoint.local_address

    def flush(self) -> None:
        self._endpoint.flush()

    def close(self) -> None:
        self._endpoint.close()

    # ---- receiving ---------------------------------------------------------------------------------------------------
    def poll(self) -> list[Any]:
        """Handle what arrived since the last call (non-blocking); returns the effects for the owner, in order."""
        effects = []
        for msg in self._receive():
            effect = self._handle(msg)
            if effect is not None:
                effects.append(effect)
        self._endpoint.flush()
        return effects

    def _receive(self) -> Iterator[mavlink.MAVLink_message]:
        for datagram in self._endpoint.datagrams():
            good, bad = self._parser.parse(datagram)
            for packet in bad:
                self._count_bad(packet)
            yield from good

    def _count_bad(self, packet: mavlink.MAVLink_bad_data) -> None:
        if packet.reason == "Invalid signature":
            self.rejected_unsigned += 1
            # incompat_flags bit 0 says the packet carried a signature (which did not verify)
            if len(packet.data) > 2 and packet.data[2] & mavlink.MAVLINK_IFLAG_SIGNED:
                self.rejected_bad_signature += 1
        else:
            self.malformed += 1

    def addressed(self, msg: mavlink.MAVLink_message) -> tuple[bool, bool]:
        """(for this component, explicitly rather than by broadcast)."""
        system, component = msg.target_system, msg.target_component
        explicit = system == self.system_id and component == self.component_id
        broadcast = system in (0, self.system_id) and component == 0
        return explicit or broadcast, explicit

    def _handle(self, msg: mavlink.MAVLink_message) -> Any:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return self._on_command(msg)
        if kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return self._on_parameter_message(msg) if self.parameters is not None else None
        return self._message(msg)

    # ---- commands ----------------------------------------------------------------------------------------------------
    def _on_command(self, msg: mavlink.MAVLink_message) -> Any:
        for_me, explicit = self.addressed(msg)
        if not for_me:
            return None
        params = command_params(msg)
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        answer = self._common_command(msg.command, params, explicit)
        if answer is None:
            answer = self._command(msg.command, params, explicit, source)
        if answer is None:
            if not explicit:
                return None  # a broadcast command for someone else: stay quiet
            answer = Answer(mavlink.MAV_RESULT_UNSUPPORTED)
        self.ack(msg.command, answer.result, source)
        if answer.then is not None:
            answer.then()
        return answer.effect

    def ack(self, command: int, result: int, source: tuple[int, int]) -> None:
        self._mav.command_ack_send(command, result, 0, 0, *source)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.commands_accepted += 1
        else:
            self.commands_refused += 1

    def _common_command(self, command: int, params: tuple[float, ...], explicit: bool) -> Answer | None:
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE or command in self.LEGACY_REQUESTS:
            msg_id = whole(params[0]) if command == mavlink.MAV_CMD_REQUEST_MESSAGE else self.LEGACY_REQUESTS[command]
            if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                return self._interval_answer(whole(params[1]), explicit)
            if msg_id not in self.requestable:
                return Answer(mavlink.MAV_RESULT_DENIED) if explicit else None  # a message this component lacks
            send = self.requestable[msg_id](params)
            return (
                Answer(mavlink.MAV_RESULT_ACCEPTED, send) if send else Answer(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            )
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = whole(params[0])
            if not self.schedule.streamable(msg_id):
                return Answer(mavlink.MAV_RESULT_DENIED) if explicit else None
            accepted = self.schedule.set_interval(msg_id, params[1])
            return Answer(mavlink.MAV_RESULT_ACCEPTED if accepted else mavlink.MAV_RESULT_DENIED)
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._interval_answer(whole(params[0]), explicit)
        return None

    def _interval_answer(self, msg_id: int, explicit: bool) -> Answer | None:
        if not (explicit or self.schedule.streamable(msg_id)):
            return None
        return Answer(mavlink.MAV_RESULT_ACCEPTED, lambda: self.send_message_interval(msg_id))

    def send_message_interval(self, msg_id: int) -> None:
        self._mav.message_interval_send(max(msg_id, 0) % 2**16, self.schedule.interval_us(msg_id))

    def _command(
        self, command: int, params: tuple[float, ...], explicit: bool, source: tuple[int, int]
    ) -> Answer | None:
        """This component's own commands; None for a command it does not handle."""
        return None

    def _message(self, msg: mavlink.MAVLink_message) -> Any:
        """Any other message; returns an effect for the owner, or None."""
        return None

    # ---- parameters --------------------------------------------------------------------------------------------------
    def _on_parameter_message(self, msg: mavlink.MAVLink_message) -> Any:
        table = self.parameters
        if not self.addressed(msg)[0]:
            return None
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for spec in table.specs:
                self.send_parameter(spec.name)
            return None
        name = char_field(msg.param_id)
        if kind == "PARAM_REQUEST_READ":
            index = msg.param_index
            if index >= 0:
                name = table.specs[index].name if index < len(table) else ""
            if table.index(name) is not None:
                self.send_parameter(name)
            return None  # a parameter this component does not have: another component's, or none
        if table.index(name) is None:
            return None
        spec = table.spec(name)
        # a value sent as REAL32 for an integer parameter is the number itself (a ground station that casts)
        sent_as_float = msg.param_type == mavlink.MAV_PARAM_TYPE_REAL32
        value = float(msg.param_value) if sent_as_float else decode_param_value(msg.param_value, spec.param_type)
        effect = None
        if self._parameter_allowed(name, value) and table.set(name, value):
            self.commands_accepted += 1
            effect = self._parameter_changed(name, table.value(name))
        else:
            self.commands_refused += 1
        self.send_parameter(name)  # the protocol's acknowledgement: the value now held, new or unchanged
        return effect

    def send_parameter(self, name: str) -> None:
        table = self.parameters
        spec = table.spec(name)
        value = table.value(name)
        try:
            raw = encode_param_value(value, spec.param_type)
        except ValueError:
            raw = math.nan  # a value the type cannot hold (nothing KURL reports): the standard's "unknown"
        self._mav.param_value_send(name.encode(), raw, spec.param_type, len(table), table.index(name))

    def _parameter_allowed(self, name: str, value: float) -> bool:
        """Whether `name` may be set to `value` now, beyond its spec's limits (refused: the held value is echoed)."""
        return True

    def _parameter_changed(self, name: str, value: float) -> Any:
        """A ground station set `name` to `value` (already checked against its spec); returns an effect or None."""
        return None
