"""Every link backend keeps one contract (mavlink/transport.py): real sockets, a real pty."""

import os
import select
import time

import pytest

from bpe_mav.mavlink.codec import Codec, mavlink
from bpe_mav.mavlink.transport import Link, LinkClosed, LinkError, MemoryNetwork, SerialLink, open_link


def _pair(kind: str, port: int) -> tuple[Link, Link]:
    """(listening end, client end) of one backend."""
    if kind == "udp":
        return open_link(f"udpin:127.0.0.1:{port}"), open_link(f"udpout:127.0.0.1:{port}")
    if kind == "tcp":
        server = open_link(f"tcpin:127.0.0.1:{port}")
        return server, open_link(f"tcp:127.0.0.1:{port}")
    net = MemoryNetwork()
    server = net.link("memory server", bind=("memory", port))
    return server, net.link("memory client", peer=server.address)


def _read(link: Link, want: int, timeout_s: float = 3.0) -> list[tuple[bytes, object]]:
    """Whatever arrives until ``want`` bytes are in (a stream may split or join writes)."""
    got: list[tuple[bytes, object]] = []
    end = time.monotonic() + timeout_s
    while sum(len(d) for d, _ in got) < want and time.monotonic() < end:
        fd = link.fileno()
        if fd >= 0:
            select.select([fd], [], [], max(0.0, end - time.monotonic()))
        got += link.recv()
    return got


@pytest.mark.parametrize("kind", ["udp", "tcp", "memory"])
def test_each_backend_carries_mavlink_both_ways_behind_one_interface(kind):
    from conftest import free_port_block

    server, client = _pair(kind, free_port_block(1))
    with server, client:
        tx, rx = Codec(1, 1), Codec(245, 190)
        hb = tx.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        if not server.stream:
            server.send(hb)  # a listening datagram link answers nobody until told whom
            assert server.stats.unanswered == 1
        if kind == "tcp":
            select.select([], [client.fileno()], [], 3.0)  # connected (the server accepts on its first recv)
        client.send(hb)
        got = _read(server, len(hb))
        data = b"".join(d for d, _ in got)
        assert [m.get_type() for m in rx.decode(data, stream=server.stream)] == ["HEARTBEAT"]
        senders = {addr for _, addr in got}
        if server.stream:
            assert senders == {None}
        else:
            (sender,) = senders
            server.answer(sender)
        server.send(hb * 3)
        back = b"".join(d for d, _ in _read(client, 3 * len(hb)))
        assert [m.get_type() for m in Codec(245, 190).decode(back, stream=client.stream)] == ["HEARTBEAT"] * 3
        assert client.stats.bytes_out == len(hb) and client.stats.bytes_in == 3 * len(hb)
    for link in (server, client):  # the with block closed both
        assert link.closed
        with pytest.raises(LinkClosed, match="after close"):
            link.recv()
        with pytest.raises(LinkClosed):
            link.send(b"x")


def test_memory_links_are_selectable_only_while_something_waits():
    net = MemoryNetwork()
    a, b = net.pair()
    fd = b.fileno()
    assert select.select([fd], [], [], 0)[0] == []
    for k in range(5):
        a.send(bytes([k]))
    assert select.select([fd], [], [], 0)[0] == [fd]
    assert b.recv(limit=2) == [(b"\x00", a.address), (b"\x01", a.address)]
    assert select.select([fd], [], [], 0)[0] == [fd]  # three still wait
    assert [d for d, _ in b.recv()] == [b"\x02", b"\x03", b"\x04"]
    assert select.select([fd], [], [], 0)[0] == []
    a.send_to(b"nobody", ("memory", 999))  # lost, as a datagram to a closed port is
    assert net.lost == 1 and a.stats.send_errors == 1
    b.close()
    a.send(b"after")  # the peer has gone: lost, never raised
    assert net.lost == 2
    with pytest.raises(LinkError, match="already in use"):
        net.link("again", bind=a.address)


def test_serial_link_on_a_pty_carries_frames_split_anywhere():
    pytest.importorskip("serial", reason="pyserial is in the test extra")
    master, slave = os.openpty()
    try:
        with SerialLink("serial:pty", os.ttyname(slave), 57600) as link:
            tty = __import__("tty")
            tty.setraw(master)
            tty.setraw(slave)
            frame = Codec(1, 1).encode(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
            os.write(master, frame[:5])
            os.write(master, frame[5:] + frame)
            got = _read(link, 2 * len(frame))
            assert {addr for _, addr in got} == {None} and link.stream
            rx = Codec(245, 190)
            msgs = [m for d, _ in got for m in rx.decode(d, stream=True)]
            assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HEARTBEAT"]
            link.send(frame)
            out = b""
            while len(out) < len(frame):
                select.select([master], [], [], 3.0)
                out += os.read(master, 1024)
            assert out == frame
    finally:
        os.close(master)
        os.close(slave)
