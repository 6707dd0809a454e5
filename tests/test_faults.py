"""The fault-injecting UDP proxy: measured drop / duplicate / reorder / delay / cut on real sockets."""

from __future__ import annotations

import socket

import pytest

from sitl.faults import FaultConfig, FaultyUdpProxy


def _sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.5)
    return s


def _recv_all(s) -> list[bytes]:
    s.setblocking(False)
    out = []
    while True:
        try:
            out.append(s.recvfrom(65535)[0])
        except BlockingIOError:
            return out


def _pump(proxy, t_s):
    import time

    time.sleep(0.002)  # let the kernel deliver
    proxy.step(t_s)


def test_faults_follow_their_rates_and_both_directions_pass(tmp_path):
    peer, client = _sock(), _sock()
    proxy = FaultyUdpProxy(peer.getsockname(), FaultConfig(drop=0.1, duplicate=0.05, reorder=0.1,
                                                           delay_s=0.02, jitter_s=0.05), seed=3)
    try:
        n = 2000
        got = []
        for i in range(n):
            client.sendto(i.to_bytes(4, "big"), ("127.0.0.1", proxy.port))
            if i % 50 == 49:
                _pump(proxy, i * 0.01)
                got += [int.from_bytes(b, "big") for b in _recv_all(peer)]
        for k in range(30):
            _pump(proxy, n * 0.01 + k * 0.05)
            got += [int.from_bytes(b, "big") for b in _recv_all(peer)]
        c = proxy.counters["to_peer"]
        assert c.dropped + c.forwarded - c.duplicated == n
        assert len(got) == c.forwarded
        assert c.dropped / n == pytest.approx(0.1, abs=0.025)
        assert c.duplicated / n == pytest.approx(0.05 * 0.9, abs=0.02)
        assert len(got) - len(set(got)) == c.duplicated
        inversions = sum(1 for a, b in zip(got, got[1:], strict=False) if b < a)
        assert inversions > 20  # jitter and held-back datagrams reorder the stream
        # the answer comes back through the proxy to the client
        peer.sendto(b"answer", ("127.0.0.1", proxy.upstream.getsockname()[1]))
        for k in range(10):
            _pump(proxy, 100.0 + k)
        assert b"answer" in _recv_all(client) or proxy.counters["to_client"].dropped == 1
    finally:
        proxy.close()
        peer.close()
        client.close()


def test_a_cut_drops_everything_in_its_window_and_delay_holds_back():
    peer, client = _sock(), _sock()
    proxy = FaultyUdpProxy(peer.getsockname(), FaultConfig(delay_s=0.5, cuts_s=((5.0, 10.0),)))
    try:
        client.sendto(b"1.0", ("127.0.0.1", proxy.port))
        _pump(proxy, 1.0)
        _pump(proxy, 1.4)
        assert _recv_all(peer) == []  # not due yet: 0.5 s delay
        _pump(proxy, 1.5)
        assert _recv_all(peer) == [b"1.0"]
        for t in (6.0, 9.9, 12.0):
            client.sendto(f"{t}".encode(), ("127.0.0.1", proxy.port))
            _pump(proxy, t)
        _pump(proxy, 20.0)
        assert _recv_all(peer) == [b"12.0"]
        assert proxy.counters["to_peer"].cut == 2
    finally:
        proxy.close()
        peer.close()
        client.close()


def test_bad_fault_config_is_refused():
    with pytest.raises(ValueError, match="drop"):
        FaultConfig(drop=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        FaultConfig(delay_s=-1)
    with pytest.raises(ValueError, match="cut window"):
        FaultConfig(cuts_s=((3.0, 2.0),))
