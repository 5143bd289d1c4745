"""
Dynamixel Protocol 2.0 framing: the constants, CRC-16, byte stuffing, packets and a parser.

Pure functions and data (no I/O), used by the virtual bus (instruction packets in) and by
``dxl_bus`` (the status packets of a Sync Read, framed in one pass instead of one SDK
``rxPacket`` each). The e-Manual's Protocol 2.0 page is the reference (its Ping example has
the CRC 0x4E19).
"""

from typing import Iterable, List, NamedTuple, Tuple

# --- Protocol 2.0 constants --------------------------------------------------------------------
HEADER = b'\xff\xff\xfd'
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_PACKET_LENGTH = 1024  # largest LENGTH field accepted (the SDK's own buffer size)

PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

INSTRUCTION_NAMES = {
    PING: 'ping', READ: 'read', WRITE: 'write', REG_WRITE: 'reg_write', ACTION: 'action',
    FACTORY_RESET: 'factory_reset', REBOOT: 'reboot', CLEAR: 'clear', STATUS: 'status',
    SYNC_READ: 'sync_read', SYNC_WRITE: 'sync_write', FAST_SYNC_READ: 'fast_sync_read',
    BULK_READ: 'bulk_read', BULK_WRITE: 'bulk_write', FAST_BULK_READ: 'fast_bulk_read',
}
_INTER_BYTE_TIMEOUT_S = 0.05  # a half packet older than this is dropped


# --- CRC, stuffing, framing ----------------------------------------------------------------
def _crc_table() -> Tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: Iterable[int], crc: int = 0) -> int:
    """Return the Dynamixel CRC-16 (CRC-16-IBM, polynomial 0x8005, no reflection) of data."""
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFF00) ^ table[(crc >> 8) ^ byte]
    return crc


def stuff(region: bytes) -> bytes:
    """Insert 0xFD after every 0xFF 0xFF 0xFD in the instruction..parameter region."""
    if HEADER not in region:
        return bytes(region)  # the usual case: no header pattern, nothing to stuff
    out = bytearray()
    for index, byte in enumerate(region):
        out.append(byte)
        if byte == 0xFD and index >= 2 and region[index - 2:index] == b'\xff\xff':
            out.append(0xFD)
    return bytes(out)


def unstuff(region: bytes) -> bytes:
    """Remove the 0xFD that stuffing added after each 0xFF 0xFF 0xFD."""
    if HEADER not in region:
        return bytes(region)  # the usual case: no header pattern, nothing was stuffed
    out = bytearray()
    skip = False
    for index, byte in enumerate(region):
        if skip:
            skip = False
            continue
        out.append(byte)
        if (byte == 0xFD and out[-3:-1] == b'\xff\xff' and index + 1 < len(region)
                and region[index + 1] == 0xFD):
            skip = True
    return bytes(out)


def build_packet(dxl_id: int, instruction: int, params: bytes = b'') -> bytes:
    """Return a complete Protocol 2.0 packet (header, stuffing, length, CRC)."""
    region = stuff(bytes((instruction,)) + bytes(params))
    length = len(region) + 2
    body = HEADER + bytes((0x00, dxl_id, length & 0xFF, length >> 8)) + region
    crc = crc16(body)
    return body + bytes((crc & 0xFF, crc >> 8))


class Packet(NamedTuple):
    """
    A parsed packet; ``params`` are unstuffed, ``crc_ok`` False on CRC error.

    A status packet has ``instruction`` STATUS and its error byte first in ``params``.
    """

    dxl_id: int
    instruction: int
    params: bytes
    crc_ok: bool = True


class PacketParser:
    """Finds Protocol 2.0 packets in a byte stream (any chunking, garbage in between)."""

    def __init__(self):
        self._buf = bytearray()
        self._last_rx = 0.0

    def feed(self, chunk: bytes, now: float = 0.0) -> List[Tuple[Packet, int]]:
        """
        Add received bytes; return ``(packet, end)`` for each complete packet.

        ``end`` is the offset in ``chunk`` just after the packet's last byte (for wire timing).
        """
        if self._buf and now - self._last_rx > _INTER_BYTE_TIMEOUT_S:
            self._buf.clear()  # a half packet that never completed
        self._last_rx = now
        base = len(self._buf)  # where chunk starts inside the buffer
        self._buf += chunk
        found = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                drop = max(0, len(buf) - 2)  # the tail may be the start of a header
                del buf[:drop]
                base -= drop
                break
            del buf[:start]
            base -= start
            if len(buf) < 7:
                break
            length = buf[5] | (buf[6] << 8)
            if buf[3] != 0x00 or length < 3 or length > MAX_PACKET_LENGTH:
                del buf[:1]  # not a header (e.g. stuffed FF FF FD FD inside a packet)
                base -= 1
                continue
            total = 7 + length
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            del buf[:total]
            end = max(0, total - base)
            base -= total
            crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
            region = unstuff(raw[7:-2]) if crc_ok else raw[7:-2]
            found.append((Packet(raw[4], region[0], bytes(region[1:]), crc_ok), end))
        return found


def parse_status(packet: bytes) -> Tuple[int, int, bytes]:
    """Return ``(dxl_id, error, params)`` of one complete status packet; ValueError if bad."""
    items = PacketParser().feed(packet)
    if len(items) != 1 or not items[0][0].crc_ok or items[0][0].instruction != STATUS:
        raise ValueError(f'not one valid status packet: {packet.hex()}')
    found = items[0][0]
    return found.dxl_id, found.params[0], found.params[1:]
