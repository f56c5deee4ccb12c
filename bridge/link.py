"""One MAVLink 2 link (pymavlink) as both ends of cooplift use it: the bridge (a companion computer) and the emulated
vehicle (an autopilot). Opening with clear errors, signing, PX4 and ArduPilot mode numbers, and a reader thread that
turns frames into checked inbox items; everything a hostile peer can send is refused here and counted.
"""

from __future__ import annotations

import math
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing (signing, extensions): must precede the import
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1
ONBOARD_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER: what a companion computer calls itself
NO_TICK_MS = 2**32 - 1  # a setpoint's time_boot_ms when it answers no telemetry (the preflight stream)

# The flight modes by pymavlink's own tables (what MAVProxy shows), named in lower case: PX4's custom_mode is
# main << 16 | sub << 24 (REFERENCE.md; "loiter" is AUTO.LOITER, PX4's hold), ArduCopter's is a number.
PX4_MODES = {name.lower(): (main, sub) for name, (_, main, sub) in mavutil.px4_map.items()}
ARDUPILOT_GUIDED_NOGPS = next(n for n, name in mavutil.mode_mapping_acm.items() if name == "GUIDED_NOGPS")  # 20


def px4_custom_mode(mode: str) -> int:
    """The HEARTBEAT custom_mode of a PX4 mode ('offboard', 'loiter', 'land', 'posctl', ...)."""
    main, sub = PX4_MODES[mode]
    return main << 16 | sub << 24


def px4_mode_name(custom_mode: int) -> str:
    """'offboard', 'loiter', 'land', ... of a PX4 HEARTBEAT custom_mode ('unknown' for what pymavlink does not
    know)."""
    return mavutil.interpret_px4_mode(0, custom_mode).lower()


def ardupilot_mode_name(custom_mode: int) -> str:
    """'guided_nogps', 'alt_hold', ... of an ArduCopter HEARTBEAT custom_mode."""
    return mavutil.mode_mapping_acm.get(custom_mode, f"mode{custom_mode}").lower()


class LinkError(RuntimeError):
    """The link cannot be opened or the peer does not answer; str() says which and why."""


URL_FORMS = ("udpin:HOST:PORT", "udpout:HOST:PORT", "udp:HOST:PORT", "tcp:HOST:PORT", "tcpin:HOST:PORT",
             "/dev/ttyACM0,BAUD")


def url_problem(url: str) -> str | None:
    """Why a MAVLink URL is not one pymavlink takes (None if fine); checked before anything starts."""
    m = re.fullmatch(r"(udpin|udpout|udp|udpbcast|tcp|tcpin):([^:]+):(\d+)", url)
    if m:
        return None if 0 < int(m.group(3)) < 65536 else f"--mavlink {url!r}: port must be 1-65535"
    if re.fullmatch(r"/dev/\S+?(,\d+)?", url):
        return None if Path(url.split(",")[0]).exists() else f"--mavlink {url!r}: no such serial device"
    return f"--mavlink {url!r} is not a MAVLink URL; use one of {', '.join(URL_FORMS)}"


def load_key(path: str | Path) -> bytes:
    """A MAVLink 2 signing key: a file holding 32 bytes, raw or as 64 hex digits."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise LinkError(f"--signing-key {path}: {exc.strerror}") from None
    text = data.strip()
    if re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    if len(data) == 32:
        return data
    raise LinkError(f"--signing-key {path}: must hold 32 bytes, raw or as 64 hex digits (it has {len(data)} bytes)")


def open_link(url: str, sysid: int, compid: int, key: bytes | None = None):
    """A pymavlink connection speaking MAVLink 2 as (sysid, compid); with a key, every frame out is signed and every
    unsigned or wrongly signed frame in is refused (pymavlink counts them)."""
    problem = url_problem(url)
    if problem:
        raise LinkError(problem)
    serial = url.startswith("/dev/")
    try:
        conn = mavutil.mavlink_connection(url.split(",")[0] if serial else url,
                                          baud=int(url.split(",")[1]) if serial and "," in url else 57600,
                                          source_system=sysid, source_component=compid, autoreconnect=False,
                                          dialect="common")
    except Exception as exc:  # pymavlink raises bare OSError/socket errors with no URL in them
        raise LinkError(f"--mavlink {url}: {getattr(exc, 'strerror', None) or exc}") from None
    conn.mav.robust_parsing = True  # garbage is skipped (and counted as bad data), never raised
    if getattr(conn, "udp_server", False) and hasattr(conn, "clients"):
        _one_thread_at_a_time(conn)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: False)
    return conn


def _one_thread_at_a_time(conn) -> None:
    """pymavlink's udpin link sends every frame to each client it has heard, a set its recv() adds to. With our Reader
    thread receiving while another thread sends, the send's loop over that set raised "Set changed size during
    iteration" and killed the process (the emulated vehicle, when a second peer wrote to it mid-flight). One lock
    around both; recv does not block (the socket is non-blocking), so the lock is held only briefly."""
    lock = threading.Lock()
    recv, write = conn.recv, conn.write

    def locked_recv(n=None):
        with lock:
            return recv(n)

    def locked_write(buf):
        with lock:
            return write(buf)

    conn.recv, conn.write = locked_recv, locked_write


def refused_frames(conn) -> int:
    """Frames the parser refused: bad signatures, replays and unsigned frames on a signed link."""
    s = conn.mav.signing
    return s.badsig_count + s.reject_count


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass
class Frame:
    """One received MAVLink message with who sent it."""

    msg: object
    sysid: int
    compid: int

    @property
    def kind(self) -> str:
        return self.msg.get_type()


MAX_BACKLOG = 256  # frames waiting for the main loop (a few ticks of a busy link); a flood beyond is dropped
# unparsed bytes pymavlink may hold: it skips garbage one byte per parse but takes a whole datagram per read, so a
# flood of it grew its buffer without bound (48 MB in 10 s from 50 sockets); past this the backlog is dropped
MAX_UNPARSED_BYTES = 1 << 16


class Reader:
    """Reads frames on a thread and hands the ones addressed to us (or to everyone) to `put`; what is not ours,
    not parsable or not signed right is dropped and counted."""

    def __init__(self, conn, own_sysid: int | None, put, peer_sysid: int | None = None, backlog=None) -> None:
        """backlog(): how many frames wait to be handled; past MAX_BACKLOG a flood's frames are dropped, not kept."""
        self.conn, self.own, self.peer, self.put = conn, own_sysid, peer_sysid, put
        self.backlog = backlog or (lambda: 0)
        self.ignored = 0  # another system's traffic, or addressed to another system
        self.bad = 0  # unparsable bytes
        self.dropped = 0  # ours, but more than MAX_BACKLOG were waiting
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="mavlink-reader", daemon=True)

    def start(self) -> Reader:
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except Exception:  # a socket error or a frame pymavlink could not take: counted, the link lives on
                self.bad += 1
                continue
            mav = self.conn.mav
            if mav.buf_len() > MAX_UNPARSED_BYTES:
                mav.buf, mav.buf_index = bytearray(), 0
                self.bad += 1
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            src = msg.get_srcSystem()
            target = getattr(msg, "target_system", 0)
            if (self.peer is not None and src != self.peer) or (self.own is not None and target not in (0, self.own)):
                self.ignored += 1
                continue
            if self.backlog() >= MAX_BACKLOG:
                self.dropped += 1
                continue
            self.put(("mavlink", Frame(msg, src, msg.get_srcComponent())))
