"""What the embedded bus's server and clients share: addresses, records, frame checks.

Every record on a connection is one fixed header, :data:`HEADER`, followed by
``length`` payload bytes::

    kind u8 | flags u8 | dlc u8 | length u16 | arbitration_id u32 | t1 f64 | t2 f64

- ``FRAME`` client -> server: ``t1`` is the send time; server -> client:
  ``t1`` start of frame, ``t2`` end of the frame's bus slot (see below).
- ``HELLO`` client -> server: ``arbitration_id`` = bitrate (0: any), ``t1`` =
  data bitrate (0: any), ``t2`` = protocol version, flags ``H_*``.
- ``WELCOME`` server -> client: the bus settings, same fields; ``REFUSE``:
  payload is the reason (UTF-8); flag ``H_DIRECT``: frames go node to node
  (:mod:`rig.bus.embedded.direct`); payload :data:`EPOCH`: the server's
  offset from bus time to epoch seconds, the same for every node, so that all
  nodes stamp one frame with one float. ``JOIN`` client -> server: payload = the
  node's 8-byte FIFO token, after it joined the direct table. ``STATS``:
  request (empty) / reply (JSON).

Times on the wire are CLOCK_MONOTONIC seconds (``time.monotonic()``, the same clock as
``time.perf_counter()`` on Linux), shared by every process on the host.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import re
import socket
import stat
import struct
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator

try:
    import fcntl
except ImportError:  # not on Windows: there the starter race is not guarded
    fcntl = None  # type: ignore[assignment]

from rig.bus.bitlen import FD_LENGTHS
from rig.errors import BusDeadError, BusError, ConfigError, FrameError

VERSION = 1
HEADER = struct.Struct("<BBBHIdd")
EPOCH = struct.Struct("<d")  # WELCOME's payload: epoch seconds minus bus time
_HSIZE = HEADER.size
MAX_PAYLOAD = 64
MAX_CONTROL_PAYLOAD = 60000

# record kinds
FRAME, HELLO, WELCOME, REFUSE, STATS, JOIN = 1, 2, 3, 4, 5, 6

# frame flags
EXT, RTR, FD, BRS, ESI, OWN = 1, 2, 4, 8, 16, 32
FRAME_FLAGS = EXT | RTR | FD | BRS | ESI

# hello / welcome flags
H_FD, H_FD_GIVEN, H_IDEAL, H_TIMING_GIVEN, H_OWN, H_MONITOR, H_DIRECT = 1, 2, 4, 8, 16, 32, 64
H_KNOWN = H_FD | H_FD_GIVEN | H_IDEAL | H_TIMING_GIVEN | H_OWN | H_MONITOR

TIMINGS = ("bitrate", "ideal")
# set (non-empty): the per-frame path in Python even where its C module is built
# (rig.bus.embedded._fast), to compare the two or to test the Python one
PURE_ENV = "HILRIG_PURE_PYTHON"
# the C module's interface (API in _fast.c); one built from another _fast.c (a source tree
# updated without a reinstall) is not used: the Python path runs, and a warning says so
FAST_API = 2
_CHANNEL = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")
_FD_LENGTH_SET = frozenset(FD_LENGTHS)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


def fast_module() -> Any:
    """The per-frame path in C (rig.bus.embedded._fast), or None.

    None where it was not built, and where :data:`PURE_ENV` is set: read when
    a node opens the bus, so a test or benchmark can choose per node.
    """
    if os.environ.get(PURE_ENV):
        return None
    try:
        from rig.bus.embedded import _fast
    except ImportError:
        return None
    if getattr(_fast, "API", None) != FAST_API:
        _warn_stale(_fast)
        return None
    return _fast


@functools.cache
def _warn_stale(fast: Any) -> None:
    warnings.warn(f"{fast.__file__} was built from another version of _fast.c (API "
                  f"{getattr(fast, 'API', 1)}, this source needs {FAST_API}): the embedded bus uses its Python "
                  f"path, slower; reinstall hilrig (pip install -e .) to rebuild it", RuntimeWarning, stacklevel=3)


def check_channel(channel: object) -> str:
    """The channel name as a string; it names files, so keep it plain."""
    name = str(channel)
    if not _CHANNEL.match(name) or name.startswith("."):
        raise ConfigError(f"embedded bus channel {name!r} is not a plain name "
                          f"(letters, digits, '_', '.', '-'; at most 64)")
    return name


def check_bitrate(value: object, what: str = "bitrate") -> int:
    """A bitrate in bit/s, 1 kbit/s .. 16 Mbit/s."""
    try:
        rate = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{what} {value!r} is not a number of bit/s") from None
    if not rate.is_integer() or not 1_000 <= rate <= 16_000_000:
        raise ConfigError(f"{what} {value!r} is not a whole number of bit/s in 1000..16000000")
    return int(rate)


def _uid() -> int:
    return os.getuid() if hasattr(os, "getuid") else -1


def _check_private(path: Path, st: os.stat_result) -> None:
    """Refuse ``path`` unless it is a real directory of this user that no one else can enter."""
    problem = None
    if stat.S_ISLNK(st.st_mode):
        problem = "is a symbolic link"
    elif not stat.S_ISDIR(st.st_mode):
        problem = "is not a directory"
    elif hasattr(os, "getuid") and st.st_uid != _uid():
        problem = f"belongs to uid {st.st_uid}, not to this user (uid {_uid()})"
    elif hasattr(os, "getuid") and st.st_mode & 0o077:
        problem = f"has mode {stat.S_IMODE(st.st_mode):04o}: others may enter it (0700 needed)"
    if problem:
        raise BusError(f"the embedded bus runtime directory {path} {problem}; refusing to use "
                       f"it (another user may have planted it): remove it, or set "
                       f"HILRIG_RUNTIME_DIR or XDG_RUNTIME_DIR to a private directory")


def runtime_dir() -> Path:
    """Per-user directory of the servers' sockets, locks and logs.

    ``$HILRIG_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/hilrig``, else
    ``<tmp>/hilrig-<uid>``; created mode 0700.  An existing one is used only
    if it is a real directory (not a link) of this user with mode 0700:
    another local user could otherwise plant links or a fake server in it.
    """
    explicit = os.environ.get("HILRIG_RUNTIME_DIR")
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if explicit:
        path = Path(explicit)
    elif xdg and os.path.isdir(xdg) and os.access(xdg, os.W_OK):
        path = Path(xdg) / "hilrig"
    else:
        path = Path(tempfile.gettempdir()) / f"hilrig-{_uid() if _uid() >= 0 else os.getpid()}"
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            os.mkdir(path, 0o700)  # EEXIST if someone raced us: checked below like any other
            os.chmod(path, 0o700)  # whatever the umask
        except FileExistsError:
            pass
        except OSError as exc:
            raise BusError(f"cannot create the embedded bus runtime directory {path}: {exc}; "
                           f"set HILRIG_RUNTIME_DIR to a writable directory") from exc
        st = os.lstat(path)
    _check_private(path, st)
    return path


def open_private(path: Path, flags: int, mode: int = 0o600) -> int:
    """``os.open`` of a regular file of this user, never through a symbolic link."""
    try:
        fd = os.open(path, flags | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as exc:
        raise BusError(f"embedded bus: cannot open {path}: {exc}") from exc
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or hasattr(os, "getuid") and st.st_uid != _uid():
        os.close(fd)
        raise BusError(f"embedded bus: {path} is not a regular file of this user; refusing it")
    return fd


def use_unix() -> bool:
    return hasattr(socket, "AF_UNIX")


def socket_path(channel: str) -> Path:
    """The Unix socket of ``channel`` (or, without AF_UNIX, its TCP port file)."""
    return runtime_dir() / (f"{channel}.sock" if use_unix() else f"{channel}.port")


# sun_path holds 108 bytes, its NUL included (Linux); pytest's temporary directories, or a deep
# HILRIG_RUNTIME_DIR, pass that with a long channel name
_SUN_PATH_MAX = 107


@contextlib.contextmanager
def unix_address(path: Path) -> Iterator[str]:
    """``path`` as an AF_UNIX address for ``bind`` or ``connect``, for the length of the block.

    A path longer than ``sun_path`` holds is the same file reached through a
    descriptor of its directory (``/proc/self/fd/N/NAME``, Linux).
    """
    if len(os.fsencode(path)) <= _SUN_PATH_MAX or not os.path.isdir("/proc/self/fd"):
        yield str(path)
        return
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_PATH", 0)
                  | getattr(os, "O_CLOEXEC", 0))
    try:
        yield f"/proc/self/fd/{dfd}/{path.name}"
    finally:
        os.close(dfd)


class ServerGoneError(BusDeadError):
    """The bus server of a channel exited (or was killed) while this node was on it."""


def _check_socket_file(path: Path) -> None:
    """Refuse a socket file that is not this user's (FileNotFoundError: none there)."""
    st = os.lstat(path)
    if not stat.S_ISSOCK(st.st_mode) or st.st_uid != _uid():
        what = "is not a socket" if not stat.S_ISSOCK(st.st_mode) else \
            f"belongs to uid {st.st_uid}, not to this user (uid {_uid()})"
        raise BusError(f"embedded bus: {path} {what}; refusing to join it (it is not a bus "
                       f"server of this user): remove it")


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a Unix socket (at its connect)."""
    cred = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _CRED.size)
    return _CRED.unpack(cred)


def connect(channel: str, timeout: float) -> socket.socket:
    """A connected socket to ``channel``'s server; OSError if none is listening.

    :class:`BusError` if the socket there or its server is not this user's:
    a node must never join another user's bus.
    """
    path = socket_path(channel)
    if use_unix():
        if hasattr(os, "getuid"):
            _check_socket_file(path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        target: object = path
    else:
        port = int(path.read_text())  # FileNotFoundError / ValueError: no server
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        target = ("127.0.0.1", port)
    sock.settimeout(timeout)
    try:
        if isinstance(target, Path):
            with unix_address(target) as address:
                sock.connect(address)
        else:
            sock.connect(target)
        if use_unix() and hasattr(socket, "SO_PEERCRED"):
            pid, uid, _gid = peer_credentials(sock)
            if uid != _uid():
                raise BusError(f"embedded bus channel {channel!r}: the server at {path} "
                               f"(pid {pid}) runs as uid {uid}, not as this user (uid "
                               f"{_uid()}); refusing to join it")
    except BaseException:
        sock.close()
        raise
    return sock


def server_pid(channel: str) -> int | None:
    """The pid of the live server of ``channel`` (this user's), or None if none serves it."""
    try:
        sock = connect(channel, 2.0)
    except (OSError, ValueError):
        return None
    with sock:
        if use_unix() and hasattr(socket, "SO_PEERCRED"):
            return peer_credentials(sock)[0]
        return 0  # no credentials on this host: a server listens, pid unknown


def channel_in_use(channel: str) -> bool:
    """Whether a live bus server serves ``channel`` now (a run of its own may not start there).

    :class:`BusError` if the channel's socket is another user's (refuse that too).
    """
    return server_pid(check_channel(channel)) is not None


def server_gone(channel: str, sock: socket.socket) -> ServerGoneError:
    """The error a node raises when its connection to the server ends: it names the server."""
    try:
        pid: object = peer_credentials(sock)[0]  # kept by the kernel after the peer died
    except (OSError, AttributeError):
        pid = "unknown"
    return ServerGoneError(f"the bus server of channel {channel} (pid {pid}) is gone")


def split_records(buf: bytes | bytearray) -> tuple[list[tuple], int]:
    """The whole records at the start of ``buf`` and how many bytes they take.

    Each is ``(kind, flags, dlc, arbitration_id, t1, t2, payload)``; a record
    cut at the end stays for the next read.  (The server's reader of client
    connections checks each length first: it drops a peer that lies.)
    """
    out, off, n, unpack = [], 0, len(buf), HEADER.unpack_from
    while n - off >= _HSIZE:
        kind, flags, dlc, length, aid, t1, t2 = unpack(buf, off)
        end = off + _HSIZE + length
        if end > n:
            break
        out.append((kind, flags, dlc, aid, t1, t2, bytes(buf[off + _HSIZE:end])))
        off = end
    return out, off


def check_frame(arbitration_id: int, flags: int, dlc: int, length: int, fd_bus: bool) -> None:
    """Raise :class:`FrameError` unless the frame can go on this bus."""
    if not flags and 0 <= arbitration_id <= 0x7FF and dlc == length <= 8:
        return  # a classic data frame with an 11-bit ID: most frames, decided at once
    if flags & ~FRAME_FLAGS:
        raise FrameError(f"frame 0x{arbitration_id:X}: unknown flag bits 0x{flags:02X}",
                         arbitration_id)
    if not 0 <= arbitration_id <= (0x1FFFFFFF if flags & EXT else 0x7FF):
        kind = "29-bit limit 0x1FFFFFFF" if flags & EXT else \
            "11-bit limit 0x7FF (set is_extended_id for a 29-bit ID)"
        raise FrameError(f"arbitration ID 0x{arbitration_id:X} exceeds the {kind}",
                         arbitration_id)
    if flags & FD:
        if not fd_bus:
            problem = "is a CAN FD frame but the bus is classic CAN (open it with fd=True)"
        elif flags & RTR:
            problem = ": CAN FD has no remote frames"
        elif length not in _FD_LENGTH_SET:
            problem = (f": CAN FD payload of {length} bytes is not one of "
                       f"{', '.join(map(str, FD_LENGTHS))}")
        elif dlc != length:
            problem = f": DLC {dlc} does not match its {length} data bytes"
        else:
            return
    elif flags & (BRS | ESI):
        problem = ": bitrate switch / ESI need a CAN FD frame"
    elif dlc > 8:
        problem = f": DLC {dlc} exceeds 8 on classic CAN"
    elif flags & RTR:
        if not length:
            return
        problem = f": a remote frame carries no data ({length} bytes given)"
    elif length != dlc:
        problem = f": DLC {dlc} does not match its {length} data bytes"
    else:
        return
    # the message is only built for a frame that fails: the per-frame path stays short
    raise FrameError(f"frame 0x{arbitration_id:X}{'' if problem[0] == ':' else ' '}{problem}",
                     arbitration_id)


def arbitration_key(arbitration_id: int, flags: int) -> int:
    """Lower wins: the arbitration field's bits (0 dominant) as one integer.

    Standard: ID, RTR, IDE=0; extended: base ID, SRR=1, IDE=1, ID extension,
    RTR.  So at equal base ID a standard data frame beats an extended one,
    and data beats remote.
    """
    rtr = 1 if flags & RTR and not flags & FD else 0
    if flags & EXT:
        return (((arbitration_id >> 18) << 2 | 0b11) << 19) | (arbitration_id & 0x3FFFF) << 1 | rtr
    return (arbitration_id << 2 | rtr << 1) << 19


@contextlib.contextmanager
def channel_lock(channel: str, remove: bool = False) -> Iterator[None]:
    """Hold the channel's lock file: one starter (or closer) of its server at a time.

    ``remove``: unlink the lock file before releasing it (the server, when it
    exits).  A waiter that then gets the lock on the unlinked file sees that
    the path no longer names it and locks the path anew.
    """
    path = runtime_dir() / f"{channel}.lock"
    while True:
        fd = open_private(path, os.O_RDWR | os.O_CREAT)
        if fcntl is None:
            break
        fcntl.flock(fd, fcntl.LOCK_EX)  # held for a server start: well under a second
        try:
            here = os.lstat(path)
        except FileNotFoundError:
            here = None
        mine = os.fstat(fd)
        if here is not None and (here.st_ino, here.st_dev) == (mine.st_ino, mine.st_dev):
            break
        os.close(fd)  # its holder removed it meanwhile
    try:
        yield
    finally:
        if remove:
            path.unlink(missing_ok=True)
        os.close(fd)  # releases the lock


def check_hello(flags: int, dlc: int, length: int, bitrate: int, data_bitrate: float,
                version: float) -> str | None:
    """What is malformed in a HELLO record's fields (None: well formed).

    Every field comes from another process: a NaN, an infinity, a fraction or
    an unknown bit must cost only that connection.
    """
    if flags & ~H_KNOWN:
        return f"unknown hello flag bits 0x{flags & ~H_KNOWN:02X}"
    if dlc or length:
        return f"a hello carries no DLC or payload ({dlc}, {length} bytes given)"
    if bitrate and not 1_000 <= bitrate <= 16_000_000:
        return f"bitrate {bitrate} is out of 1000..16000000"
    if not math.isfinite(data_bitrate) or data_bitrate and (
            not data_bitrate.is_integer() or not 1_000 <= data_bitrate <= 16_000_000):
        return f"data bitrate {data_bitrate!r} is not 0 or a whole number in 1000..16000000"
    if not math.isfinite(version):
        return f"protocol version {version!r} is not a number"
    return None
