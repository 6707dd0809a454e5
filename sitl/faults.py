"""Fault injection on a UDP link: a proxy between a process and its peer that drops, delays,
jitters, duplicates and reorders datagrams, and cuts the link for given windows.

The process is pointed at the proxy (``udpout:127.0.0.1:<proxy.port>``) instead of its peer; the
proxy forwards to the peer's address from its own socket, so the peer's answers come back
through it too (both directions get the faults). It is pumped by :meth:`FaultyUdpProxy.step` with
the current time (a simulated clock in closed-loop runs: deterministic for a seed), or from a
thread with :meth:`start` on the wall clock.
"""

from __future__ import annotations

import heapq
import itertools
import math
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FaultConfig:
    """Per-datagram probabilities and delays (seconds); ``cuts_s``: (t0, t1) windows in which
    everything is dropped (a cable pulled, a radio out of range)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    """Probability that a datagram is held back by an extra ``reorder_delay_s`` (overtaken)."""
    delay_s: float = 0.0
    jitter_s: float = 0.0
    """Uniform extra delay in [0, jitter_s]."""
    reorder_delay_s: float = 0.05
    cuts_s: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    corrupt: float = 0.0
    """Probability that a datagram gets 1-8 random bit flips (a noisy radio without CRC)."""
    garbage: float = 0.0
    """Probability that a random datagram of 1-300 bytes is inserted before a datagram."""

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder", "corrupt", "garbage"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        for t0, t1 in self.cuts_s:
            if not t1 > t0:
                raise ValueError(f"a cut window must have t1 > t0, got ({t0}, {t1})")

    def cut(self, t_s: float) -> bool:
        return any(t0 <= t_s < t1 for t0, t1 in self.cuts_s)


@dataclass
class FaultCounters:
    forwarded: int = 0
    dropped: int = 0
    cut: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    garbage: int = 0


class FaultyUdpProxy:
    """``port``: where the process sends; ``peer``: (host, port) of the real peer."""

    def __init__(self, peer: tuple[str, int], config: FaultConfig = FaultConfig(), seed: int = 0,
                 bind: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.peer = peer
        self.config = config
        self.rng = np.random.default_rng([seed, 4242])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # towards the peer
        self.upstream.bind(("127.0.0.1", 0))
        self.upstream.setblocking(False)
        self.client: tuple[str, int] | None = None  # the process's address, learned from its first datagram
        self.queue: list[tuple[float, int, bytes, str]] = []
        self._seq = itertools.count()
        self.counters = {"to_peer": FaultCounters(), "to_client": FaultCounters()}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _admit(self, now_s: float, data: bytes, direction: str) -> None:
        c, cfg = self.counters[direction], self.config
        if cfg.cut(now_s):
            c.cut += 1
            return
        if self.rng.random() < cfg.drop:
            c.dropped += 1
            return
        if cfg.garbage and self.rng.random() < cfg.garbage:
            junk = self.rng.integers(0, 256, size=int(self.rng.integers(1, 301)), dtype=np.uint8).tobytes()
            heapq.heappush(self.queue, (now_s + cfg.delay_s, next(self._seq), junk, direction))
            c.garbage += 1
        if cfg.corrupt and data and self.rng.random() < cfg.corrupt:
            buf = bytearray(data)
            for i in self.rng.integers(0, len(buf), size=int(self.rng.integers(1, 9))):
                buf[i] ^= 1 << int(self.rng.integers(0, 8))
            data = bytes(buf)
            c.corrupted += 1
        copies = 2 if self.rng.random() < cfg.duplicate else 1
        c.duplicated += copies - 1
        for _ in range(copies):
            delay = cfg.delay_s + (self.rng.random() * cfg.jitter_s if cfg.jitter_s else 0.0)
            if self.rng.random() < cfg.reorder:
                delay += cfg.reorder_delay_s
                c.reordered += 1
            heapq.heappush(self.queue, (now_s + delay, next(self._seq), data, direction))

    def _drain(self, sock: socket.socket, now_s: float, direction: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if direction == "to_peer":
                self.client = addr
            self._admit(now_s, data, direction)

    def step(self, now_s: float) -> None:
        """Take in what arrived, release what is due at ``now_s``."""
        self._drain(self.sock, now_s, "to_peer")
        self._drain(self.upstream, now_s, "to_client")
        while self.queue and self.queue[0][0] <= now_s + 1e-9:
            _, _, data, direction = heapq.heappop(self.queue)
            try:
                if direction == "to_peer":
                    self.upstream.sendto(data, self.peer)
                elif self.client is not None:
                    self.sock.sendto(data, self.client)
                else:
                    continue
            except OSError:
                self.counters[direction].dropped += 1
                continue
            self.counters[direction].forwarded += 1

    def start(self, clock=time.monotonic, period_s: float = 0.001) -> None:
        """Pump from a thread on ``clock`` (wall-clock runs)."""
        t0 = clock()

        def loop() -> None:
            while not self._stop.wait(period_s):
                self.step(clock() - t0)

        self._thread = threading.Thread(target=loop, name="faulty-udp", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.sock.close()
        self.upstream.close()
