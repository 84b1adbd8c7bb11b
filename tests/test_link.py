"""Claims about mavlink_msgs.link over real loopback sockets (127.0.0.1, ephemeral ports).

Every socket is closed by a context manager or fixture; waits use Link.wait with timeouts <= 2 s.
"""
from __future__ import annotations

import time

import pytest

from mavlink_msgs import messages as M
from mavlink_msgs.dialect import mavlink
from mavlink_msgs.link import Link, parse_connection, wait_any

TIMEOUT = 2.0


def recv_n(link: Link, n: int, timeout: float = TIMEOUT) -> list:
    """Receive until n messages arrived or timeout."""
    out: list = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        if link.wait(left):
            out += link.recv()
    return out


def settle(link: Link, timeout: float = TIMEOUT) -> None:
    """Wait until something is readable (loopback UDP is queued by the time sendto returns)."""
    assert link.wait(timeout), "nothing arrived"


def hb(custom_mode: int = 0):
    return M.heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, custom_mode=custom_mode)


def cmd(p=0.1, thrust=0.5):
    return M.AttitudeTarget.rates_thrust(p, -0.2, 0.3, thrust, time_boot_ms=99).to_msg()


@pytest.fixture
def server():
    with Link("udpin:127.0.0.1:0", system_id=1, component_id=1) as s:
        yield s


@pytest.fixture
def client(server):
    with Link(f"udpout:127.0.0.1:{server.local_address[1]}", system_id=255, component_id=190) as c:
        yield c


# -- parse_connection -------------------------------------------------------------------

def test_parse_connection_accepts_all_kinds_and_maps_udp_to_udpin():
    assert parse_connection("udpin:127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    assert parse_connection("udp:0.0.0.0:14550") == ("udpin", "0.0.0.0", 14550)
    assert parse_connection("udpout:10.0.0.2:14557") == ("udpout", "10.0.0.2", 14557)
    assert parse_connection("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)
    assert parse_connection("tcpin:0.0.0.0:5760") == ("tcpin", "0.0.0.0", 5760)
    assert parse_connection("udpin:127.0.0.1:0") == ("udpin", "127.0.0.1", 0)


@pytest.mark.parametrize("conn,match", [
    ("serial:/dev/ttyUSB0:57600", "expected udpin:HOST:PORT"),     # unknown scheme
    ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),               # missing port
    ("udpin", "expected udpin:HOST:PORT"),                         # missing host and port
    ("", "expected udpin:HOST:PORT"),
    ("127.0.0.1:14540", "expected udpin:HOST:PORT"),               # missing scheme
    ("udpin:127.0.0.1:14540:1", "expected udpin:HOST:PORT"),       # too many parts
    ("udpin:127.0.0.1:abc", "port 'abc' is not a number"),         # bad port
    ("udpin:127.0.0.1:", "port '' is not a number"),
    ("udpin:127.0.0.1:65536", "port 65536 out of range"),
    ("udpin:127.0.0.1:-1", "port -1 out of range"),
])
def test_parse_connection_errors_name_the_string_and_the_problem(conn, match):
    with pytest.raises(ValueError, match=match) as e:
        parse_connection(conn)
    assert repr(conn) in str(e.value)


def test_link_constructor_rejects_bad_connection_string():
    with pytest.raises(ValueError, match="expected"):
        Link("udpon:127.0.0.1:14540")


# -- UDP exchange ---------------------------------------------------------------------------

def test_udpin_on_port_0_binds_an_ephemeral_port(server):
    host, port = server.local_address
    assert host == "127.0.0.1" and port > 0


def test_udpout_to_udpin_and_udpin_replies_to_its_peer(server, client):
    assert server.recv() == [] and client.recv() == []        # nothing pending: never blocks
    sent = client.send(cmd())
    [r] = recv_n(server, 1)
    assert r.msg.get_type() == "SET_ATTITUDE_TARGET"
    assert r.msg.get_srcSystem() == 255 and r.msg.get_srcComponent() == 190
    assert r.raw == sent and r.addr == client.local_address
    assert server.peers == [client.local_address]
    t = M.AttitudeTarget.from_msg(r.msg)
    assert t.is_rates_thrust and abs(t.rates[0] - 0.1) < 1e-7
    reply = server.send(hb(7))
    [back] = recv_n(client, 1)
    assert back.msg.get_type() == "HEARTBEAT" and back.msg.custom_mode == 7
    assert back.raw == reply and back.msg.get_srcSystem() == 1
    assert back.addr == server.local_address


def test_udpin_sends_nothing_before_any_peer_has_spoken(server):
    server.send(hb())                                         # no peers: a silent no-op
    assert server.stats.send_errors == 0 and server.peers == []


def test_sequence_numbers_increase_per_sent_frame_and_wrap_at_256(server, client):
    # Receivers estimate packet loss from seq gaps: a stuck seq looks like 255 lost per frame.
    for _ in range(300):
        client.send(hb())
    got = recv_n(server, 300)
    assert [r.msg.get_seq() for r in got] == [i % 256 for i in range(300)]
    assert [client.encode(hb())[4], client.encode(hb())[4]] == [300 % 256, 301 % 256]


def test_recv_drains_500_pending_datagrams_in_one_call(server, client):
    sent = [client.send(cmd(p=i * 1e-3)) for i in range(500)]
    settle(server)
    got = server.recv()
    assert len(got) == 500
    assert [r.raw for r in got] == sent
    assert server.stats.datagrams == 500 and server.stats.messages == 500
    assert server.recv() == []


def test_recv_respects_max_datagrams_and_keeps_the_rest(server, client):
    for _ in range(10):
        client.send(hb())
    settle(server)
    assert len(server.recv(max_datagrams=4)) == 4
    assert len(server.recv()) == 6


def test_garbage_datagram_is_counted_as_bad_data_and_yields_no_message(server, client):
    client.send_bytes(bytes(range(0x10, 0x60)))               # no 0xFD/0xFE start marker inside
    settle(server)
    assert server.recv() == []
    assert server.stats.bad_data >= 1 and server.stats.truncated == 0 and server.stats.messages == 0
    assert any("bad data" in r for r in server.stats.rejections)
    sent = client.send(hb())
    [r] = recv_n(server, 1)
    assert r.raw == sent


def test_truncated_frame_is_counted_and_does_not_corrupt_the_next_datagram(server, client):
    frame = client.encode(cmd())
    client.send_bytes(frame[: len(frame) // 2])
    settle(server)
    assert server.recv() == []
    assert server.stats.truncated == 1 and server.stats.bad_data == 0
    assert any("truncated" in r for r in server.stats.rejections)
    sent = client.send(cmd(p=0.25))
    [r] = recv_n(server, 1)
    assert r.raw == sent and r.msg.get_type() == "SET_ATTITUDE_TARGET"
    assert abs(r.msg.body_roll_rate - 0.25) < 1e-7
    assert server.stats.truncated == 1 and server.stats.bad_data == 0


def test_truncated_frame_then_valid_frames_in_a_burst_all_arrive(server, client):
    frame = client.encode(hb())
    for _ in range(5):
        client.send_bytes(frame[:7])
        client.send(hb())
    got = recv_n(server, 5)
    assert len(got) == 5 and server.stats.truncated == 5
    assert all(r.msg.get_type() == "HEARTBEAT" for r in got)


def test_crc_corrupted_frame_is_rejected_and_counted(server, client):
    frame = bytearray(client.encode(cmd()))
    frame[-1] ^= 0xFF
    client.send_bytes(bytes(frame))
    settle(server)
    assert server.recv() == []
    assert server.stats.bad_data == 1 and server.stats.messages == 0
    assert any("CRC" in r for r in server.stats.rejections)
    sent = client.send(cmd())
    [r] = recv_n(server, 1)
    assert r.raw == sent


def test_corrupted_payload_byte_fails_crc(server, client):
    frame = bytearray(client.encode(cmd()))
    frame[12] ^= 0x01                                          # inside the payload
    client.send_bytes(bytes(frame))
    settle(server)
    assert server.recv() == [] and server.stats.bad_data == 1


def test_unknown_message_id_is_counted_apart_and_not_forwarded_unchecked(server, client):
    # pymavlink returns UNKNOWN_<id> for ids outside the dialect *before* any CRC check.
    frame = bytearray(client.encode(hb()))
    frame[7:10] = bytes([0x56, 0x34, 0x12])
    client.send_bytes(bytes(frame))
    settle(server)
    assert server.recv() == []
    assert server.stats.unknown == 1 and server.stats.bad_data == 0 and server.stats.messages == 0
    assert any("unknown message id" in r for r in server.stats.rejections)


def test_several_frames_in_one_datagram_are_all_received_with_their_own_bytes(server, client):
    frames = [client.encode(hb()), client.encode(cmd()), client.encode(M.statustext(6, "hi")[0])]
    client.send_bytes(b"".join(frames))
    got = recv_n(server, 3)
    assert [r.raw for r in got] == frames
    assert [r.msg.get_type() for r in got] == ["HEARTBEAT", "SET_ATTITUDE_TARGET", "STATUSTEXT"]
    assert server.stats.datagrams == 1


@pytest.mark.parametrize("msg", [
    hb(), cmd(), cmd(p=0.0, thrust=0.0),                        # zero tails: MAVLink 2 trims payload
    mavlink.MAVLink_set_attitude_target_message(0, 0, 0, 0, [0, 0, 0, 0], 0, 0, 0, 0),
    M.statustext(4, "x" * 120)[1], M.param_value("QS_LV_LIM1", 1.5, 0, 1), M.command_ack(400, 0),
], ids=lambda m: m.get_type())
def test_received_raw_bytes_equal_the_sent_bytes_exactly(server, client, msg):
    sent = client.send(msg)
    [r] = recv_n(server, 1)
    assert r.raw == sent and isinstance(r.raw, bytes)
    server.send_bytes(r.raw)                                   # routing forwards bytes unchanged
    [back] = recv_n(client, 1)
    assert back.raw == sent


def test_udpin_answers_every_peer_that_has_sent_to_it(server):
    port = server.local_address[1]
    with Link(f"udpout:127.0.0.1:{port}") as a, Link(f"udpout:127.0.0.1:{port}") as b, \
            Link(f"udpout:127.0.0.1:{port}") as c:
        for peer in (a, b, c):
            peer.send(hb())
        assert len(recv_n(server, 3)) == 3
        assert sorted(server.peers) == sorted([a.local_address, b.local_address, c.local_address])
        for peer in (a, b, c):                                 # a second datagram adds no duplicate
            peer.send(hb())
        assert len(recv_n(server, 3)) == 3 and len(server.peers) == 3
        sent = server.send(hb(5))
        for peer in (a, b, c):
            [r] = recv_n(peer, 1)
            assert r.raw == sent


def test_wait_times_out_when_nothing_arrives_and_wait_any_reports_ready_links(server, client):
    t0 = time.monotonic()
    assert server.wait(0.05) is False
    assert time.monotonic() - t0 < 1.0
    assert wait_any([server, client], 0.0) == []
    client.send(hb())
    assert wait_any([server, client], TIMEOUT) == [server]


def test_udpout_to_a_closed_port_neither_raises_nor_blocks():
    with Link("udpin:127.0.0.1:0") as tmp:
        port = tmp.local_address[1]
    with Link(f"udpout:127.0.0.1:{port}") as c:
        c.send(hb())
        c.wait(0.05)               # an ICMP port-unreachable may arrive as ECONNREFUSED
        assert c.recv() == []
        c.send(hb())


def test_close_is_idempotent_and_send_after_close_is_a_noop():
    link = Link("udpin:127.0.0.1:0")
    link.close()
    link.close()
    link.send_bytes(b"\xfd")


# -- TCP --------------------------------------------------------------------------------------

@pytest.fixture
def tcp_pair():
    with Link("tcpin:127.0.0.1:0") as srv:
        with Link(f"tcp:127.0.0.1:{srv.local_address[1]}", system_id=255, component_id=190) as cli:
            # recv() accepts the pending connection.
            deadline = time.monotonic() + TIMEOUT
            while srv.sock is None and time.monotonic() < deadline:
                srv.wait(0.1)
                srv.recv()
            assert srv.sock is not None
            yield srv, cli


def test_tcpin_and_tcp_exchange_in_both_directions(tcp_pair):
    srv, cli = tcp_pair
    sent = cli.send(cmd())
    [r] = recv_n(srv, 1)
    assert r.raw == sent and r.addr is None
    reply = srv.send(hb(3))
    [back] = recv_n(cli, 1)
    assert back.raw == reply and back.msg.custom_mode == 3


def test_tcp_frame_split_over_two_writes_is_parsed_once_whole(tcp_pair):
    srv, cli = tcp_pair
    frame = cli.encode(cmd(p=0.5))
    cli.send_bytes(frame[:9])
    settle(srv)
    assert srv.recv() == []                                    # a stream keeps the partial frame
    assert srv.stats.truncated == 0
    cli.send_bytes(frame[9:])
    [r] = recv_n(srv, 1)
    assert r.raw == frame and abs(r.msg.body_roll_rate - 0.5) < 1e-7
    assert srv.stats.bad_data == 0


def test_tcp_many_frames_in_one_stream_all_arrive_in_order(tcp_pair):
    srv, cli = tcp_pair
    frames = [cli.encode(cmd(p=i * 1e-2)) for i in range(200)]
    cli.send_bytes(b"".join(frames))
    got = recv_n(srv, 200)
    assert [r.raw for r in got] == frames


def test_tcpin_accepts_a_new_client_after_the_first_disconnects():
    with Link("tcpin:127.0.0.1:0") as srv:
        port = srv.local_address[1]
        for k in range(2):
            with Link(f"tcp:127.0.0.1:{port}") as cli:
                sent = cli.send(hb(k))
                [r] = recv_n(srv, 1)
                assert r.raw == sent
            # the server notices the close (EOF) and drops the connection
            deadline = time.monotonic() + TIMEOUT
            while srv.sock is not None and time.monotonic() < deadline:
                srv.wait(0.1)
                srv.recv()
            assert srv.sock is None


def test_frames_sent_together_share_datagrams_within_the_limit_and_arrive_unchanged():
    """Link.send_frames: whole frames, in order, as few datagrams of <= DATAGRAM_MAX bytes as hold them."""
    from mavlink_msgs.link import DATAGRAM_MAX, pack_datagrams
    frames = [bytes([0xFD]) + bytes([i]) * (200 + i) for i in range(12)]
    dgrams = pack_datagrams(frames)
    assert b"".join(dgrams) == b"".join(frames)
    # 201 + ... + 206 = 1,221 bytes fit; a 207th would make 1,428 > 1,400: six frames, then the other six
    assert [len(d) for d in dgrams] == [sum(range(201, 207)), sum(range(207, 213))]
    assert pack_datagrams([b"x" * (DATAGRAM_MAX + 5)]) == [b"x" * (DATAGRAM_MAX + 5)]   # never cut
    with Link("udpin:127.0.0.1:0") as rx:
        port = rx.local_address[1]
        with Link(f"udpout:127.0.0.1:{port}") as tx:
            msgs = [M.heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)] + [cmd(p=0.01 * i) for i in range(5)]
            sent = [tx.encode(m) for m in msgs]
            assert tx.send_frames(sent)
            settle(rx)
            dg = rx.recv_datagrams()
            assert len(dg) == 1                               # one datagram, one wake-up of the receiver
            got = rx.decode(*dg[0], [])
            assert [r.raw for r in got] == sent


def test_routable_frames_are_exactly_the_bound_systems_good_frames():
    """The header-peek route (companion/runtime/process.py _route_vehicle) forwards what the core would: the
    bound system's whole frames with a good CRC and a known id, nothing it must read first, nothing else."""
    from mavlink_msgs import link as link_mod
    if link_mod._codec is None:
        pytest.skip("the compiled codec is not built: everything is decoded before it is forwarded")
    mine, other = mavlink.MAVLink(None, srcSystem=1, srcComponent=1), mavlink.MAVLink(None, srcSystem=7, srcComponent=1)

    def fr(enc, m):
        b = bytes(m.pack(enc))
        enc.seq = (enc.seq + 1) % 256
        return b
    att = fr(mine, mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
    hb_ = fr(mine, hb())
    ts = fr(mine, mavlink.MAVLink_timesync_message(5, 6))
    foreign = fr(other, mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
    bad_crc = bytearray(fr(mine, mavlink.MAVLink_attitude_message(11, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)))
    bad_crc[-1] ^= 0xFF
    data = b"junk" + att + hb_ + ts + foreign + bytes(bad_crc) + att[:9]      # ... and a truncated tail
    routed = link_mod.routable_frames(data, 1, frozenset({mavlink.MAVLINK_MSG_ID_TIMESYNC}))
    assert routed == [att, hb_]
    assert link_mod.routable_frames(data, 7) == [foreign]


def test_a_link_that_checks_signatures_routes_only_unsigned_frames_on_a_peek():
    from mavlink_msgs import link as link_mod
    from mavlink_msgs.signing import enable_outgoing
    if link_mod._codec is None:
        pytest.skip("the compiled codec is not built")
    plain, signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=1), mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_outgoing(signed, b"k" * 32, 0)
    a = bytes(mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(plain))
    b = bytes(mavlink.MAVLink_attitude_message(11, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(signed))
    assert b[2] & 1                                              # b carries a signature
    assert link_mod.routable_frames(a + b, 1) == [a, b]
    assert link_mod.routable_frames(a + b, 1, unsigned_only=True) == [a]
