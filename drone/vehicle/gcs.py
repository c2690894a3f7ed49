"""The vehicle's side of the MAVLink conversation (ArduPilot's GCS_MAVLink, in miniature).

:class:`Link` is one pymavlink connection with what its client asked for (stream rates, a
parameter download in progress). :class:`Gcs` dispatches each incoming message to the
:class:`~drone.vehicle.copter.Vehicle`, answers on the link the request came from (COMMAND_ACK,
PARAM_VALUE for a read, FTP NAK, …) and broadcasts what every ground station should see
(HEARTBEAT, STATUSTEXT, MISSION_ITEM_REACHED, HOME_POSITION, PARAM_VALUE after a write).
"""

from __future__ import annotations

import logging
import socket
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.vehicle import telemetry
from drone.vehicle.copter import (
    ACCEPTED,
    DENIED,
    FAILED,
    GLOBAL_FRAMES,
    Command,
    Event,
    StatusText,
    Vehicle,
)
from drone.vehicle.streams import StreamSchedule

log = logging.getLogger("voa.drone-sim")

Message = Any  # pymavlink's MAVLink_message (untyped)

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
PARAMS_PER_TICK = 10  # PARAM_REQUEST_LIST answers are paced, as ArduPilot paces them
MAX_MESSAGES_PER_TICK = 200  # so a flooding client cannot stall the simulation

_POS_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_VEL_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_FTP_NAK = 129
_FTP_FAIL_UNKNOWN_COMMAND = 7
_FTP_FAIL_FILE_NOT_FOUND = 10
_FTP_PATH_OPCODES = {3, 4, 8, 10, 14}  # list dir, open RO, remove file/dir, CRC32


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


def _result_name(result: int) -> str:
    return mavlink.enums["MAV_RESULT"][result].name.removeprefix("MAV_RESULT_")


class Link:
    """One MAVLink connection (a pymavlink ``mavfile``) and its client's requests."""

    def __init__(self, url: str, conn: Any) -> None:
        self.url = url
        self.conn = conn
        self.streams = StreamSchedule()
        self.param_queue: deque[int] = deque()
        self._tcp_client = False

    def fileno(self) -> int:
        return int(self.conn.fd)

    def send(self, msg: Message) -> None:
        try:
            self.conn.mav.send(msg)
        except OSError as exc:  # a vanished peer must not stop the vehicle
            log.debug("send on %s failed: %s", self.url, exc)

    def receive(self) -> list[Message]:
        """Every complete message waiting on the link (non-blocking)."""
        out: list[Message] = []
        while len(out) < MAX_MESSAGES_PER_TICK:
            try:
                msg = self.conn.recv_msg()
            except OSError as exc:
                log.warning("receive on %s failed: %s", self.url, exc)
                break
            if msg is None:
                break
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
        self._track_tcp_client()
        return out

    def _track_tcp_client(self) -> None:
        """Notice TCP clients coming and going on a ``tcpin:`` link.

        pymavlink's tcpin treats end-of-file as "no data yet", so a client that closed is only
        dropped when a later write fails and the next client waits until then; peeking for
        EOF lets the next ground station in at once, as SITL's TCP port does.
        """
        listen = getattr(self.conn, "listen", None)
        port = getattr(self.conn, "port", None)
        if listen is None:
            return
        if port is not None:
            try:
                closed = port.recv(1, socket.MSG_PEEK) == b""
            except BlockingIOError:
                closed = False
            except OSError:
                closed = True
            if closed:
                port.close()
                self.conn.port = None
                self.conn.fd = listen.fileno()
                port = None
        if (port is not None) != self._tcp_client:
            self._tcp_client = port is not None
            log.info("%s: ground station %s", self.url, "connected" if port else "disconnected")


class Gcs:
    """Routes messages between the links and the vehicle."""

    def __init__(self, vehicle: Vehicle, links: list[Link], unix_time: Callable[[], float]):
        self.vehicle = vehicle
        self.links = links
        # Fixed at start, like the links' source system: ArduPilot needs a reboot to change it.
        self.sysid = int(vehicle.params["SYSID_THISMAV"])
        self._unix_time = unix_time
        self._seen_sysids: set[tuple[str, int]] = set()
        self._last_target_line = ""
        self._last = self._snapshot()
        self._handlers: dict[str, Callable[[Link, Message], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target_global,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target_local,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_COUNT": self._on_mission_upload,
            "MISSION_CLEAR_ALL": self._on_mission_clear,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "TIMESYNC": self._on_timesync,
        }
        self._commands: dict[int, Callable[[Link, Command], tuple[int, list[Message]]]] = {
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_autopilot_capabilities,
        }

    # ----------------------------------------------------------------- outgoing

    def broadcast(self, msg: Message) -> None:
        for link in self.links:
            link.send(msg)

    def build(self, name: str) -> Message | None:
        return telemetry.BUILDERS[name](self.vehicle, self._unix_time())

    def publish(self, events: Iterable[Event]) -> None:
        """Broadcast what the vehicle announced."""
        for event in events:
            if isinstance(event, StatusText):
                log.info("STATUSTEXT %s", event.text)
                self.broadcast(telemetry.statustext(event.severity, event.text))
            else:
                log.info("MISSION_ITEM_REACHED %d", event.seq)
                self.broadcast(mavlink.MAVLink_mission_item_reached_message(event.seq))

    def send_heartbeats(self) -> None:
        self.broadcast(telemetry.heartbeat(self.vehicle))

    def send_streams(self, now: float) -> None:
        """Each link's due stream messages at wall time ``now``."""
        for link in self.links:
            for name in link.streams.due(now):
                msg = self.build(name)
                if msg is not None:
                    link.send(msg)

    def send_param_batches(self) -> None:
        for link in self.links:
            for _ in range(min(PARAMS_PER_TICK, len(link.param_queue))):
                link.send(self._param_value(link.param_queue.popleft()))

    def _param_value(self, index: int) -> Message:
        params = self.vehicle.params
        name = params.name_at(index)
        assert name is not None, f"parameter index {index} out of range"
        return mavlink.MAVLink_param_value_message(
            name.encode(), params[name], int(params.type_of(name)), len(params), index
        )

    # ------------------------------------------------------------ state changes

    def _snapshot(self) -> tuple[Any, ...]:
        v = self.vehicle
        home = (v.home_set, v.home.lat_deg, v.home.lon_deg, v.home.alt_m)
        return v.mode, v.landed, v.armed, home

    def after_change(self) -> None:
        """Announce changes of mode (an extra HEARTBEAT at once), arming, landing, home."""
        now = self._snapshot()
        mode, landed, armed, home = now
        old_mode, old_landed, old_armed, old_home = self._last
        self._last = now
        if mode != old_mode:
            log.info("mode %s", mode.name)
            self.send_heartbeats()
        if landed != old_landed:
            log.info("%s", "landed" if landed else "airborne")
        if armed != old_armed:
            log.info("%s", "armed" if armed else "disarmed")
        if home != old_home and home[0]:
            v = self.vehicle
            log.info("home %.7f,%.7f,%.2f", v.home.lat_deg, v.home.lon_deg, v.home.alt_m)
            msg = self.build("HOME_POSITION")
            if msg is not None:
                self.broadcast(msg)

    # ------------------------------------------------------------------ incoming

    def _for_us(self, msg: Message) -> bool:
        """ArduPilot's routing rule: broadcast, or our system (and component, if given)."""
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.sysid):
            return False
        comp = getattr(msg, "target_component", None)
        return comp is None or comp in (0, COMPONENT_ID)

    def handle(self, link: Link, msg: Message) -> None:
        handler = self._handlers.get(msg.get_type())
        if handler is None or not self._for_us(msg):
            return
        try:
            handler(link, msg)
        except Exception:  # one odd message must not take the vehicle down
            log.exception("%s: handling %s failed", link.url, msg.get_type())
        self.after_change()

    def _on_heartbeat(self, link: Link, msg: Message) -> None:
        sysid = msg.get_srcSystem()
        if sysid == self.sysid:
            return
        key = (link.url, sysid)
        if key not in self._seen_sysids:
            self._seen_sysids.add(key)
            log.info("%s: heartbeat from system %d (type %d)", link.url, sysid, msg.type)
        self.vehicle.gcs_heartbeat(sysid)

    # commands

    def _on_command_long(self, link: Link, msg: Message) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._command(link, msg, Command(msg.command, p, msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, link: Link, msg: Message) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        self._command(link, msg, Command(msg.command, p, msg.x, msg.y, msg.z, msg.frame))

    def _command(self, link: Link, msg: Message, cmd: Command) -> None:
        local = self._commands.get(cmd.command)
        events: tuple[Event, ...] = ()
        if local is not None:
            result, follow_up = local(link, cmd)
        else:
            outcome = self.vehicle.handle_command(cmd)
            result, follow_up, events = outcome.result, [], outcome.events
        link.send(
            mavlink.MAVLink_command_ack_message(
                cmd.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        log.info(
            "%s %s from %d/%d → %s",
            msg.get_type(),
            _command_name(cmd.command),
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            _result_name(result),
        )
        for reply in follow_up:  # ArduPilot sends requested messages after the ACK
            link.send(reply)
        self.publish(events)

    def _cmd_request_message(self, link: Link, cmd: Command) -> tuple[int, list[Message]]:
        name = telemetry.BUILDERS_BY_ID.get(int(cmd.params[0]))
        if name is None:
            return FAILED, []
        msg = self.build(name)
        return ACCEPTED, [] if msg is None else [msg]

    def _cmd_set_message_interval(self, link: Link, cmd: Command) -> tuple[int, list[Message]]:
        name = telemetry.BUILDERS_BY_ID.get(int(cmd.params[0]))
        if name is None:
            return DENIED, []
        if name != "HEARTBEAT":  # HEARTBEAT stays at 1 Hz whatever is asked
            link.streams.set_interval(name, cmd.params[1])
        log.info("%s: %s interval %s µs", link.url, name, cmd.params[1])
        return ACCEPTED, []

    def _cmd_get_message_interval(self, link: Link, cmd: Command) -> tuple[int, list[Message]]:
        msg_id = int(cmd.params[0])
        name = telemetry.BUILDERS_BY_ID.get(msg_id)
        if name is None:
            return DENIED, []
        iv = 1.0 if name == "HEARTBEAT" else link.streams.interval_s(name)
        interval_us = -1 if iv is None else round(iv * 1e6)
        return ACCEPTED, [mavlink.MAVLink_message_interval_message(msg_id, interval_us)]

    def _cmd_get_home_position(self, link: Link, cmd: Command) -> tuple[int, list[Message]]:
        home, origin = self.build("HOME_POSITION"), self.build("GPS_GLOBAL_ORIGIN")
        if home is None:
            return FAILED, []
        return ACCEPTED, [m for m in (home, origin) if m is not None]

    def _cmd_autopilot_capabilities(self, link: Link, cmd: Command) -> tuple[int, list[Message]]:
        return ACCEPTED, [self.build("AUTOPILOT_VERSION")]

    def _on_set_mode(self, link: Link, msg: Message) -> None:
        # No ACK for SET_MODE in current ArduPilot: the client reads the mode from HEARTBEAT.
        if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            outcome = self.vehicle.set_mode(msg.custom_mode)
            result = _result_name(outcome.result)
            log.info("SET_MODE %d from %d → %s", msg.custom_mode, msg.get_srcSystem(), result)
            self.publish(outcome.events)

    # position targets

    def _target(self, kind: str, mask: int, pos: Any, vel: Any) -> None:
        """Apply a SET_POSITION_TARGET_* (no ACK either way; ignored outside GUIDED)."""
        v = self.vehicle
        value: Any = None
        if not mask & _POS_IGNORE:
            accepted, what, value = pos is not None and v.goto(pos), "position", pos
        elif (mask & _POS_IGNORE) == _POS_IGNORE and not mask & _VEL_IGNORE:
            accepted, what, value = vel is not None and v.set_velocity(vel), "velocity", vel
        else:
            accepted, what = False, f"type_mask {mask:#06x}"
        shown = "" if value is None else " (" + ", ".join(f"{c:.1f}" for c in value) + ")"
        line = f"{kind} {what}{shown} {'accepted' if accepted else 'ignored'}"
        if line != self._last_target_line:  # streamed targets would flood the log
            self._last_target_line = line
            log.info("%s", line)

    def _on_position_target_global(self, link: Link, msg: Message) -> None:
        v = self.vehicle
        frame = msg.coordinate_frame
        pos = v.location_to_ned(msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt, frame)
        vel = np.array([msg.vx, msg.vy, msg.vz]) if frame in GLOBAL_FRAMES else None
        self._target("SET_POSITION_TARGET_GLOBAL_INT", msg.type_mask, pos, vel)

    def _on_position_target_local(self, link: Link, msg: Message) -> None:
        v = self.vehicle
        frame = msg.coordinate_frame
        pos = v.local_to_ned(np.array([msg.x, msg.y, msg.z]), frame)
        vel = v.local_velocity_to_ned(np.array([msg.vx, msg.vy, msg.vz]), frame)
        self._target("SET_POSITION_TARGET_LOCAL_NED", msg.type_mask, pos, vel)

    # missions: read-only (item 0 is home), plus the GUIDED "go to" of current = 2

    def _mission_ack(self, link: Link, msg: Message, result: int) -> None:
        link.send(
            mavlink.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), result, getattr(msg, "mission_type", 0)
            )
        )

    def _on_mission_item(self, link: Link, msg: Message) -> None:
        if msg.current != 2:
            return  # items outside an upload: the mock accepts no uploads
        v = self.vehicle
        scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
        pos = v.location_to_ned(msg.x / scale, msg.y / scale, msg.z, msg.frame)
        ok = msg.command == mavlink.MAV_CMD_NAV_WAYPOINT and pos is not None and v.goto(pos)
        log.info("%s guided go-to %s", msg.get_type(), "accepted" if ok else "refused")
        self._mission_ack(
            link, msg, mavlink.MAV_MISSION_ACCEPTED if ok else mavlink.MAV_MISSION_ERROR
        )

    def _on_mission_request_list(self, link: Link, msg: Message) -> None:
        count = 1 if msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        link.send(
            mavlink.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type
            )
        )

    def _on_mission_request(self, link: Link, msg: Message) -> None:
        v = self.vehicle
        if msg.seq != 0 or msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(link, msg, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        link.send(
            mavlink.MAVLink_mission_item_int_message(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                0,
                mavlink.MAV_FRAME_GLOBAL,
                mavlink.MAV_CMD_NAV_WAYPOINT,
                0,
                1,
                0.0,
                0.0,
                0.0,
                0.0,
                round(v.home.lat_deg * 1e7),
                round(v.home.lon_deg * 1e7),
                v.home.alt_m,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
        )

    def _on_mission_upload(self, link: Link, msg: Message) -> None:
        log.info("MISSION_COUNT %d refused: the mock flies no missions", msg.count)
        self._mission_ack(link, msg, mavlink.MAV_MISSION_UNSUPPORTED)

    def _on_mission_clear(self, link: Link, msg: Message) -> None:
        self._mission_ack(link, msg, mavlink.MAV_MISSION_ACCEPTED)

    # telemetry and parameters

    def _on_request_data_stream(self, link: Link, msg: Message) -> None:
        ok = link.streams.request_data_stream(
            msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop)
        )
        rate = msg.req_message_rate if msg.start_stop else 0
        note = "" if ok else " (unknown stream)"
        log.info("%s: stream %d at %d Hz%s", link.url, msg.req_stream_id, rate, note)

    def _on_param_request_list(self, link: Link, msg: Message) -> None:
        link.param_queue = deque(range(len(self.vehicle.params)))
        log.info("%s: sending %d parameters", link.url, len(self.vehicle.params))

    def _on_param_request_read(self, link: Link, msg: Message) -> None:
        params = self.vehicle.params
        name = params.name_at(msg.param_index) if msg.param_index >= 0 else msg.param_id
        if name is None or name not in params:
            log.info("PARAM_REQUEST_READ %r: no such parameter", msg.param_id or msg.param_index)
            return
        link.send(self._param_value(params.index(name)))

    def _on_param_set(self, link: Link, msg: Message) -> None:
        params = self.vehicle.params
        stored = params.set(msg.param_id, msg.param_value)
        if stored is None:
            log.info("PARAM_SET %s=%r ignored", msg.param_id, msg.param_value)
            return
        log.info("PARAM_SET %s=%g", msg.param_id, stored)
        self.broadcast(self._param_value(params.index(msg.param_id)))

    def _on_ftp(self, link: Link, msg: Message) -> None:
        """MAVLink FTP is not offered: NAK every request so clients fall back at once."""
        p = list(msg.payload)
        seq = (p[0] | p[1] << 8) + 1
        opcode = p[3]
        error = (
            _FTP_FAIL_FILE_NOT_FOUND if opcode in _FTP_PATH_OPCODES else _FTP_FAIL_UNKNOWN_COMMAND
        )
        header = [seq & 0xFF, (seq >> 8) & 0xFF, p[2], _FTP_NAK, 1, opcode, 0, 0, 0, 0, 0, 0]
        payload = [*header, error] + [0] * (251 - len(header) - 1)
        link.send(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), payload
            )
        )
        log.info("FTP opcode %d from %d → NAK", opcode, msg.get_srcSystem())

    def _on_timesync(self, link: Link, msg: Message) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock, echoing theirs
            link.send(mavlink.MAVLink_timesync_message(int(self.vehicle.time_s * 1e9), msg.ts1))
