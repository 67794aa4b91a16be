"""A simulated Dynamixel protocol 2.0 bus on a pseudo-terminal, for tests and dry runs of the servo driver.

:class:`SimulatedServoBus` opens a pty (``os.openpty()``); the driver opens
:attr:`SimulatedServoBus.port` (the slave's path) as its serial port. A
thread on the master side parses instruction packets (header
``FF FF FD 00``, id, length, instruction, params, CRC-16 as the Dynamixel
protocol 2.0 specifies, with byte stuffing) and answers as a few XM/XL
servos would: PING, READ, WRITE, SYNC_READ, SYNC_WRITE (broadcast id 0xFE
for the sync ones). Each virtual servo has a 256-byte control table
(model number 0, id 7, operating mode 11, torque enable 64, goal position
116, present velocity 128, present position 132); with torque on, the
present position moves toward the goal at ``speed_ticks_s`` (``frozen``
stops all motion, for tests that need a servo that has not arrived yet).

Independent of ``dynamixel-sdk`` (only the standard library and the spec),
so it checks the driver against the protocol, not against itself.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty
from dataclasses import dataclass, field

HEADER = b"\xff\xff\xfd\x00"
BROADCAST = 0xFE
STATUS = 0x55
PING, READ, WRITE, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83

ADDR_MODEL = 0
ADDR_FIRMWARE = 6
ADDR_ID = 7
ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132

MODELS = {"XM430-W350": 1020, "XL430-W250": 1060, "XL330-M288": 1200}

ERR_INSTRUCTION, ERR_CRC, ERR_DATA_LENGTH, ERR_ACCESS = 0x02, 0x03, 0x05, 0x07


def crc16(data: bytes) -> int:
    """CRC-16 of Dynamixel protocol 2.0 (polynomial 0x8005, initial 0, not reflected)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def _stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD in instruction..params."""
    out = bytearray()
    for b in body:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def _unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1  # drop the stuffed byte
        i += 1
    return bytes(out)


def packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete protocol 2.0 packet (instruction or status: ``instruction`` is 0x55 + error first in params)."""
    body = _stuff(bytes([instruction]) + params)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 2) + body
    return head + struct.pack("<H", crc16(head))


def status_packet(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    return packet(dxl_id, STATUS, bytes([error]) + params)


@dataclass
class VirtualServo:
    dxl_id: int
    model: str = "XM430-W350"
    position: int = 2048  # initial present position [ticks]
    table: bytearray = field(default_factory=lambda: bytearray(256))
    _frac: float = 0.0

    def __post_init__(self) -> None:
        self.write(ADDR_MODEL, struct.pack("<H", MODELS[self.model]))
        self.table[ADDR_FIRMWARE] = 45
        self.table[ADDR_ID] = self.dxl_id
        self.table[ADDR_OPERATING_MODE] = 3
        self.write(ADDR_GOAL_POSITION, struct.pack("<i", self.position))
        self.write(ADDR_PRESENT_POSITION, struct.pack("<i", self.position))

    def read(self, addr: int, length: int) -> bytes:
        return bytes(self.table[addr : addr + length])

    def write(self, addr: int, data: bytes) -> None:
        self.table[addr : addr + len(data)] = data

    def i32(self, addr: int) -> int:
        return int(struct.unpack_from("<i", self.table, addr)[0])

    @property
    def torque(self) -> bool:
        return bool(self.table[ADDR_TORQUE_ENABLE])

    @property
    def goal(self) -> int:
        return self.i32(ADDR_GOAL_POSITION)

    @property
    def present(self) -> int:
        return self.i32(ADDR_PRESENT_POSITION)

    def step(self, dt: float, speed_ticks_s: float) -> None:
        velocity = 0.0
        if self.torque:
            err = self.goal - self.present
            self._frac += min(abs(err), speed_ticks_s * dt)
            move = min(int(self._frac), abs(err))
            self._frac -= move
            if move:
                self.write(ADDR_PRESENT_POSITION, struct.pack("<i", self.present + (move if err > 0 else -move)))
                velocity = (move if err > 0 else -move) / max(dt, 1e-6)
        self.write(ADDR_PRESENT_VELOCITY, struct.pack("<i", int(round(velocity * 60.0 / 4096 / 0.229))))  # 0.229 rev/min units


class SimulatedServoBus:
    """Virtual servos behind a pty; use as a context manager (the thread and the pty always close)."""

    def __init__(self, servos: list[VirtualServo], speed_ticks_s: float = 8000.0) -> None:
        self.servos = {s.dxl_id: s for s in servos}
        self.speed_ticks_s = speed_ticks_s
        self.frozen = False
        self.lock = threading.Lock()
        self.instructions: list[tuple[int, int]] = []  # (id, instruction) received
        self.crc_errors = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: a raw byte pipe like a USB serial adapter
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dxl-sim", daemon=True)

    def __enter__(self) -> SimulatedServoBus:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    def servo(self, dxl_id: int) -> VirtualServo:
        return self.servos[dxl_id]

    # --- the bus thread ---------------------------------------------------------------------

    def _run(self) -> None:
        buf = bytearray()
        last = time.monotonic()
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.002)
            now = time.monotonic()
            with self.lock:
                if not self.frozen:
                    for s in self.servos.values():
                        s.step(now - last, self.speed_ticks_s)
            last = now
            if not r:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:
                return  # the slave side went away
            buf += chunk
            for pkt in self._packets(buf):
                self._answer(pkt)

    def _packets(self, buf: bytearray) -> list[tuple[int, int, bytes]]:
        out: list[tuple[int, int, bytes]] = []
        while True:
            start = buf.find(HEADER)
            if start < 0:
                del buf[: max(0, len(buf) - 3)]
                return out
            del buf[:start]
            if len(buf) < 7:
                return out
            length = struct.unpack_from("<H", buf, 5)[0]
            total = 7 + length
            if len(buf) < total:
                return out
            raw = bytes(buf[:total])
            del buf[:total]
            if crc16(raw[:-2]) != struct.unpack_from("<H", raw, total - 2)[0]:
                self.crc_errors += 1
                continue
            body = _unstuff(raw[7:-2])
            out.append((raw[4], body[0], body[1:]))

    def _send(self, data: bytes) -> None:
        os.write(self._master, data)

    def _answer(self, pkt: tuple[int, int, bytes]) -> None:
        dxl_id, inst, params = pkt
        with self.lock:
            self.instructions.append((dxl_id, inst))
            if inst in (SYNC_READ, SYNC_WRITE):
                if dxl_id != BROADCAST:
                    return
                addr, length = struct.unpack_from("<HH", params, 0)
                rest = params[4:]
                if inst == SYNC_READ:
                    replies = [status_packet(i, 0, self.servos[i].read(addr, length)) for i in rest if i in self.servos]
                else:
                    replies = []
                    for k in range(0, len(rest) - length + 1, length + 1):
                        target = self.servos.get(rest[k])
                        if target is not None:
                            target.write(addr, rest[k + 1 : k + 1 + length])
                for r in replies:
                    self._send(r)
                return
            targets = list(self.servos.values()) if dxl_id == BROADCAST else [self.servos[dxl_id]] if dxl_id in self.servos else []
            for s in targets:
                if inst == PING:
                    reply = status_packet(s.dxl_id, 0, s.read(ADDR_MODEL, 2) + bytes([s.table[ADDR_FIRMWARE]]))
                elif inst == READ and len(params) == 4:
                    addr, length = struct.unpack("<HH", params)
                    reply = status_packet(s.dxl_id, 0, s.read(addr, length))
                elif inst == WRITE and len(params) >= 3:
                    addr = struct.unpack_from("<H", params)[0]
                    data = params[2:]
                    if addr == ADDR_OPERATING_MODE and s.torque:
                        reply = status_packet(s.dxl_id, ERR_ACCESS)  # EEPROM area is locked while torque is on
                    else:
                        s.write(addr, data)
                        reply = status_packet(s.dxl_id, 0)
                else:
                    reply = status_packet(s.dxl_id, ERR_INSTRUCTION)
                if dxl_id != BROADCAST or inst == PING:
                    self._send(reply)
