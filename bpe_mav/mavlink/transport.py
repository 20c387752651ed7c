"""Links from pymavlink-style connection strings, as small non-blocking socket wrappers.

    udpin:HOST:PORT   listen on HOST:PORT, answer whoever sent last (PX4 SITL's 14540+i;
                      a controller narrows this to whoever sent its vehicle's messages)
    udp:HOST:PORT     same as udpin
    udpout:HOST:PORT  send to HOST:PORT from an ephemeral port, read replies there
    tcp:HOST:PORT     connect to a TCP server (ArduPilot SITL's 5760+10i), reconnecting
    tcpin:HOST:PORT   accept one TCP client
    serial:DEVICE[:BAUD] or DEVICE[,BAUD]  a serial port (needs pyserial)

Each link has ``fileno()`` for a selector, ``send(bytes)``, ``recv() -> list[bytes]``
(whatever arrived, never blocking) and ``stream`` (True for byte streams, whose
chunks may split MAVLink frames). Send errors (no peer yet, ECONNREFUSED) are counted,
never raised.
"""

from __future__ import annotations

import errno
import socket
from dataclasses import dataclass

from bpe_mav.errors import BpeMavError

MAX_DATAGRAM = 65535


class LinkError(BpeMavError, OSError):
    """A link could not be opened (bad connection string, port in use, no device)."""


@dataclass(slots=True)
class LinkStats:
    bytes_in: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    unanswered: int = 0  # udpin sends before any peer was heard


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise LinkError(f"connection string {url!r}: expected HOST:PORT after the scheme")
    try:
        p = int(port)
    except ValueError:
        raise LinkError(f"connection string {url!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise LinkError(f"connection string {url!r}: port {p} out of range")
    return host or "0.0.0.0", p


class UdpLink:
    """A UDP socket. ``listen`` binds and answers the last sender; otherwise sends to ``peer``."""

    stream = False

    def __init__(self, url: str, *, bind: tuple[str, int] | None, peer: tuple[str, int] | None) -> None:
        self.url = url
        self.stats = LinkStats()
        self.peer = peer
        self.fixed_peer = peer is not None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        try:
            if bind is not None:
                self.sock.bind(bind)
            else:
                self.sock.bind(("0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"{url}: cannot bind {bind}: {exc.strerror or exc}") from None
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, data: bytes) -> None:
        dest = self.peer
        if dest is None:
            self.stats.unanswered += 1
            return
        try:
            self.sock.sendto(data, dest)
            self.stats.bytes_out += len(data)
        except OSError:
            self.stats.send_errors += 1

    def send_to(self, data: bytes, addr: tuple[str, int]) -> None:
        """Send one datagram to ``addr`` (relays to several peers from one socket)."""
        try:
            self.sock.sendto(data, addr)
            self.stats.bytes_out += len(data)
        except OSError:
            self.stats.send_errors += 1

    def recv(self, limit: int = 1 << 30) -> list[bytes]:
        """Datagrams waiting (at most ``limit``); a listening link (udpin) then answers the last sender.

        With ``limit=1`` and a level-triggered selector, one read per readiness event: no
        failing read (and its exception) to find the queue empty.
        """
        out = self.recv_from(limit)
        if out and not self.fixed_peer:
            self.peer = out[-1][1]
        return [data for data, _ in out]

    def recv_from(self, limit: int = 1 << 30) -> list[tuple[bytes, tuple[str, int]]]:
        """Datagrams waiting (at most ``limit``), with their senders; the peer is left to the
        caller to choose (a controller follows only an address its vehicle's valid messages came from)."""
        out = []
        while len(out) < limit:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                return out
            except OSError as exc:  # ICMP errors surface here on some systems
                if exc.errno in (errno.ECONNREFUSED, errno.ENETUNREACH, errno.EHOSTUNREACH):
                    self.stats.send_errors += 1
                    continue
                raise
            self.stats.bytes_in += len(data)
            out.append((data, addr))
        return out

    def close(self) -> None:
        self.sock.close()


class TcpLink:
    """A TCP client (``listen=False``, reconnects on loss) or a one-client server."""

    stream = True

    def __init__(self, url: str, addr: tuple[str, int], *, listen: bool) -> None:
        self.url, self.addr, self.listen = url, addr, listen
        self.stats = LinkStats()
        self.server: socket.socket | None = None
        self.sock: socket.socket | None = None
        if listen:
            self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self.server.bind(addr)
            except OSError as exc:
                self.server.close()
                raise LinkError(f"{url}: cannot listen on {addr}: {exc.strerror or exc}") from None
            self.server.listen(1)
            self.server.setblocking(False)
        else:
            self._connect()

    def _connect(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        try:
            s.connect(self.addr)
        except BlockingIOError:
            pass
        except OSError:
            s.close()
            return
        self.sock = s

    def fileno(self) -> int:
        if self.sock is not None:
            return self.sock.fileno()
        if self.server is not None:
            return self.server.fileno()
        self._connect()
        return self.sock.fileno() if self.sock is not None else -1

    @property
    def connected(self) -> bool:
        return self.sock is not None

    def send(self, data: bytes) -> None:
        if self.sock is None:
            self.stats.send_errors += 1
            if not self.listen:
                self._connect()
            return
        try:
            self.sock.sendall(data)
            self.stats.bytes_out += len(data)
        except (BlockingIOError, InterruptedError):
            self.stats.send_errors += 1
        except OSError:
            self.stats.send_errors += 1
            self._drop()

    def recv(self) -> list[bytes]:
        if self.sock is None and self.server is not None:
            try:
                conn, _ = self.server.accept()
                conn.setblocking(False)
                self.sock = conn
            except BlockingIOError:
                return []
        if self.sock is None:
            self._connect()
            return []
        out = []
        while True:
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                self._drop()
                return out
            if not data:
                self._drop()
                return out
            self.stats.bytes_in += len(data)
            out.append(data)

    def _drop(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def close(self) -> None:
        self._drop()
        if self.server is not None:
            self.server.close()


class SerialLink:
    """A serial port through pyserial (optional dependency)."""

    stream = True

    def __init__(self, url: str, device: str, baud: int) -> None:
        try:
            import serial  # type: ignore[import-not-found]
        except ImportError:
            raise LinkError(f"{url}: serial links need pyserial (pip install 'bpe-mav[serial]')") from None
        self.url = url
        self.stats = LinkStats()
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        except (OSError, ValueError, serial.SerialException) as exc:
            raise LinkError(f"{url}: cannot open {device}: {exc}") from None

    def fileno(self) -> int:
        return self.port.fileno()

    def send(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.stats.bytes_out += len(data)
        except Exception:  # pyserial raises its own SerialTimeoutException
            self.stats.send_errors += 1

    def recv(self) -> list[bytes]:
        data = self.port.read(self.port.in_waiting or 0)
        self.stats.bytes_in += len(data)
        return [data] if data else []

    def close(self) -> None:
        self.port.close()


Link = UdpLink | TcpLink | SerialLink


def resolve_hosts(flag: str, hosts: list[str] | tuple[str, ...]) -> list[str]:
    """The IPv4 address of each host name, looked up once (a name given to sendto is looked
    up on every datagram). LinkError naming ``flag`` and the host that does not resolve."""
    ips: dict[str, str] = {}
    for h in hosts:
        if h not in ips:
            try:
                ips[h] = socket.gethostbyname(h)
            except (OSError, UnicodeError) as exc:
                raise LinkError(f"{flag}: cannot resolve {h!r}: {exc}") from None
    return [ips[h] for h in hosts]


def open_link(url: str) -> Link:
    """Open a link from a pymavlink-style connection string (see the module docstring)."""
    scheme, sep, rest = url.partition(":")
    if scheme in ("udpin", "udp"):
        return UdpLink(url, bind=_host_port(rest, url), peer=None)
    if scheme == "udpout":
        host, port = _host_port(rest, url)
        return UdpLink(url, bind=None, peer=(socket.gethostbyname(host), port))
    if scheme == "tcp":
        host, port = _host_port(rest, url)
        return TcpLink(url, (host, port), listen=False)
    if scheme == "tcpin":
        return TcpLink(url, _host_port(rest, url), listen=True)
    if scheme == "serial" or url.startswith("/dev/") or url.upper().startswith("COM"):
        spec = rest if scheme == "serial" else url
        device, _, baud = spec.replace(",", ":").partition(":")
        try:
            return SerialLink(url, device, int(baud or 57600))
        except ValueError:
            raise LinkError(f"connection string {url!r}: baud {baud!r} is not a number") from None
    raise LinkError(f"connection string {url!r}: unknown scheme (use udpin:, udpout:, tcp:, tcpin: or serial:)")
