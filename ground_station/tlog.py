"""Telemetry logs (.tlog): repeated [uint64 big-endian µs since the epoch][raw MAVLink packet].

The format pymavlink, MAVProxy, QGroundControl and Mission Planner read. The writer flushes every batch so a
stopped recorder (Ctrl-C, SIGTERM, even SIGKILL) loses nothing it has received, and fsyncs on close. The reader
takes each packet's length from its own header, stops cleanly at a truncated last record and resynchronises
after a corrupt one.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from kurl_msgs.mavlink import mavlink

STAMP = struct.Struct(">Q")
MARKER_V1, MARKER_V2 = 0xFE, 0xFD
SIGNATURE_LEN = 13
RESYNC_WINDOW_US = 24 * 3600 * 10**6  # a resynchronised record must be stamped within a day of the last good one


def packet_length(buf: bytes | memoryview, offset: int) -> int | None:
    """Length of the MAVLink packet starting at `offset` (from its header), or None if no packet starts there."""
    if offset + 3 > len(buf):
        return None
    marker, payload_len = buf[offset], buf[offset + 1]
    if marker == MARKER_V2:
        signed = buf[offset + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        return 10 + payload_len + 2 + (SIGNATURE_LEN if signed else 0)
    if marker == MARKER_V1:
        return 6 + payload_len + 2
    return None


@dataclass(frozen=True)
class TlogRecord:
    stamp_us: int  # wall-clock arrival at the recorder
    raw: bytes
    msg: mavlink.MAVLink_message


@dataclass
class TlogContents:
    records: list[TlogRecord] = field(default_factory=list)
    bad_records: int = 0  # framed but undecodable (bad CRC, unknown layout) or skipped while resynchronising
    truncated_bytes: int = 0  # an incomplete last record (the recorder was killed mid-write)


class TlogWriter:
    """Appends records to a .tlog; each `write` call is flushed to the OS before it returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - owned by this object, closed in close()
        self.records = 0

    def write(self, records: Iterable[tuple[int, bytes]]) -> None:
        """Records (stamp µs since the epoch, raw packet), written and flushed as one batch."""
        batch = [STAMP.pack(stamp_us) + raw for stamp_us, raw in records]
        if batch:
            self._file.write(b"".join(batch))
            self._file.flush()  # into the OS: a killed process loses nothing written so far
            self.records += len(batch)

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def decode_packet(parser: mavlink.MAVLink, raw: bytes) -> mavlink.MAVLink_message | None:
    try:
        return parser.decode(bytearray(raw))
    except Exception:  # a damaged log must not stop a reader
        return None


def parse_tlog(data: bytes) -> TlogContents:
    """Every record of a tlog's bytes; see the module docstring for damaged files."""
    contents = TlogContents()
    parser = mavlink.MAVLink(None)
    offset, last_stamp = 0, None
    while offset + STAMP.size < len(data):
        (stamp_us,) = STAMP.unpack_from(data, offset)
        length = packet_length(data, offset + STAMP.size)
        plausible = last_stamp is None or abs(stamp_us - last_stamp) <= RESYNC_WINDOW_US
        if length is None or not plausible:
            contents.bad_records += 1
            offset = _resync(data, offset + 1, last_stamp)
            continue
        end = offset + STAMP.size + length
        if end > len(data):
            break
        raw = data[offset + STAMP.size : end]
        msg = decode_packet(parser, raw)
        if msg is None:
            contents.bad_records += 1
        else:
            contents.records.append(TlogRecord(stamp_us, raw, msg))
            last_stamp = stamp_us
        offset = end
    contents.truncated_bytes = len(data) - offset if offset < len(data) else 0
    return contents


def _resync(data: bytes, offset: int, last_stamp: int | None) -> int:
    """The next offset that looks like a record start: a packet marker after a stamp close to the last good one."""
    while offset + STAMP.size < len(data):
        if packet_length(data, offset + STAMP.size) is not None:
            (stamp_us,) = STAMP.unpack_from(data, offset)
            if last_stamp is None or abs(stamp_us - last_stamp) <= RESYNC_WINDOW_US:
                return offset
        offset += 1
    return len(data)


class TlogError(ValueError):
    """A tlog that cannot be read or holds nothing to read; the message says which and why."""


def read_tlog(path: str | Path) -> TlogContents:
    """Every record of the tlog at `path`; TlogError when the file cannot be read."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TlogError(f"cannot read {path}: {exc.strerror or exc}") from exc
    return parse_tlog(data)
