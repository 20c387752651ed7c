"""Links: one interface (``Link``), backends for UDP, TCP, serial and memory.

    udpin:HOST:PORT   listen on HOST:PORT; send to whoever the caller answers (PX4 SITL's 14540+i)
    udp:HOST:PORT     same as udpin
    udpout:HOST:PORT  send to HOST:PORT from an ephemeral port, read replies there
    tcp:HOST:PORT     connect to a TCP server (ArduPilot SITL's 5760+10i), reconnecting
    tcpin:HOST:PORT   accept one TCP client
    serial:DEVICE[:BAUD] or DEVICE[,BAUD]  a serial port (needs pyserial)

Every link has ``fileno()`` for a selector, ``send(bytes)`` to its peer, ``send_to(bytes,
addr)``, ``recv() -> [(bytes, sender)]`` (whatever arrived, never blocking; the sender is
None on a point-to-point link), ``answer(addr)`` (where a listening link sends from now
on; a controller answers only where its vehicle's valid messages came from), ``stream``
(True for byte streams, whose chunks may split MAVLink frames), ``stats`` and ``close()``;
each is a context manager. Send errors (no peer yet, ECONNREFUSED) are counted, never
raised; use after ``close()`` raises ``LinkClosed``.

``MemoryNetwork`` is the in-process backend: links bound to addresses of one network,
datagrams handed over in memory (no syscall unless a selector asked for ``fileno()``).
"""

from __future__ import annotations

import errno
import os
import socket
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

from bpe_mav.errors import BpeMavError

MAX_DATAGRAM = 65535
Address = tuple[str, int]


class LinkError(BpeMavError, OSError):
    """A link could not be opened (bad connection string, port in use, no device)."""


class LinkClosed(LinkError):
    """A link was used after close()."""


@dataclass(slots=True)
class LinkStats:
    bytes_in: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    unanswered: int = 0  # sends on a listening link before anyone was answered


class Link(ABC):
    """One MAVLink link; see the module docstring for the contract every backend keeps."""

    url: str
    stream: bool = False
    peer: Address | None = None  # where send() goes (datagram links); None on point-to-point links
    closed: bool = False

    def __init__(self, url: str) -> None:
        self.url = url
        self.stats = LinkStats()

    @abstractmethod
    def fileno(self) -> int:
        """A file descriptor that is readable when recv() has something (-1: none right now)."""

    @abstractmethod
    def send(self, data: bytes) -> None:
        """Send to the peer; counted in stats, never raised, when it cannot be."""

    def send_to(self, data: bytes, addr: Address) -> None:
        """Send to ``addr`` (datagram links; a point-to-point link has one peer whatever the address)."""
        self.send(data)

    @abstractmethod
    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        """Datagrams or chunks waiting (at most ``limit``), with their senders (None on a
        point-to-point link). With ``limit=1`` and a level-triggered selector, one read per
        readiness event: no failing read to find the queue empty."""

    def answer(self, addr: Address) -> None:
        """From now on send() goes to ``addr`` (listening datagram links; others have one peer)."""

    def close(self) -> None:
        self.closed = True

    def _check_open(self) -> None:
        if self.closed:
            raise LinkClosed(f"{self.url}: link used after close()")

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


class UdpLink(Link):
    """A UDP socket bound to ``bind`` (an ephemeral port if None), sending to ``peer``
    (None: to whoever the caller answers)."""

    def __init__(self, url: str, *, bind: Address | None, peer: Address | None) -> None:
        super().__init__(url)
        self.peer = peer
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        try:
            self.sock.bind(bind if bind is not None else ("0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"{url}: cannot bind {bind}: {exc.strerror or exc}") from None
        self.sock.setblocking(False)

    def fileno(self) -> int:
        self._check_open()
        return self.sock.fileno()

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, data: bytes) -> None:
        dest = self.peer
        if dest is None:
            self.stats.unanswered += 1
            return
        self.send_to(data, dest)

    def send_to(self, data: bytes, addr: Address) -> None:
        """Send one datagram to ``addr`` (relays to several peers from one socket)."""
        self._check_open()
        try:
            self.sock.sendto(data, addr)
            self.stats.bytes_out += len(data)
        except OSError:
            self.stats.send_errors += 1

    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        self._check_open()
        out: list[tuple[bytes, Address | None]] = []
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

    def answer(self, addr: Address) -> None:
        self.peer = addr

    def close(self) -> None:
        super().close()
        self.sock.close()


class TcpLink(Link):
    """A TCP client (``listen=False``, reconnects on loss) or a one-client server."""

    stream = True

    def __init__(self, url: str, addr: Address, *, listen: bool) -> None:
        super().__init__(url)
        self.addr, self.listen = addr, listen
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
        self._check_open()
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
        self._check_open()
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

    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        self._check_open()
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
        out: list[tuple[bytes, Address | None]] = []
        while len(out) < limit:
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
            out.append((data, None))
        return out

    def _drop(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def close(self) -> None:
        super().close()
        self._drop()
        if self.server is not None:
            self.server.close()


class SerialLink(Link):
    """A serial port through pyserial (optional dependency)."""

    stream = True

    def __init__(self, url: str, device: str, baud: int) -> None:
        super().__init__(url)
        try:
            import serial  # type: ignore[import-not-found]
        except ImportError:
            raise LinkError(f"{url}: serial links need pyserial (pip install 'bpe-mav[serial]')") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        except (OSError, ValueError, serial.SerialException) as exc:
            raise LinkError(f"{url}: cannot open {device}: {exc}") from None

    def fileno(self) -> int:
        self._check_open()
        return self.port.fileno()

    def send(self, data: bytes) -> None:
        self._check_open()
        try:
            self.port.write(data)
            self.stats.bytes_out += len(data)
        except Exception:  # pyserial raises its own SerialTimeoutException
            self.stats.send_errors += 1

    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        self._check_open()
        data = self.port.read(self.port.in_waiting or 0)
        self.stats.bytes_in += len(data)
        return [(data, None)] if data else []

    def close(self) -> None:
        super().close()
        self.port.close()


class MemoryNetwork:
    """Datagram links in one process: each bound to an address, delivering to the link bound
    at the destination (a datagram to an unbound address is lost and counted, as UDP's)."""

    def __init__(self) -> None:
        self.bound: dict[Address, MemoryLink] = {}
        self.lost = 0
        self._next_port = 1

    def link(self, url: str, *, bind: Address | None = None, peer: Address | None = None) -> "MemoryLink":
        """A link bound at ``bind`` (a fresh address if None), sending to ``peer``."""
        if bind is None:
            while ("memory", self._next_port) in self.bound:
                self._next_port += 1
            bind = ("memory", self._next_port)
        if bind in self.bound:
            raise LinkError(f"{url}: cannot bind {bind}: address already in use")
        link = MemoryLink(url, self, bind, peer)
        self.bound[bind] = link
        return link

    def pair(self, url: str = "memory") -> tuple["MemoryLink", "MemoryLink"]:
        """Two links that are each other's peer."""
        a = self.link(f"{url} (a)")
        b = self.link(f"{url} (b)", peer=a.address)
        a.peer = b.address
        return a, b


class MemoryLink(Link):
    """One end on a MemoryNetwork. ``fileno()`` makes it selectable: only then does a
    datagram into an empty inbox cost a write to an eventfd (a pipe where there is none)."""

    def __init__(self, url: str, network: MemoryNetwork, address: Address, peer: Address | None) -> None:
        super().__init__(url)
        self.network, self.address, self.peer = network, address, peer
        self.inbox: deque[tuple[bytes, Address]] = deque()
        self._fd: tuple[int, int] | None = None  # (read, write) ends of the readiness signal
        self._signalled = False

    def fileno(self) -> int:
        self._check_open()
        if self._fd is None:
            if hasattr(os, "eventfd"):
                fd = os.eventfd(0, os.EFD_NONBLOCK)
                self._fd = (fd, fd)
            else:  # pragma: no cover - not Linux
                r, w = os.pipe()
                os.set_blocking(r, False)
                self._fd = (r, w)
            if self.inbox:
                self._signal()
        return self._fd[0]

    def _signal(self) -> None:
        if self._fd is not None and not self._signalled:
            os.write(self._fd[1], (1).to_bytes(8, "little"))
            self._signalled = True

    def _deliver(self, data: bytes, sender: Address) -> None:
        self.inbox.append((data, sender))
        self.stats.bytes_in += len(data)
        self._signal()

    def send(self, data: bytes) -> None:
        if self.peer is None:
            self._check_open()
            self.stats.unanswered += 1
            return
        self.send_to(data, self.peer)

    def send_to(self, data: bytes, addr: Address) -> None:
        self._check_open()
        dest = self.network.bound.get(addr)
        if dest is None:
            self.network.lost += 1
            self.stats.send_errors += 1
            return
        self.stats.bytes_out += len(data)
        dest._deliver(bytes(data), self.address)

    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        self._check_open()
        inbox = self.inbox
        if len(inbox) <= limit:
            out: list[tuple[bytes, Address | None]] = list(inbox)
            inbox.clear()
        else:
            out = [inbox.popleft() for _ in range(limit)]
        if self._signalled and not inbox and self._fd is not None:
            os.read(self._fd[0], 8)
            self._signalled = False
        return out

    def answer(self, addr: Address) -> None:
        self.peer = addr

    def close(self) -> None:
        if self.closed:
            return
        super().close()
        self.network.bound.pop(self.address, None)
        if self._fd is not None:
            os.close(self._fd[0])
            if self._fd[1] != self._fd[0]:
                os.close(self._fd[1])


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
