"""Endpoints and Router on 127.0.0.1: URLs, robust parsing, no echo, forwarding, failures, late peers,
TCP server clients, serial over a pseudo-terminal, MAVLink 2 signing."""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import hashlib  # noqa: E402
import logging  # noqa: E402
import socket  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav.endpoints import (MavStreamParser, Router, Signing, TcpClientEndpoint, TcpServerEndpoint,  # noqa: E402
                                UdpInEndpoint, UdpOutEndpoint, load_signing_key, open_endpoint, sign_packet)

TIMEOUT = 5.0


def pkt(i: int, src=(1, 1), kind="att") -> bytes:
    mav = M.MAVLink(None, *src)
    mav.seq = i & 0xFF
    if kind == "att":
        return M.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
    return M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav)


def udp_peer() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(TIMEOUT)
    return s


def drain(s: socket.socket) -> int:
    """Discard whatever is queued on a UDP socket."""
    n = 0
    s.setblocking(False)
    try:
        while True:
            s.recv(65536)
            n += 1
    except BlockingIOError:
        return n
    finally:
        s.settimeout(TIMEOUT)


def pump_until(router: Router, cond, timeout=TIMEOUT) -> list:
    got = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got += router.poll(0.02)
        if cond(got):
            return got
    raise AssertionError(f"condition not met; got {[m.get_type() for m, _ in got]}")


def parse_all(data: bytes, parser: MavStreamParser | None = None) -> list:
    return (parser or MavStreamParser()).feed(data)


# --------------------------------------------------------------------------------------------- URLs, parser

def test_urls():
    for bad in ("udpout:127.0.0.1", "bogus:1:2", "udpin:127.0.0.1:x", "nourl", "udpout:127.0.0.1:99999",
                "udpout:127.0.0.1:5?color=red"):
        with pytest.raises(ValueError, match="expected|unknown"):
            open_endpoint(bad)
    eps = [open_endpoint("udpin:127.0.0.1:0"), open_endpoint("udp:127.0.0.1:0"),
           open_endpoint("udpout:127.0.0.1:9"), open_endpoint("tcpin:127.0.0.1:0")]
    try:
        assert [type(e) for e in eps] == [UdpInEndpoint, UdpInEndpoint, UdpOutEndpoint, TcpServerEndpoint]
    finally:
        for e in eps:
            e.close()


def test_parser_resyncs_after_damage_and_counts():
    good = [pkt(i) for i in range(50)]
    stream = bytearray()
    for i, p in enumerate(good):
        if i == 10:
            stream += b"\x00garbage\xff" * 3
        if i == 20:
            bad = bytearray(p)
            bad[1] = 200                  # corrupted length: pymavlink's parser would swallow what follows
            stream += bad
            continue
        if i == 30:
            bad = bytearray(p)
            bad[-1] ^= 0xFF               # CRC
            stream += bad
            continue
        stream += p
    parser = MavStreamParser()
    # fed in awkward chunk sizes
    out = []
    for k in range(0, len(stream), 7):
        out += parser.feed(bytes(stream[k:k + 7]))
    got = [bytes(m.get_msgbuf()) for m in out]
    assert got == [p for i, p in enumerate(good) if i not in (20, 30)]
    assert parser.counters.bad_crc >= 2 and parser.counters.bad_bytes >= 30
    assert parser.counters.packets == 48


# --------------------------------------------------------------------------------------------- router

def test_router_forwards_to_others_and_never_echoes():
    eps = [open_endpoint("udpin:127.0.0.1:0") for _ in range(3)]
    peers = [udp_peer() for _ in range(3)]
    with Router(eps) as router:
        for p, e in zip(peers, eps):          # every peer introduces itself
            p.sendto(pkt(0, src=(255, 190), kind="hb"), ("127.0.0.1", e.local_port))
        pump_until(router, lambda g: len(g) >= 3)
        for p in peers:                       # drop the introductions forwarded to peers already known
            drain(p)
        peers[0].sendto(pkt(7, src=(255, 190)), ("127.0.0.1", eps[0].local_port))
        got = pump_until(router, lambda g: any(m.get_type() == "ATTITUDE" for m, _ in g))
        msg, src = [x for x in got if x[0].get_type() == "ATTITUDE"][0]
        assert src is eps[0] and msg.time_boot_ms == 7
        marker = pkt(99)
        router.send(marker)                   # the component's own output goes everywhere
        assert parse_all(peers[0].recv(4096))[0].time_boot_ms == 99       # A: marker first, no echo
        for p in peers[1:]:
            assert parse_all(p.recv(4096))[0].time_boot_ms == 7           # B, C: the forwarded packet
            assert parse_all(p.recv(4096))[0].time_boot_ms == 99
        # a reply excluded from its origin
        router.send(pkt(5), exclude=eps[1])
        router.send(marker)
        assert parse_all(peers[1].recv(4096))[0].time_boot_ms == 99
    for p in peers:
        p.close()


def test_failed_endpoint_does_not_stop_others_and_late_tcp_gcs_is_picked_up(caplog):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                                 # nobody listens there (yet)
    peer = udp_peer()
    tcp = open_endpoint(f"tcp:127.0.0.1:{port}", retry_s=0.05)
    udp = open_endpoint(f"udpout:127.0.0.1:{peer.getsockname()[1]}")
    assert isinstance(tcp, TcpClientEndpoint) and not tcp.is_open
    with Router([tcp, udp]) as router:
        deadline = time.monotonic() + TIMEOUT
        while tcp.stats.errors < 1 and time.monotonic() < deadline:
            router.poll(0.01)
        assert tcp.stats.errors >= 1 and not tcp.is_open          # refused: recorded, will retry
        deadline = time.monotonic() + TIMEOUT
        while tcp.stats.errors < 4 and time.monotonic() < deadline:
            router.poll(0.02)
        warnings = [r for r in caplog.records if r.levelno >= logging.WARNING and tcp.name in r.getMessage()]
        assert tcp.stats.errors >= 4 and len(warnings) == 1        # retried, warned once
        for i in range(5):
            router.send(pkt(i))
            router.poll(0)
        assert [parse_all(peer.recv(4096))[0].time_boot_ms for _ in range(5)] == [0, 1, 2, 3, 4]
        # the GCS appears later
        srv = socket.socket()
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        srv.settimeout(TIMEOUT)
        deadline = time.monotonic() + TIMEOUT
        while not tcp.is_open and time.monotonic() < deadline:
            router.poll(0.02)
        assert tcp.is_open
        conn, _ = srv.accept()
        conn.settimeout(TIMEOUT)
        router.send(pkt(42))
        assert parse_all(conn.recv(4096))[0].time_boot_ms == 42
        # the GCS goes away: the endpoint errors, the UDP side carries on
        conn.close()
        srv.close()
        deadline = time.monotonic() + TIMEOUT
        while tcp.stats.errors < 2 and time.monotonic() < deadline:
            router.send(pkt(1))
            router.poll(0.02)
        assert tcp.stats.errors >= 2
        drain(peer)                           # what the UDP peer got meanwhile
        router.send(pkt(43))
        assert parse_all(peer.recv(4096))[0].time_boot_ms == 43
    peer.close()


def test_router_poll_ends_on_a_wake_descriptor_without_reading_it():
    """The live loop waits on the endpoints and the board in one select: a readable extra descriptor ends
    the wait (bounded here by a generous timeout), is left unread, and endpoints keep working."""
    r_fd, w_fd = os.pipe()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(5.0)
    try:
        with Router([open_endpoint(f"udpout:127.0.0.1:{gcs.getsockname()[1]}")]) as router:
            assert router.poll(0.0, (r_fd,)) == []
            os.write(w_fd, b"x")
            t0 = time.monotonic()
            assert router.poll(30.0, (r_fd,)) == []
            assert time.monotonic() - t0 < 20.0, "the readable wake descriptor did not end the wait"
            assert os.read(r_fd, 10) == b"x"                  # not consumed by the router
            ep = router.endpoints[0]
            hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(M.MAVLink(None, 255, 190))
            router.send(b"\x00")                             # learn our port: the GCS answers to it
            _, addr = gcs.recvfrom(100)
            gcs.sendto(bytes(hb), addr)
            msgs = []
            end = time.monotonic() + 10
            while not msgs and time.monotonic() < end:
                msgs = router.poll(0.5, (r_fd,))
            assert [m.get_type() for m, _ in msgs] == ["HEARTBEAT"] and msgs[0][1] is ep
    finally:
        os.close(r_fd)
        os.close(w_fd)
        gcs.close()


def test_udpin_gcs_appearing_later():
    ep = open_endpoint("udpin:127.0.0.1:0")
    with Router([ep]) as router:
        router.send(pkt(1))
        assert ep.stats.tx_dropped == 1 and ep.stats.tx_packets == 0
        gcs = udp_peer()
        gcs.sendto(pkt(0, src=(255, 190), kind="hb"), ("127.0.0.1", ep.local_port))
        pump_until(router, lambda g: len(g) == 1)
        router.send(pkt(2))
        assert parse_all(gcs.recv(4096))[0].time_boot_ms == 2
        gcs.close()


def test_tcp_server_clients_are_separate_endpoints():
    srv = open_endpoint("tcpin:127.0.0.1:0")
    with Router([srv]) as router:
        a = socket.create_connection(("127.0.0.1", srv.local_port), timeout=TIMEOUT)
        b = socket.create_connection(("127.0.0.1", srv.local_port), timeout=TIMEOUT)
        deadline = time.monotonic() + TIMEOUT
        while len(router.endpoints) < 3 and time.monotonic() < deadline:
            router.poll(0.02)
        assert len(router.endpoints) == 3
        a.sendall(pkt(11, src=(255, 190)))
        got = pump_until(router, lambda g: len(g) == 1)
        assert got[0][0].time_boot_ms == 11
        router.send(pkt(12))
        b_msgs: list = []
        parser = MavStreamParser()
        deadline = time.monotonic() + TIMEOUT
        while len(b_msgs) < 2 and time.monotonic() < deadline:
            b_msgs += parser.feed(b.recv(4096))
        assert [m.time_boot_ms for m in b_msgs] == [11, 12]      # b: the forwarded 11, then 12
        assert [m.time_boot_ms for m in parse_all(a.recv(4096))] == [12]   # a: no echo of its 11
        # one client leaves: it is dropped, the other stays
        a.close()
        deadline = time.monotonic() + TIMEOUT
        while len(router.endpoints) > 2 and time.monotonic() < deadline:
            router.poll(0.02)
            router.send(pkt(13))
        assert len(router.endpoints) == 2
        b.close()


def test_serial_endpoint_over_a_pty():
    master, slave = os.openpty()
    name = os.ttyname(slave)
    try:
        ep = open_endpoint(f"serial:{name}:921600")
        with Router([ep]) as router:
            os.write(master, pkt(3, src=(1, 1)) + b"\x55\x55" + pkt(4, src=(1, 1)))
            got = pump_until(router, lambda g: len(g) == 2)
            assert [m.time_boot_ms for m, _ in got] == [3, 4]
            router.send(pkt(5))
            data = b""
            deadline = time.monotonic() + TIMEOUT
            while len(data) < len(pkt(5)) and time.monotonic() < deadline:
                data += os.read(master, 4096)
            assert parse_all(data)[0].time_boot_ms == 5
            # the device goes away (USB unplugged): the endpoint errors and retries, a UDP peer carries on
            peer = udp_peer()
            router.add(open_endpoint(f"udpout:127.0.0.1:{peer.getsockname()[1]}"))
            os.close(master)
            master = -1
            deadline = time.monotonic() + TIMEOUT
            while ep.stats.errors == 0 and time.monotonic() < deadline:
                router.send(pkt(6))
                router.poll(0.02)
            assert ep.stats.errors >= 1
            drain(peer)
            router.send(pkt(7))
            assert parse_all(peer.recv(4096))[0].time_boot_ms == 7
            peer.close()
    finally:
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_bad_packet_totals_are_logged_periodically(caplog):
    ep = open_endpoint("udpin:127.0.0.1:0")
    peer = udp_peer()
    with Router([ep], report_interval_s=0.0) as router, caplog.at_level(logging.WARNING, "vimu_mav.endpoints"):
        bad = bytearray(pkt(1))
        bad[-1] ^= 1
        for _ in range(3):
            peer.sendto(bytes(bad), ("127.0.0.1", ep.local_port))
        peer.sendto(pkt(2), ("127.0.0.1", ep.local_port))
        pump_until(router, lambda g: len(g) == 1)
        router.poll(0.05)
    assert any("3 bad packets" in r.getMessage() for r in caplog.records)
    assert sum("bad packets" in r.getMessage() for r in caplog.records) == 1     # totals, not per packet
    peer.close()


# --------------------------------------------------------------------------------------------- signing

def test_signing_key_files(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse\n")
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    assert load_signing_key(tmp_path / "pass") == hashlib.sha256(b"correct horse").digest()


def test_signed_endpoint_signs_out_and_verifies_in(tmp_path):
    key = hashlib.sha256(b"secret").digest()
    (tmp_path / "key").write_text("secret")
    ep = open_endpoint(f"udpin:127.0.0.1:0?sign={tmp_path / 'key'}")
    assert ep.signing is not None and ep.signing.key == key
    peer = udp_peer()
    signer = M.MAVLink(None, 255, 190)
    signer.signing.secret_key = key
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    with Router([ep]) as router:
        peer.sendto(pkt(1, src=(255, 190)), ("127.0.0.1", ep.local_port))          # unsigned: rejected
        hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(signer)
        peer.sendto(hb, ("127.0.0.1", ep.local_port))                                # signed: accepted
        got = pump_until(router, lambda g: len(g) == 1)
        assert got[0][0].get_type() == "HEARTBEAT" and ep.parser.counters.bad_crc == 1
        router.send(pkt(8))
        data = peer.recv(4096)
        assert data[2] & M.MAVLINK_IFLAG_SIGNED and len(data) == len(pkt(8)) + 13
        verifier = M.MAVLink(None)
        verifier.signing.secret_key = key
        assert verifier.decode(bytearray(data)).time_boot_ms == 8
        wrong = M.MAVLink(None)
        wrong.signing.secret_key = hashlib.sha256(b"other").digest()
        with pytest.raises(M.MAVError):
            wrong.decode(bytearray(data))
    peer.close()


def test_sign_packet_matches_pymavlink_signing():
    key = bytes(range(1, 33))
    mav = M.MAVLink(None, 1, 1)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    mav.signing.timestamp = 123456789
    mav.seq = 5
    theirs = M.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
    ours = sign_packet(pkt(5)[:], key, 3, 123456789)
    plain = M.MAVLink(None, 1, 1)
    assert ours == theirs
    assert sign_packet(M.MAVLink_attitude_message(5, 0, 0, 0, 0, 0, 0).pack(plain, force_mavlink1=True),
                       key, 0, 1) is None
    assert Signing(key).sign(pkt(1)) != Signing(key).sign(pkt(2))


def test_slow_tcp_reader_loses_whole_packets_never_partial_ones():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(TIMEOUT)
    tcp = open_endpoint(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    with Router([tcp]) as router:
        conn, _ = srv.accept()
        deadline = time.monotonic() + TIMEOUT
        while not tcp.is_open and time.monotonic() < deadline:
            router.poll(0.01)
        text = M.MAVLink_statustext_message(6, b"x" * 50).pack(M.MAVLink(None, 1, 1))
        sent = 0
        while tcp.stats.tx_dropped == 0 and sent < 500_000:     # the peer does not read: queues fill
            router.send(text)
            sent += 1
        assert tcp.stats.tx_dropped > 0
        accepted = tcp.stats.tx_packets
        conn.settimeout(0.5)
        parser = MavStreamParser()
        got = 0
        deadline = time.monotonic() + TIMEOUT
        while got < accepted and time.monotonic() < deadline:
            router.poll(0.0)                                     # the router drains its queue
            try:
                got += len(parser.feed(conn.recv(65536)))
            except socket.timeout:
                pass
        assert got == accepted and parser.counters.bad_crc == 0 and parser.counters.bad_bytes == 0
        conn.close()
    srv.close()


from hypothesis import example, given, settings, strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2000), st.binary(min_size=1, max_size=40)), max_size=6),
       st.integers(1, 97))
@example(damage=[(0, b"\xfe\x15\x00\x00\x00\x08")], chunk=1)   # a fake v1 header of an unknown id
def test_parser_property_damage_costs_only_the_packets_it_touches(damage, chunk):
    good = [pkt(i) for i in range(40)]
    stream = bytearray(b"".join(good))
    bounds = []
    pos = 0
    for p in good:
        bounds.append((pos, pos + len(p)))
        pos += len(p)
    hit = set()
    for at, junk in sorted(damage, reverse=True):       # overwrite bytes (same length: offsets stay valid)
        at = min(at, len(stream) - 1)
        end = min(len(stream), at + len(junk))
        stream[at:end] = junk[:end - at]
        hit |= {k for k, (a, b) in enumerate(bounds) if a < end and at < b}
    parser = MavStreamParser()
    out = []
    for k in range(0, len(stream), chunk):
        out += parser.feed(bytes(stream[k:k + chunk]))
    got = [bytes(m.get_msgbuf()) for m in out]
    intact = [p for k, p in enumerate(good) if k not in hit]
    assert all(p in got for p in intact)
    # damaged regions may not swallow an intact packet: order preserved among the intact ones
    assert [p for p in got if p in intact] == intact


def test_unknown_message_ids_are_forwarded_not_returned():
    # a well-formed MAVLink 2 packet of an id outside the dialect (no CRC-extra known: CRC not checkable)
    body = bytes([0xFD, 3, 0, 0, 9, 1, 1, 0x60, 0xEA, 0x00]) + b"abc"
    unknown = body + b"\x12\x34"
    ep_in = open_endpoint("udpin:127.0.0.1:0")
    ep_out_peer = udp_peer()
    ep_out = open_endpoint(f"udpout:127.0.0.1:{ep_out_peer.getsockname()[1]}")
    src = udp_peer()
    with Router([ep_in, ep_out]) as router:
        src.sendto(unknown + pkt(3), ("127.0.0.1", ep_in.local_port))
        got = pump_until(router, lambda g: len(g) == 1)
        assert got[0][0].time_boot_ms == 3 and ep_in.parser.counters.unknown == 1
        assert ep_out_peer.recv(4096) == unknown          # relayed unchanged
        assert parse_all(ep_out_peer.recv(4096))[0].time_boot_ms == 3
    src.close()
    ep_out_peer.close()
