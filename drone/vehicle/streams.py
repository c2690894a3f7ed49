"""Telemetry rates per link: which messages a ground station asked for, and when each is due.

ArduCopter's default stream rates are 0: nothing but HEARTBEAT (and STATUSTEXT) flows until a
client asks. ``REQUEST_DATA_STREAM`` sets the rate of a whole stream (a group of messages,
as ArduCopter groups them) and resets the per-message intervals in it;
``MAV_CMD_SET_MESSAGE_INTERVAL`` sets one message (0 = back to its stream's rate, −1 = off).
Rates are per link and in wall-clock time, so a sped-up simulation does not flood the link.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

#: Stream id → the messages of it the mock sends, in ArduCopter's grouping.
STREAM_MESSAGES: dict[int, tuple[str, ...]] = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: (),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: (),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT"),
}
MESSAGE_STREAM = {name: sid for sid, names in STREAM_MESSAGES.items() for name in names}
MAX_RATE_HZ = 50.0  # ArduPilot's SRx_ parameters top out at 50 Hz


class StreamSchedule:
    """The requested rates of one link and the next due time of each message."""

    def __init__(self) -> None:
        self._stream_hz: dict[int, float] = {}
        self._interval_s: dict[str, float] = {}  # per-message overrides; < 0 means off
        self._due: dict[str, float] = {}

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> bool:
        """REQUEST_DATA_STREAM; False for an unknown stream. ALL sets every stream."""
        if stream_id == mavlink.MAV_DATA_STREAM_ALL:
            ids = list(STREAM_MESSAGES)
        elif stream_id in STREAM_MESSAGES:
            ids = [stream_id]
        else:
            return False
        if start and rate_hz <= 0:
            return True  # ArduPilot ignores a start request without a rate
        hz = min(float(rate_hz), MAX_RATE_HZ) if start else 0.0
        for sid in ids:
            self._stream_hz[sid] = hz
            for name in STREAM_MESSAGES[sid]:
                self._interval_s.pop(name, None)
                self._due.pop(name, None)
        return True

    def set_interval(self, name: str, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for message ``name`` (µs; 0 default, −1 off)."""
        if interval_us == 0:
            self._interval_s.pop(name, None)
        elif interval_us < 0:
            self._interval_s[name] = -1.0
        else:
            self._interval_s[name] = max(interval_us / 1e6, 1.0 / MAX_RATE_HZ)
        self._due.pop(name, None)

    def interval_s(self, name: str) -> float | None:
        """Seconds between sends of ``name`` on this link, or None when it is not sent."""
        if name in self._interval_s:
            iv = self._interval_s[name]
            return iv if iv > 0 else None
        sid = MESSAGE_STREAM.get(name)
        hz = self._stream_hz.get(sid, 0.0) if sid is not None else 0.0
        return 1.0 / hz if hz > 0 else None

    def due(self, now: float) -> list[str]:
        """Messages to send at wall time ``now`` (seconds); reschedules each one returned."""
        out: list[str] = []
        for name in [*MESSAGE_STREAM, *(n for n in self._interval_s if n not in MESSAGE_STREAM)]:
            iv = self.interval_s(name)
            if iv is None:
                self._due.pop(name, None)
                continue
            t = self._due.get(name)
            if t is None or now >= t:
                out.append(name)
                # Keep the cadence, but never try to catch up a backlog after a stall.
                self._due[name] = now + iv if t is None or now - t > iv else t + iv
        return out
