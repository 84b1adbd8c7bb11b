"""The compiled MAVLink codec (mavlink_msgs._native, issue 14) against pymavlink and mavlink_msgs.signing.

Exact: encoded bytes bit for bit (pymavlink's payload truncation, sequence, signing), decoded floats by their bits,
the cut of corrupted datagrams into frames and their verdicts as the project's robust pymavlink parser reaches
them, signature verdicts against SignatureCheck, and a link's messages and counters with and without it.  Skips
without a Rust toolchain.
"""
from __future__ import annotations

import random
import shutil
import struct

import pytest

from mavlink_msgs import signing
from mavlink_msgs.dialect import mavlink

try:
    from mavlink_msgs import _native as nat
except ImportError as exc:
    if shutil.which("cargo") is None:
        pytest.skip("no Rust toolchain (cargo) here: the codec is not built", allow_module_level=True)
    pytest.fail(f"cargo is on PATH but mavlink_msgs._native is not importable: {exc}", pytrace=False)

F = struct.Struct("<f")


def _f32(rng):
    """A float32-representable value, sometimes 0 (payload truncation), huge, tiny or a denormal."""
    c = rng.random()
    if c < 0.15:
        return 0.0
    if c < 0.2:
        return F.unpack(struct.pack("<I", rng.getrandbits(23)))[0]          # a denormal
    return F.unpack(F.pack(rng.uniform(-1e4, 1e4) * 10.0 ** rng.randint(-6, 3)))[0]


def _bits(v):
    return tuple(_bits(x) for x in v) if isinstance(v, (list, tuple)) else (
        struct.pack("<d", v) if isinstance(v, float) else v)


def _random_message(rng):
    k = rng.choice((30, 31, 32, 82))
    ms = rng.getrandbits(32)
    if k == 30:
        return mavlink.MAVLink_attitude_message(ms, *(_f32(rng) for _ in range(6)))
    if k == 31:
        return mavlink.MAVLink_attitude_quaternion_message(ms, *(_f32(rng) for _ in range(7)),
                                                           [_f32(rng) if rng.random() < 0.3 else 0.0 for _ in range(4)])
    if k == 32:
        return mavlink.MAVLink_local_position_ned_message(ms, *(_f32(rng) for _ in range(6)))
    return mavlink.MAVLink_set_attitude_target_message(ms, rng.randint(0, 255), rng.randint(0, 255),
                                                       rng.choice((0, 7, 128, 135, 255)),
                                                       [_f32(rng) for _ in range(4)], *(_f32(rng) for _ in range(4)))


def _native_encode(m, seq, sysid, compid, signer):
    f = [getattr(m, n) for n in m.get_fieldnames()]
    args = (seq, sysid, compid, *[tuple(v) if isinstance(v, list) else v for v in f])
    enc = {30: nat.encode_attitude, 31: nat.encode_attitude_quaternion, 32: nat.encode_local_position_ned,
           82: nat.encode_set_attitude_target}[m.get_msgId()]
    return enc(*args, signer=signer)


def test_random_hot_messages_encode_and_decode_exactly_as_pymavlink():
    rng = random.Random(14)
    key = bytes(range(32))
    for i in range(3000):
        m = _random_message(rng)
        sysid, compid, seq = rng.randint(1, 255), rng.randint(0, 255), rng.randint(0, 255)
        signed = i % 2 == 1
        enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        enc.seq = seq
        signer = None
        if signed:
            ts = 10_000_000 + i
            enc.signing.secret_key, enc.signing.link_id, enc.signing.timestamp = key, 3, ts
            enc.signing.sign_outgoing = True
            signer = nat.Signer(key, 3, ts)
        ref = bytes(m.pack(enc))
        assert _native_encode(m, seq, sysid, compid, signer) == ref, (i, m)
        parsed = mavlink.MAVLink(None)
        parsed.robust_parsing = True
        back = parsed.parse_buffer(ref)[0]
        msgid, fields = nat.decode(ref)
        assert msgid == back.get_msgId()
        assert _bits(fields) == _bits(tuple(getattr(back, n) for n in back.get_fieldnames())), (i, m)


def _pymavlink_items(data):
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return [m.get_type() if m.get_type() in ("BAD_DATA",) or m.get_type().startswith("UNKNOWN_")
            else m.get_msgId() for m in (p.parse_buffer(data) or [])]


def test_corrupted_datagrams_are_cut_and_judged_as_the_project_parser_does():
    rng = random.Random(3)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    agree = 0
    for i in range(2000):
        frames = [bytes(_random_message(rng).pack(enc)) for _ in range(rng.randint(1, 3))]
        data = bytearray(b"".join(frames))
        c = rng.random()
        if c < 0.3:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)         # a bit flip anywhere
        elif c < 0.45:
            data = data[: rng.randrange(1, len(data))]                     # truncated
        elif c < 0.6:
            j = rng.randrange(len(data))
            data[j:j] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 6)))   # garbage inside
        data = bytes(data)
        ref = _pymavlink_items(data)
        got = []
        for item in nat.parse(data):
            kind, msgid, crc_ok, fields = item[2], item[3], item[8], item[9]
            if kind == nat.FRAME and crc_ok is None:
                got.append(f"UNKNOWN_{msgid}")
            elif kind == nat.FRAME and crc_ok:
                got.append(msgid)
                assert fields is not None
            elif kind != nat.TRUNCATED:
                got.append("BAD_DATA")
        ref = [r if not (isinstance(r, str) and r.startswith("UNKNOWN_")) else r for r in ref]
        assert got == ref, (i, data.hex(), got, ref)
        agree += 1
    assert agree == 2000


def test_signature_verdicts_are_those_of_the_projects_check():
    rng = random.Random(9)
    key, other = bytes(range(32)), bytes(range(1, 33))
    ref, mine = signing.SignatureCheck(key), nat.Verifier(key)
    wall = 1.9e9
    for i in range(600):
        m = _random_message(rng)
        enc = mavlink.MAVLink(None, srcSystem=rng.choice((1, 2)), srcComponent=1)
        c = rng.random()
        if c < 0.8:
            enc.signing.secret_key = other if c < 0.1 else key
            enc.signing.link_id = rng.choice((0, 1))
            # mostly increasing timestamps, some replays and some far in the past
            base = signing.now_ticks(wall)
            enc.signing.timestamp = base + i * 10 if c > 0.2 else base - rng.randint(0, 10 ** 8)
            enc.signing.sign_outgoing = True
        raw = bytes(m.pack(enc))
        if rng.random() < 0.05 and len(raw) > 20:
            raw = raw[:12] + bytes([raw[12] ^ 0xFF]) + raw[13:]           # altered payload
        assert mine.check(raw, wall) == ref.check(raw, wall), i
    assert mine.counts == ref.counts and sum(ref.counts.values()) == 600
    assert min(ref.counts.values()) > 0            # every verdict was exercised


def _view(m):
    h = m._header
    return (m.get_type(), _bits(tuple(getattr(m, n) for n in m.get_fieldnames())), bytes(m.get_msgbuf()),
            bytes(m._payload), m._crc, m._signed, (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq,
                                                   h.srcSystem, h.srcComponent))


def test_a_link_hands_back_the_same_messages_and_counts_with_or_without_the_codec(monkeypatch):
    """Link._parse with the codec (datagrams of hot frames only) against pymavlink's path for all of it: equal
    messages — fields, header, bytes, CRC — and equal counters, on clean, mixed, corrupted and signed datagrams."""
    from mavlink_msgs import link as link_mod
    rng = random.Random(21)
    key = bytes(range(32))
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    senc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    senc.signing.secret_key, senc.signing.link_id, senc.signing.timestamp = key, 0, signing.now_ticks()
    senc.signing.sign_outgoing = True
    datagrams = []
    for i in range(1500):
        e = senc if i % 3 == 0 else enc
        frames = [bytes(_random_message(rng).pack(e)) for _ in range(rng.randint(1, 3))]
        if rng.random() < 0.1:
            frames.append(bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(e)))   # not a hot one
        data = bytearray(b"".join(frames))
        if rng.random() < 0.2:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        datagrams.append(bytes(data))
    fast = 0
    results = []
    for use_codec in (False, True):
        monkeypatch.setattr(link_mod, "_codec", nat if use_codec else None)
        lk = link_mod.Link("udpin:127.0.0.1:0", signing_key=key)
        try:
            out = []
            for d in datagrams:
                lk._parse(d, ("127.0.0.1", 1), out, stream=False)
                fast += use_codec and link_mod._hot_messages(d) is not None
            results.append(([(_view(r.msg), r.raw, r.signed) for r in out], vars(lk.stats)))
        finally:
            lk.close()
    assert results[0][0] == results[1][0]
    assert results[0][1] == results[1][1]
    assert fast > 900                      # most datagrams took the compiled path


def test_frames_the_links_send_are_pymavlinks_bytes_and_leave_the_encoder_alike(monkeypatch):
    """link.frame packs the hot messages with the codec: the same bytes as pymavlink's pack, the sequence and the
    signing timestamp advanced the same way (with the project's enable_outgoing), over a sequence wrap."""
    from mavlink_msgs import link as link_mod
    rng = random.Random(31)
    msgs = [_random_message(rng) for _ in range(700)] + [mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)]
    for signed in (False, True):
        out = []
        for use_codec in (False, True):
            monkeypatch.setattr(link_mod, "_codec", nat if use_codec else None)
            enc = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
            if signed:
                signing.enable_outgoing(enc, bytes(range(32)), 2)
                enc.signing.timestamp = 123456789
            data = [link_mod.frame(enc, m) for m in msgs]
            out.append((data, enc.seq, enc.signing.timestamp))
        assert out[0] == out[1]
