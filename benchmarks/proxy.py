"""A small userspace TCP relay on loopback that makes a link bad, for the fault benchmarks (the kernels here have no
netem): every chunk is delayed by a random latency, a fraction of them stall further as a lost TCP segment does
(the kernel resends it after its minimum retransmission timeout, 200 ms on Linux, and holds everything behind it),
and the whole link can be paused (a flap: a cable pulled for less than the lease) on a schedule. Order is kept, as
TCP keeps it; nothing is corrupted, since a real TCP link never delivers corrupt bytes either.

Runs its own thread with an asyncio loop: `with BadLink(upstream_port, ...) as link: connect to link.port`.
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from dataclasses import dataclass, field

from cooplift.ports import free_port

RTO_S = 0.2  # Linux's minimum TCP retransmission timeout: what one lost segment costs


@dataclass
class BadLink:
    upstream_port: int
    delay_s: float = 0.05  # mean one-way delay of every chunk
    jitter_s: float = 0.02  # +- uniform
    loss: float = 0.05  # fraction of chunks that stall RTO_S more (a lost segment resent)
    flap_every_s: float | None = None  # pause the link for flap_s every this many seconds
    flap_s: float = 0.5
    seed: int = 0
    port: int = 0  # where to connect, once started
    stalls: int = 0  # chunks that stalled as a lost segment would
    _rng: random.Random = field(default_factory=random.Random)

    def __enter__(self) -> BadLink:
        self._rng.seed(self.seed)
        self.port = free_port()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        self._ready.wait(5.0)
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)

    def _serve(self) -> None:
        self._loop = asyncio.new_event_loop()
        server = self._loop.run_until_complete(asyncio.start_server(self._client, "127.0.0.1", self.port))
        self._t0 = time.monotonic()
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            server.close()
            self._loop.close()

    def _paused_until(self, now: float) -> float:
        """When the current flap ends (now if there is none)."""
        if not self.flap_every_s:
            return now
        phase = (now - self._t0) % self.flap_every_s
        start = self.flap_every_s - self.flap_s
        return now + (self.flap_every_s - phase) if phase >= start else now

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return
        await asyncio.gather(self._pipe(reader, up_w), self._pipe(up_r, writer), return_exceptions=True)

    async def _pipe(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue = asyncio.Queue()

        async def deliver() -> None:
            last = 0.0
            while True:
                due, data = await queue.get()
                if data is None:
                    dst.close()
                    return
                due = max(due, last)  # in order, as TCP delivers
                due = max(due, self._paused_until(due))
                await asyncio.sleep(max(due - time.monotonic(), 0.0))
                dst.write(data)
                await dst.drain()
                last = due

        task = asyncio.ensure_future(deliver())
        try:
            while data := await src.read(65536):
                delay = self.delay_s + self._rng.uniform(-self.jitter_s, self.jitter_s)
                if self._rng.random() < self.loss:
                    delay += RTO_S
                    self.stalls += 1
                queue.put_nowait((time.monotonic() + max(delay, 0.0), data))
        finally:
            queue.put_nowait((0.0, None))
            await task
