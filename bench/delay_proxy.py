"""A TCP relay that adds a fixed one-way delay to each direction of every connection through it.

The kernel on these machines has no netem qdisc, so latency between the multi-host harness's hosts
(tests/multihost.py) is made in userspace: a host's Zenoh router dials this relay instead of the other
host's router, and the relay forwards each direction `delay` later than it arrived.

Each chunk read from one side is stamped with its arrival time and written to the other side once
`arrival + delay` has passed: a reader and a writer per direction with a queue between them, so the
chunks of one direction are held at once (not one after another: the rate is not capped at one chunk per
delay), stay in their order, and none leaves before its time. An end of stream (or a reset) is passed on
after the same delay, behind the data that came before it.

    python bench/delay_proxy.py --listen 10.233.0.1:7448 --target 10.233.0.1:7447 --delay-ms 20
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
from dataclasses import dataclass

import tyro

log = logging.getLogger("hp.bench.delay_proxy")

_EOF = b""  # the reader's end of stream, passed on as a half-close
_RESET = None  # the reader's connection failed: the other side is aborted, not half-closed


def split_address(address: str) -> tuple[str, int]:
    """`host:port` (an IPv6 host in brackets) as (host, port); ValueError with the address otherwise."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"{address!r} is not host:port")
    return host.strip("[]"), int(port)


class DelayProxy:
    """Relays connections from `listen` to `target`, each direction `delay_s` late.

    Counters: `connections` accepted, `refused` (the target did not accept: the client is closed),
    `most_held` (the most chunks one direction held at once, waiting for their time)."""

    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        delay_s: float,
        chunk_bytes: int = 65536,
        max_held_chunks: int = 1024,
    ) -> None:
        if delay_s < 0:
            raise ValueError(f"a delay of {delay_s} s: it cannot be negative")
        self.listen, self.target, self.delay_s = listen, target, delay_s
        self.chunk_bytes, self.max_held_chunks = chunk_bytes, max_held_chunks
        self.connections = 0
        self.refused = 0
        self.most_held = 0
        self._server: asyncio.Server | None = None
        self._relays: set[asyncio.Task] = set()

    async def start(self) -> tuple[str, int]:
        """Listens; returns the address it listens on (its port, when `listen` asked for port 0)."""
        self._server = await asyncio.start_server(self._relay, *self.listen)
        return self._server.sockets[0].getsockname()[:2]

    async def serve_forever(self) -> None:
        if self._server is None:
            await self.start()
        await self._server.serve_forever()

    async def close(self) -> None:
        """Stops listening and drops the connections it relays (what they still held is not delivered)."""
        if self._server is not None:
            self._server.close()
        for task in list(self._relays):
            task.cancel()
        await asyncio.gather(*self._relays, return_exceptions=True)

    async def _relay(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        task = asyncio.current_task()
        self._relays.add(task)
        try:
            await self._relay_to_target(client_reader, client_writer)
        finally:
            self._relays.discard(task)

    async def _relay_to_target(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        try:
            target_reader, target_writer = await asyncio.open_connection(*self.target)
        except OSError as exc:
            self.refused += 1
            log.warning("the target %s:%d refused a connection (%s): closing the client's", *self.target, exc)
            client_writer.close()
            return
        try:
            await asyncio.gather(
                self._direction(client_reader, target_writer), self._direction(target_reader, client_writer)
            )
        finally:
            for writer in (client_writer, target_writer):
                writer.close()

    async def _direction(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        held: asyncio.Queue[tuple[float, bytes | None]] = asyncio.Queue(maxsize=self.max_held_chunks)

        async def read() -> None:
            while True:
                try:
                    data = await reader.read(self.chunk_bytes)
                except OSError:
                    data = _RESET
                # Stamped when it arrived: its due time does not move when the writer is behind.
                await held.put((loop.time() + self.delay_s, data))
                self.most_held = max(self.most_held, held.qsize())
                if not data:
                    return

        async def write() -> None:
            while True:
                due, data = await held.get()
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                try:
                    if data is _RESET:
                        writer.transport.abort()
                        return
                    if data == _EOF:
                        if writer.can_write_eof():
                            writer.write_eof()
                        return
                    writer.write(data)
                    await writer.drain()
                except OSError:  # the other side went away: what is still held has nowhere to go
                    writer.transport.abort()
                    return

        reading = asyncio.ensure_future(read())
        try:
            await write()
        finally:
            if not reading.done():  # the writer stopped first: stop reading what cannot be delivered
                reading.cancel()
            try:
                await reading
            except asyncio.CancelledError:
                pass


class ProxyThread:
    """A DelayProxy on an event loop of its own thread (for tests and in-process benches): `address` is
    where it listens once started; stop() closes it."""

    def __init__(self, proxy: DelayProxy) -> None:
        self.proxy = proxy
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="delay-proxy", daemon=True)
        self._thread.start()
        self._ready.wait()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.address = self.loop.run_until_complete(self.proxy.start())
        self._ready.set()
        self.loop.run_forever()

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.proxy.close(), self.loop).result(timeout=10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=10)
        self.loop.close()


@dataclass
class ProxyArgs:
    listen: str
    """host:port this relay listens on."""
    target: str
    """host:port it relays each connection to."""
    delay_ms: float = 0.0
    """One-way delay added to each direction, in milliseconds."""


def main(args: ProxyArgs) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    proxy = DelayProxy(split_address(args.listen), split_address(args.target), args.delay_ms / 1e3)

    async def serve() -> None:
        host, port = await proxy.start()
        stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            asyncio.get_running_loop().add_signal_handler(sig, stop.set)
        log.info("relaying %s:%d to %s, %.1f ms each way", host, port, args.target, args.delay_ms)
        await stop.wait()
        await proxy.close()
        log.info("stopped: %d connections, %d refused by the target", proxy.connections, proxy.refused)

    asyncio.run(serve())


if __name__ == "__main__":
    main(tyro.cli(ProxyArgs))
