"""bench/delay_proxy.py on loopback: data intact and in order both ways, every chunk at least the delay late,
the chunks of one direction held together (not relayed one delay after another), ends of stream passed on,
and a target that refuses counted and the client closed, the relay serving on."""

from __future__ import annotations

import os
import socket
import struct
import threading
import time

import pytest

from bench.delay_proxy import DelayProxy, ProxyThread, split_address


class Server:
    """A loopback TCP server in a thread: `handle(conn)` for each connection it accepts."""

    def __init__(self, handle) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = self.sock.getsockname()
        self.handle = handle
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._one, args=(conn,), daemon=True).start()

    def _one(self, conn: socket.socket) -> None:
        with conn:
            self.handle(conn)

    def close(self) -> None:
        self.sock.close()


def echo(conn: socket.socket) -> None:
    """Echoes until the client's end of stream, then closes (the client's read then ends too)."""
    while data := conn.recv(65536):
        conn.sendall(data)


def recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        data = sock.recv(n - len(out))
        if not data:
            raise EOFError(f"end of stream after {len(out)} of {n} bytes")
        out += data
    return bytes(out)


@pytest.fixture
def relay():
    """relay(target, delay_s) -> the ProxyThread listening on loopback; all stopped at teardown."""
    started = []

    def make(target: tuple[str, int], delay_s: float) -> ProxyThread:
        started.append(ProxyThread(DelayProxy(("127.0.0.1", 0), target, delay_s)))
        return started[-1]

    yield make
    for p in started:
        p.stop()


def test_bytes_arrive_intact_and_in_order_both_ways_and_the_end_of_stream_is_passed_on(relay):
    server = Server(echo)
    proxy = relay(server.address, 0.005)
    payload = os.urandom(3 * 2**20)
    received = bytearray()
    with socket.create_connection(proxy.address) as sock:

        def read_all() -> None:
            while data := sock.recv(65536):
                received.extend(data)

        reader = threading.Thread(target=read_all)
        reader.start()
        offset, sizes = 0, [1, 7, 1000, 65536, 200_000, 13]
        while offset < len(payload):  # writes of many sizes: the relay's chunks do not line up with them
            size = sizes[offset % len(sizes)]
            sock.sendall(payload[offset : offset + size])
            offset += size
        sock.shutdown(socket.SHUT_WR)  # the echo server sees the end only through the relay's half-close
        reader.join(timeout=120)
    server.close()
    assert not reader.is_alive()  # the server's close came back through the relay as an end of stream
    assert bytes(received) == payload


def test_each_message_arrives_at_least_the_delay_after_it_was_sent(relay):
    delay_s = 0.15
    arrivals: list[tuple[int, float]] = []

    def timestamp(conn: socket.socket) -> None:
        while True:
            try:
                (index,) = struct.unpack("!I", recv_exactly(conn, 4))
            except EOFError:
                return
            arrivals.append((index, time.monotonic()))

    server = Server(timestamp)
    proxy = relay(server.address, delay_s)
    sent = []
    with socket.create_connection(proxy.address) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for i in range(8):
            sent.append(time.monotonic())
            sock.sendall(struct.pack("!I", i))
            time.sleep(0.03)
        sock.shutdown(socket.SHUT_WR)
        # the round trip too: the echo-less server closes once it read the end, which comes back delayed
        sock.recv(1)
    server.close()
    assert [i for i, _ in arrivals] == list(range(8))
    late = [t - sent[i] for i, t in arrivals]
    assert min(late) >= delay_s, late


def test_a_round_trip_is_delayed_each_way(relay):
    delay_s = 0.1
    server = Server(echo)
    proxy = relay(server.address, delay_s)
    with socket.create_connection(proxy.address) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        trips = []
        for i in range(5):
            t0 = time.monotonic()
            sock.sendall(bytes([i]) * 100)
            assert recv_exactly(sock, 100) == bytes([i]) * 100
            trips.append(time.monotonic() - t0)
    server.close()
    assert min(trips) >= 2 * delay_s, trips


def test_the_chunks_of_a_direction_are_held_together_not_one_delay_after_another(relay):
    """Ten messages sent 20 ms apart through a 1 s delay: the relay holds them at once (each waits for its
    own arrival + delay). A relay that slept the delay per chunk before reading the next would hold one."""
    server = Server(echo)
    proxy = relay(server.address, 1.0)
    with socket.create_connection(proxy.address) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for i in range(10):
            sock.sendall(bytes([i]) * 10)
            time.sleep(0.02)
        assert recv_exactly(sock, 100) == b"".join(bytes([i]) * 10 for i in range(10))
    server.close()
    assert proxy.proxy.most_held >= 2


def test_a_target_that_refuses_is_counted_the_client_closed_and_the_relay_serves_on(relay):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        closed_port = s.getsockname()[1]
    proxy = relay(("127.0.0.1", closed_port), 0.01)
    with socket.create_connection(proxy.address) as sock:
        sock.settimeout(30)
        assert sock.recv(1) == b""  # closed by the relay, not left hanging
    assert proxy.proxy.refused == 1 and proxy.proxy.connections == 1
    proxy.proxy.target = Server(echo).address  # the same relay, now with a target that accepts
    with socket.create_connection(proxy.address) as sock:
        sock.sendall(b"again")
        assert recv_exactly(sock, 5) == b"again"


def test_addresses_and_delays_are_checked():
    assert split_address("10.233.0.1:7447") == ("10.233.0.1", 7447)
    assert split_address("[::1]:80") == ("::1", 80)
    for bad in ("10.233.0.1", ":80", "host:port"):
        with pytest.raises(ValueError, match="host:port"):
            split_address(bad)
    with pytest.raises(ValueError, match="negative"):
        DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 1), -0.001)
