//! MAVLink framing and the four hot-path messages of quadsafe (issue 14), byte- and value-identical to
//! pymavlink 2.4.50's `dialects.v20.ardupilotmega` (the dialect of mavlink_msgs/dialect.py):
//!
//! * [`peek`] / [`frames`]: a datagram's items (frames, garbage runs, a truncated tail) exactly as pymavlink's
//!   robust parser (`MAVLink.parse_buffer` with `robust_parsing = True`) cuts them, from the headers alone;
//! * [`x25`], [`crc_ok`], [`dialect_crc_extra`]: CRC-16/MCRF4XX with CRC_EXTRA, for every message of the dialect;
//! * [`decode`] / [`decode_payload`]: ATTITUDE (30), ATTITUDE_QUATERNION (31), LOCAL_POSITION_NED (32) and
//!   SET_ATTITUDE_TARGET (82), with MAVLink 2 zero-truncated tails and extension fields;
//! * [`encode`] / [`encode_v1`]: the same four as frames byte-identical to pymavlink's `pack` (payload tail
//!   truncation, signing with [`Signer`] as `MAVLink_message.sign_packet`);
//! * [`Verifier`]: mavlink_msgs/signing.py's `SignatureCheck.check` (its replay rules, its verdicts).
//!
//! Self-contained: no crate dependencies (SHA-256 is [`Sha256`] below), no `use crate::`, no pyo3.
//! Float fields are kept as the f32 on the wire; [`f32_to_py`] / [`py_to_f32`] are CPython 3.11's
//! `struct` conversions (`'<f'` unpack / pack), NaN payloads included.

use std::collections::HashMap;
use std::fmt;

pub const STX_V1: u8 = 0xFE;
pub const STX_V2: u8 = 0xFD;
pub const HEADER_LEN_V1: usize = 6;
pub const HEADER_LEN_V2: usize = 10;
pub const CHECKSUM_LEN: usize = 2;
pub const SIGNATURE_LEN: usize = 13;
pub const IFLAG_SIGNED: u8 = 0x01;

pub const MSG_ID_ATTITUDE: u32 = 30;
pub const MSG_ID_ATTITUDE_QUATERNION: u32 = 31;
pub const MSG_ID_LOCAL_POSITION_NED: u32 = 32;
pub const MSG_ID_SET_ATTITUDE_TARGET: u32 = 82;

/// CRC_EXTRA of the four (pymavlink 2.4.50 ardupilotmega; also in [`DIALECT_CRC_EXTRA`]).
pub const CRC_EXTRA_ATTITUDE: u8 = 39;
pub const CRC_EXTRA_ATTITUDE_QUATERNION: u8 = 246;
pub const CRC_EXTRA_LOCAL_POSITION_NED: u8 = 185;
pub const CRC_EXTRA_SET_ATTITUDE_TARGET: u8 = 49;

/// Payload sizes as the dialect's struct (pymavlink's `unpacker.size`, extensions included).
pub const LEN_ATTITUDE: usize = 28;
pub const LEN_ATTITUDE_QUATERNION: usize = 48; // 32 + repr_offset_q[4] (extension)
pub const LEN_LOCAL_POSITION_NED: usize = 28;
pub const LEN_SET_ATTITUDE_TARGET: usize = 39; // what pymavlink's dialect has (no thrust_body)
/// SET_ATTITUDE_TARGET with common.xml's newer `thrust_body[3]` extension (not in pymavlink 2.4.50's dialect).
pub const LEN_SET_ATTITUDE_TARGET_EXT: usize = 51;
/// The longest payload of the four (a buffer for [`Message::payload`]).
pub const MAX_HOT_PAYLOAD: usize = 51;

// ---------------------------------------------------------------------------------------------------------
// Framing
// ---------------------------------------------------------------------------------------------------------

/// What one item of a datagram is (the cut pymavlink's robust parser makes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A whole frame (its CRC not yet checked).
    Frame = 0,
    /// A run of bytes up to the next 0xFE/0xFD (pymavlink: one BAD_DATA "Bad prefix").
    Garbage = 1,
    /// The datagram ends inside this frame (pymavlink: a partial buffer; link.py counts it `truncated`).
    Truncated = 2,
    /// A whole MAVLink 2 frame with incompat flags other than SIGNED (pymavlink: BAD_DATA, CRC not checked).
    BadFlags = 3,
}

/// One item of a datagram, from its header alone.  For [`Kind::Garbage`] only `kind` and `len` mean anything;
/// for [`Kind::Truncated`] the fields are those of the bytes present (0 where absent).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    /// Bytes of the buffer this item covers (a frame: header + payload + CRC + signature).
    pub len: usize,
    /// The frame's whole length as its header says (0 when fewer than 3 bytes are there, or garbage).
    pub expected_len: usize,
    /// 1 (0xFE), 2 (0xFD), 0 for garbage.
    pub version: u8,
    pub payload_len: u8,
    pub incompat_flags: u8,
    pub compat_flags: u8,
    pub seq: u8,
    pub sysid: u8,
    pub compid: u8,
    pub msgid: u32,
    /// MAVLink 2 with the SIGNED incompat flag (a 13-byte signature block follows the CRC); not verified.
    pub signed: bool,
}

impl Header {
    pub fn header_len(&self) -> usize {
        if self.version == 2 { HEADER_LEN_V2 } else { HEADER_LEN_V1 }
    }

    /// The payload's range inside the frame (frame-relative).
    pub fn payload_range(&self) -> std::ops::Range<usize> {
        let h = self.header_len();
        h..h + self.payload_len as usize
    }

    /// Offset of the 2 CRC bytes inside the frame.
    pub fn crc_offset(&self) -> usize {
        self.header_len() + self.payload_len as usize
    }
}

const fn empty_header(kind: Kind, len: usize) -> Header {
    Header { kind, len, expected_len: 0, version: 0, payload_len: 0, incompat_flags: 0, compat_flags: 0, seq: 0,
             sysid: 0, compid: 0, msgid: 0, signed: false }
}

/// The first item of `buf` (None if `buf` is empty).  The cut is pymavlink's: at a 0xFD/0xFE the frame's length
/// comes from its length byte (and, MAVLink 2, the SIGNED flag); anything else is garbage up to the next
/// 0xFD/0xFE.  A corrupted length therefore misframes what follows, as in pymavlink.
pub fn peek(buf: &[u8]) -> Option<Header> {
    let b0 = *buf.first()?;
    if b0 != STX_V1 && b0 != STX_V2 {
        let run = buf.iter().position(|&b| b == STX_V1 || b == STX_V2).unwrap_or(buf.len());
        return Some(empty_header(Kind::Garbage, run));
    }
    let v2 = b0 == STX_V2;
    let mut h = empty_header(Kind::Truncated, buf.len());
    h.version = if v2 { 2 } else { 1 };
    if buf.len() >= 2 {
        h.payload_len = buf[1];
    }
    if buf.len() < 3 {
        return Some(h);
    }
    let hl = if v2 { HEADER_LEN_V2 } else { HEADER_LEN_V1 };
    let signed = v2 && buf[2] & IFLAG_SIGNED != 0;
    let expected = buf[1] as usize + hl + CHECKSUM_LEN + if signed { SIGNATURE_LEN } else { 0 };
    h.expected_len = expected;
    h.signed = signed;
    let at = |i: usize| buf.get(i).copied().unwrap_or(0);
    if v2 {
        h.incompat_flags = buf[2];
        h.compat_flags = at(3);
        h.seq = at(4);
        h.sysid = at(5);
        h.compid = at(6);
        h.msgid = at(7) as u32 | (at(8) as u32) << 8 | (at(9) as u32) << 16;
    } else {
        h.seq = buf[2];
        h.sysid = at(3);
        h.compid = at(4);
        h.msgid = at(5) as u32;
    }
    if buf.len() < expected {
        return Some(h);
    }
    h.len = expected;
    h.kind = if v2 && buf[2] & !IFLAG_SIGNED != 0 { Kind::BadFlags } else { Kind::Frame };
    Some(h)
}

/// Every item of a datagram with its offset, in order (a [`Kind::Truncated`] item, if any, is the last).
pub fn frames(buf: &[u8]) -> Frames<'_> {
    Frames { buf, pos: 0 }
}

pub struct Frames<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Iterator for Frames<'_> {
    type Item = (usize, Header);
    fn next(&mut self) -> Option<(usize, Header)> {
        let h = peek(&self.buf[self.pos..])?;
        let at = self.pos;
        self.pos += h.len;
        Some((at, h))
    }
}

// ---------------------------------------------------------------------------------------------------------
// CRC
// ---------------------------------------------------------------------------------------------------------

/// CRC-16/MCRF4XX (MAVLink's "X.25", reflected polynomial 0x8408), continuing from `crc` (start with 0xFFFF):
/// slice-by-8 tables, [`x25_bitwise`] is the reference (mavlink's checksum.h, pymavlink's `_x25crc_slow`).
#[inline]
pub fn x25(data: &[u8], mut crc: u16) -> u16 {
    let t = &CRC_TABLES;
    let mut chunks = data.chunks_exact(8);
    for b in &mut chunks {
        let x0 = (b[0] ^ crc as u8) as usize;
        let x1 = (b[1] ^ (crc >> 8) as u8) as usize;
        crc = t[7][x0] ^ t[6][x1] ^ t[5][b[2] as usize] ^ t[4][b[3] as usize] ^ t[3][b[4] as usize]
            ^ t[2][b[5] as usize] ^ t[1][b[6] as usize] ^ t[0][b[7] as usize];
    }
    for &b in chunks.remainder() {
        crc = (crc >> 8) ^ t[0][((crc as u8) ^ b) as usize];
    }
    crc
}

/// The byte-at-a-time CRC-16/MCRF4XX of mavlink's checksum.h.
pub fn x25_bitwise(data: &[u8], mut crc: u16) -> u16 {
    for &b in data {
        let mut tmp = b ^ (crc as u8);
        tmp ^= tmp << 4;
        let t = tmp as u16;
        crc = (crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4);
    }
    crc
}

/// `CRC_TABLES[k][b]`: the CRC register's change from byte `b` followed by `k` zero bytes (from a zero register).
static CRC_TABLES: [[u16; 256]; 8] = crc_tables();

const fn crc_tables() -> [[u16; 256]; 8] {
    let mut t = [[0u16; 256]; 8];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u16;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0x8408 } else { c >> 1 };
            k += 1;
        }
        t[0][i] = c;
        i += 1;
    }
    let mut s = 1;
    while s < 8 {
        let mut i = 0;
        while i < 256 {
            let prev = t[s - 1][i];
            t[s][i] = (prev >> 8) ^ t[0][(prev & 0xFF) as usize];
            i += 1;
        }
        s += 1;
    }
    t
}

/// The CRC a frame should carry: over everything after the marker up to the CRC, then CRC_EXTRA.
pub fn frame_crc(frame: &[u8], h: &Header, crc_extra: u8) -> u16 {
    x25(&[crc_extra], x25(&frame[1..h.crc_offset()], 0xFFFF))
}

/// The CRC it does carry.
pub fn frame_crc_received(frame: &[u8], h: &Header) -> u16 {
    let o = h.crc_offset();
    u16::from_le_bytes([frame[o], frame[o + 1]])
}

/// Whether the whole frame at the start of `frame` (MAVLink 1 or 2, its length from its header) has a good CRC
/// under `crc_extra`; false if there is no whole frame there.
pub fn crc_ok(frame: &[u8], crc_extra: u8) -> bool {
    match peek(frame) {
        Some(h) if matches!(h.kind, Kind::Frame | Kind::BadFlags) => {
            frame_crc(frame, &h, crc_extra) == frame_crc_received(frame, &h)
        }
        _ => false,
    }
}

/// CRC_EXTRA of a message id of the dialect, None outside it (pymavlink: `UNKNOWN_<id>`, no CRC check).
pub fn dialect_crc_extra(msgid: u32) -> Option<u8> {
    match msgid {
        MSG_ID_ATTITUDE => Some(CRC_EXTRA_ATTITUDE),
        MSG_ID_ATTITUDE_QUATERNION => Some(CRC_EXTRA_ATTITUDE_QUATERNION),
        MSG_ID_LOCAL_POSITION_NED => Some(CRC_EXTRA_LOCAL_POSITION_NED),
        MSG_ID_SET_ATTITUDE_TARGET => Some(CRC_EXTRA_SET_ATTITUDE_TARGET),
        _ => DIALECT_CRC_EXTRA.binary_search_by_key(&msgid, |&(id, _)| id).ok().map(|i| DIALECT_CRC_EXTRA[i].1),
    }
}

/// The CRC verdict pymavlink would reach on a [`Kind::Frame`]: Some(ok) for ids of the dialect, None for others
/// (and for anything that is not a whole frame with valid flags).
pub fn frame_crc_verdict(frame: &[u8], h: &Header) -> Option<bool> {
    if h.kind != Kind::Frame {
        return None;
    }
    let extra = dialect_crc_extra(h.msgid)?;
    Some(frame_crc(frame, h, extra) == frame_crc_received(frame, h))
}

// ---------------------------------------------------------------------------------------------------------
// CPython's float32 conversions
// ---------------------------------------------------------------------------------------------------------

/// `struct.unpack('<f')` in CPython 3.11 (C's float→double, x86-64 `cvtss2sd` / AArch64 `fcvt`): exact for
/// every number; a NaN keeps its sign and payload (shifted up 29 bits) and is quieted.
#[inline]
pub fn f32_to_py(x: f32) -> f64 {
    if x.is_nan() {
        let b = x.to_bits() as u64;
        f64::from_bits(((b & 0x8000_0000) << 32) | 0x7FF8_0000_0000_0000 | ((b & 0x007F_FFFF) << 29))
    } else {
        x as f64
    }
}

/// `struct.pack('<f')` in CPython 3.11: round to nearest; a finite value that rounds to ±inf is an error
/// (Python's OverflowError "float too large to pack with f format"); a NaN keeps its sign and the top 23 bits
/// of its payload and is quieted.
#[inline]
pub fn py_to_f32(x: f64) -> Result<f32, EncodeError> {
    if x.is_nan() {
        let b = x.to_bits();
        Ok(f32::from_bits(((b >> 32) as u32 & 0x8000_0000) | 0x7FC0_0000 | ((b >> 29) as u32 & 0x007F_FFFF)))
    } else {
        let y = x as f32;
        if y.is_infinite() && !x.is_infinite() { Err(EncodeError::FloatOverflow(x)) } else { Ok(y) }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EncodeError {
    FloatOverflow(f64),
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EncodeError::FloatOverflow(x) => write!(f, "float too large to pack with f format ({x:e})"),
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// The four messages
// ---------------------------------------------------------------------------------------------------------

/// ATTITUDE (30).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Attitude {
    pub time_boot_ms: u32,
    pub roll: f32,
    pub pitch: f32,
    pub yaw: f32,
    pub rollspeed: f32,
    pub pitchspeed: f32,
    pub yawspeed: f32,
}

/// ATTITUDE_QUATERNION (31); `repr_offset_q` is a MAVLink 2 extension (zeros when absent).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AttitudeQuaternion {
    pub time_boot_ms: u32,
    pub q1: f32,
    pub q2: f32,
    pub q3: f32,
    pub q4: f32,
    pub rollspeed: f32,
    pub pitchspeed: f32,
    pub yawspeed: f32,
    pub repr_offset_q: [f32; 4],
}

/// LOCAL_POSITION_NED (32).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LocalPositionNed {
    pub time_boot_ms: u32,
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub vx: f32,
    pub vy: f32,
    pub vz: f32,
}

/// SET_ATTITUDE_TARGET (82).  `thrust_body` is common.xml's newer extension, absent from pymavlink 2.4.50's
/// dialect: decoded when present (zeros otherwise; pymavlink ignores those bytes); encoded only when not all
/// +0.0, so the default frame is exactly pymavlink's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SetAttitudeTarget {
    pub time_boot_ms: u32,
    pub target_system: u8,
    pub target_component: u8,
    pub type_mask: u8,
    pub q: [f32; 4],
    pub body_roll_rate: f32,
    pub body_pitch_rate: f32,
    pub body_yaw_rate: f32,
    pub thrust: f32,
    pub thrust_body: [f32; 3],
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Message {
    Attitude(Attitude),
    AttitudeQuaternion(AttitudeQuaternion),
    LocalPositionNed(LocalPositionNed),
    SetAttitudeTarget(SetAttitudeTarget),
}

impl Message {
    pub fn msgid(&self) -> u32 {
        match self {
            Message::Attitude(_) => MSG_ID_ATTITUDE,
            Message::AttitudeQuaternion(_) => MSG_ID_ATTITUDE_QUATERNION,
            Message::LocalPositionNed(_) => MSG_ID_LOCAL_POSITION_NED,
            Message::SetAttitudeTarget(_) => MSG_ID_SET_ATTITUDE_TARGET,
        }
    }

    pub fn crc_extra(&self) -> u8 {
        hot_crc_extra(self.msgid()).unwrap()
    }

    /// The whole payload before truncation; the length is the dialect's (SET_ATTITUDE_TARGET: 51 with a
    /// non-zero `thrust_body`, else 39).
    pub fn payload(&self, out: &mut [u8; MAX_HOT_PAYLOAD]) -> usize {
        fn put(out: &mut [u8], at: usize, v: f32) {
            out[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
        match self {
            Message::Attitude(m) => {
                out[0..4].copy_from_slice(&m.time_boot_ms.to_le_bytes());
                for (i, v) in [m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed].into_iter().enumerate() {
                    put(out, 4 + 4 * i, v);
                }
                LEN_ATTITUDE
            }
            Message::AttitudeQuaternion(m) => {
                out[0..4].copy_from_slice(&m.time_boot_ms.to_le_bytes());
                let r = m.repr_offset_q;
                for (i, v) in [m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed, r[0], r[1], r[2], r[3]]
                    .into_iter().enumerate() {
                    put(out, 4 + 4 * i, v);
                }
                LEN_ATTITUDE_QUATERNION
            }
            Message::LocalPositionNed(m) => {
                out[0..4].copy_from_slice(&m.time_boot_ms.to_le_bytes());
                for (i, v) in [m.x, m.y, m.z, m.vx, m.vy, m.vz].into_iter().enumerate() {
                    put(out, 4 + 4 * i, v);
                }
                LEN_LOCAL_POSITION_NED
            }
            Message::SetAttitudeTarget(m) => {
                out[0..4].copy_from_slice(&m.time_boot_ms.to_le_bytes());
                let q = m.q;
                for (i, v) in [q[0], q[1], q[2], q[3], m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
                    .into_iter().enumerate() {
                    put(out, 4 + 4 * i, v);
                }
                out[36] = m.target_system;
                out[37] = m.target_component;
                out[38] = m.type_mask;
                if m.thrust_body.iter().all(|v| v.to_bits() == 0) {
                    LEN_SET_ATTITUDE_TARGET
                } else {
                    for (i, v) in m.thrust_body.into_iter().enumerate() {
                        put(out, 39 + 4 * i, v);
                    }
                    LEN_SET_ATTITUDE_TARGET_EXT
                }
            }
        }
    }
}

/// CRC_EXTRA of the four hot ids, None for any other.
pub fn hot_crc_extra(msgid: u32) -> Option<u8> {
    match msgid {
        MSG_ID_ATTITUDE => Some(CRC_EXTRA_ATTITUDE),
        MSG_ID_ATTITUDE_QUATERNION => Some(CRC_EXTRA_ATTITUDE_QUATERNION),
        MSG_ID_LOCAL_POSITION_NED => Some(CRC_EXTRA_LOCAL_POSITION_NED),
        MSG_ID_SET_ATTITUDE_TARGET => Some(CRC_EXTRA_SET_ATTITUDE_TARGET),
        _ => None,
    }
}

#[inline]
fn u32_at(p: &[u8; 52], at: usize) -> u32 {
    u32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

#[inline]
fn f32_at(p: &[u8; 52], at: usize) -> f32 {
    f32::from_bits(u32_at(p, at))
}

/// A hot message from its payload as received: shorter payloads are zero-extended (MAVLink 2 truncation;
/// pymavlink does the same for MAVLink 1), bytes beyond the message's size are ignored (as pymavlink does).
/// None for ids other than the four.
pub fn decode_payload(msgid: u32, payload: &[u8]) -> Option<Message> {
    let mut p = [0u8; 52];
    let n = payload.len().min(52);
    p[..n].copy_from_slice(&payload[..n]);
    let f = |i: usize| f32_at(&p, 4 + 4 * i);
    let t = u32_at(&p, 0);
    Some(match msgid {
        MSG_ID_ATTITUDE => Message::Attitude(Attitude {
            time_boot_ms: t, roll: f(0), pitch: f(1), yaw: f(2), rollspeed: f(3), pitchspeed: f(4), yawspeed: f(5),
        }),
        MSG_ID_ATTITUDE_QUATERNION => Message::AttitudeQuaternion(AttitudeQuaternion {
            time_boot_ms: t, q1: f(0), q2: f(1), q3: f(2), q4: f(3), rollspeed: f(4), pitchspeed: f(5),
            yawspeed: f(6), repr_offset_q: [f(7), f(8), f(9), f(10)],
        }),
        MSG_ID_LOCAL_POSITION_NED => Message::LocalPositionNed(LocalPositionNed {
            time_boot_ms: t, x: f(0), y: f(1), z: f(2), vx: f(3), vy: f(4), vz: f(5),
        }),
        MSG_ID_SET_ATTITUDE_TARGET => Message::SetAttitudeTarget(SetAttitudeTarget {
            time_boot_ms: t, q: [f(0), f(1), f(2), f(3)], body_roll_rate: f(4), body_pitch_rate: f(5),
            body_yaw_rate: f(6), thrust: f(7), target_system: p[36], target_component: p[37], type_mask: p[38],
            thrust_body: [f32_at(&p, 39), f32_at(&p, 43), f32_at(&p, 47)],
        }),
        _ => return None,
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    Empty,
    Garbage,
    Truncated,
    BadFlags(u8),
    /// Not one of the four hot ids (the id; it may well be in the dialect).
    NotHot(u32),
    BadCrc { msgid: u32, got: u16, want: u16 },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Empty => write!(f, "no data"),
            DecodeError::Garbage => write!(f, "no MAVLink frame here (bad prefix)"),
            DecodeError::Truncated => write!(f, "truncated frame"),
            DecodeError::BadFlags(x) => write!(f, "invalid incompat_flags 0x{x:x}"),
            DecodeError::NotHot(id) => write!(f, "message id {id} is not one of 30, 31, 32, 82"),
            DecodeError::BadCrc { msgid, got, want } => {
                write!(f, "invalid MAVLink CRC in msgID {msgid} 0x{got:04x} should be 0x{want:04x}")
            }
        }
    }
}

/// The hot message of the frame at the start of `frame` (its CRC checked; a signature is not: see [`Verifier`]).
pub fn decode(frame: &[u8]) -> Result<(Header, Message), DecodeError> {
    let h = peek(frame).ok_or(DecodeError::Empty)?;
    match h.kind {
        Kind::Frame => {}
        Kind::Garbage => return Err(DecodeError::Garbage),
        Kind::Truncated => return Err(DecodeError::Truncated),
        Kind::BadFlags => return Err(DecodeError::BadFlags(h.incompat_flags)),
    }
    decode_frame(frame, &h).map(|m| (h, m))
}

/// [`decode`] for a frame already peeked (`h` = `peek(frame)`, a [`Kind::Frame`]).
pub fn decode_frame(frame: &[u8], h: &Header) -> Result<Message, DecodeError> {
    let extra = hot_crc_extra(h.msgid).ok_or(DecodeError::NotHot(h.msgid))?;
    let want = frame_crc(frame, h, extra);
    let got = frame_crc_received(frame, h);
    if got != want {
        return Err(DecodeError::BadCrc { msgid: h.msgid, got, want });
    }
    Ok(decode_payload(h.msgid, &frame[h.payload_range()]).unwrap())
}

// ---------------------------------------------------------------------------------------------------------
// Encoding and signing
// ---------------------------------------------------------------------------------------------------------

/// Outgoing signing state, as pymavlink's `MAVLinkSigning` with `sign_outgoing`: every signed frame carries
/// `timestamp` (its low 48 bits) and advances it by one.
#[derive(Clone, Debug)]
pub struct Signer {
    pub key: Vec<u8>,
    pub link_id: u8,
    pub timestamp: u64,
}

impl Signer {
    pub fn new(key: &[u8], link_id: u8, timestamp: u64) -> Self {
        Signer { key: key.to_vec(), link_id, timestamp }
    }

    /// Append the signature block to the frame that ends `out` and starts at `start` (its SIGNED flag set).
    pub fn sign(&mut self, out: &mut Vec<u8>, start: usize) {
        out.push(self.link_id);
        out.extend_from_slice(&self.timestamp.to_le_bytes()[..6]);
        let mut h = Sha256::new();
        h.update(&self.key);
        h.update(&out[start..]);
        let d = h.finalize();
        out.extend_from_slice(&d[..6]);
        self.timestamp = self.timestamp.wrapping_add(1);
    }
}

/// Append `msg` as a MAVLink 2 frame to `out`: pymavlink's `msg.pack(mav)` with `mav.seq/srcSystem/srcComponent`
/// = `seq/sysid/compid` (trailing zero bytes of the payload dropped, at least one kept), signed when `signer` is
/// given.  Returns the frame's length.
pub fn encode(msg: &Message, seq: u8, sysid: u8, compid: u8, signer: Option<&mut Signer>, out: &mut Vec<u8>)
              -> usize {
    let mut buf = [0u8; MAX_HOT_PAYLOAD];
    let full = msg.payload(&mut buf);
    encode_raw(msg.msgid(), msg.crc_extra(), &buf[..full], seq, sysid, compid, signer, out)
}

/// [`encode`] for any message id: `payload` is its whole payload (it is truncated here).
#[allow(clippy::too_many_arguments)]
pub fn encode_raw(msgid: u32, crc_extra: u8, payload: &[u8], seq: u8, sysid: u8, compid: u8,
                  signer: Option<&mut Signer>, out: &mut Vec<u8>) -> usize {
    let mut plen = payload.len();
    while plen > 1 && payload[plen - 1] == 0 {
        plen -= 1;
    }
    let start = out.len();
    let flags = if signer.is_some() { IFLAG_SIGNED } else { 0 };
    let id = msgid.to_le_bytes();
    out.extend_from_slice(&[STX_V2, plen as u8, flags, 0, seq, sysid, compid, id[0], id[1], id[2]]);
    out.extend_from_slice(&payload[..plen]);
    let crc = x25(&[crc_extra], x25(&out[start + 1..], 0xFFFF));
    out.extend_from_slice(&crc.to_le_bytes());
    if let Some(s) = signer {
        s.sign(out, start);
    }
    out.len() - start
}

/// Append `msg` as a MAVLink 1 frame (pymavlink's `pack(mav, force_mavlink1=True)`: never truncated, never
/// signed, and, a pymavlink quirk, ATTITUDE_QUATERNION keeps its `repr_offset_q` extension: 48 bytes).
/// SET_ATTITUDE_TARGET's `thrust_body` is not sent (MAVLink 1 has no extensions; pymavlink's dialect has none).
pub fn encode_v1(msg: &Message, seq: u8, sysid: u8, compid: u8, out: &mut Vec<u8>) -> usize {
    let mut buf = [0u8; MAX_HOT_PAYLOAD];
    let full = msg.payload(&mut buf);
    let full = if msg.msgid() == MSG_ID_SET_ATTITUDE_TARGET { LEN_SET_ATTITUDE_TARGET } else { full };
    let start = out.len();
    out.extend_from_slice(&[STX_V1, full as u8, seq, sysid, compid, msg.msgid() as u8]);
    out.extend_from_slice(&buf[..full]);
    let crc = x25(&[msg.crc_extra()], x25(&out[start + 1..], 0xFFFF));
    out.extend_from_slice(&crc.to_le_bytes());
    out.len() - start
}

// ---------------------------------------------------------------------------------------------------------
// Signature check: mavlink_msgs/signing.py SignatureCheck
// ---------------------------------------------------------------------------------------------------------

pub const EPOCH_2015: f64 = 1420070400.0;
pub const TICKS_PER_S: f64 = 100_000.0;
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Verdict {
    Signed = 0,
    Unsigned = 1,
    BadSignature = 2,
    Replay = 3,
}

impl Verdict {
    /// signing.py's strings: SIGNED, UNSIGNED, BAD_SIGNATURE, REPLAY.
    pub fn as_str(&self) -> &'static str {
        match self {
            Verdict::Signed => "signed",
            Verdict::Unsigned => "unsigned",
            Verdict::BadSignature => "bad signature",
            Verdict::Replay => "replayed",
        }
    }
}

/// signing.py's `now_ticks(wall)` cannot be computed: `wall` is NaN (Python: ValueError) or ±inf (OverflowError).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ClockError {
    NaN,
    Infinite,
}

/// `max(wall - EPOCH_2015, 0.0) * TICKS_PER_S` with Python's `max` (NaN stays NaN): `now_ticks` before `int()`.
fn ticks_float(wall: f64) -> f64 {
    let x = wall - EPOCH_2015;
    (if 0.0 > x { 0.0 } else { x }) * TICKS_PER_S
}

/// signing.py's `now_ticks(wall)`: 10 µs units since 2015 (saturating at u64::MAX).
pub fn now_ticks(wall: f64) -> Result<u64, ClockError> {
    let v = ticks_float(wall);
    if v.is_nan() {
        Err(ClockError::NaN)
    } else if v.is_infinite() {
        Err(ClockError::Infinite)
    } else {
        Ok(v as u64)
    }
}

/// The wall clock as Python's `time.time()`.
pub fn wall_now() -> f64 {
    match std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        Ok(d) => d.as_secs_f64(),
        Err(e) => -e.duration().as_secs_f64(),
    }
}

/// signing.py's `is_signed(raw)`.
pub fn is_signed(raw: &[u8]) -> bool {
    raw.len() > SIGNATURE_LEN + 12 && raw[0] == STX_V2 && raw[2] & IFLAG_SIGNED != 0
}

/// One receiving link's signature state (signing.py `SignatureCheck`): the newest accepted timestamp of each
/// stream (link id, system, component).  A stream's timestamp moves only on a good hash.
#[derive(Clone, Debug)]
pub struct Verifier {
    pub key: Vec<u8>,
    pub streams: HashMap<(u8, u8, u8), u64>,
    /// Indexed by `Verdict as usize`.
    pub counts: [u64; 4],
}

impl Verifier {
    pub fn new(key: &[u8]) -> Self {
        Verifier { key: key.to_vec(), streams: HashMap::new(), counts: [0; 4] }
    }

    /// `SignatureCheck.check(raw, wall)` for one whole frame's bytes; `wall` None is now.  The clock is read only
    /// when a good signature opens a new stream (as in Python, where only then can it raise).
    pub fn check(&mut self, raw: &[u8], wall: Option<f64>) -> Result<Verdict, ClockError> {
        let verdict = if !is_signed(raw) {
            Verdict::Unsigned
        } else {
            let n = raw.len();
            let sig = &raw[n - SIGNATURE_LEN..];
            let link_id = sig[0];
            let mut ts_b = [0u8; 8];
            ts_b[..6].copy_from_slice(&sig[1..7]);
            let ts = u64::from_le_bytes(ts_b);
            let mut h = Sha256::new();
            h.update(&self.key);
            h.update(&raw[..n - 6]);
            if h.finalize()[..6] != sig[7..] {
                Verdict::BadSignature
            } else {
                let stream = (link_id, raw[5], raw[6]);
                match self.streams.get(&stream) {
                    Some(&last) if ts <= last => Verdict::Replay,
                    Some(_) => {
                        self.streams.insert(stream, ts);
                        Verdict::Signed
                    }
                    None => {
                        // Python: ts + NEW_STREAM_WINDOW < int(v), v = max(wall - EPOCH, 0) * 1e5; for integers
                        // n < int(v) <=> n + 1 <= v (v >= 0), exact in f64 since n + 1 < 2^53.
                        let v = ticks_float(wall.unwrap_or_else(wall_now));
                        if v.is_nan() {
                            return Err(ClockError::NaN);
                        }
                        if v.is_infinite() {
                            return Err(ClockError::Infinite);
                        }
                        if ((ts + NEW_STREAM_WINDOW + 1) as f64) <= v {
                            Verdict::Replay
                        } else {
                            self.streams.insert(stream, ts);
                            Verdict::Signed
                        }
                    }
                }
            }
        };
        self.counts[verdict as usize] += 1;
        Ok(verdict)
    }
}

// ---------------------------------------------------------------------------------------------------------
// SHA-256 (FIPS 180-4), small and self-contained
// ---------------------------------------------------------------------------------------------------------

const K256: [u32; 64] = [
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
];

#[derive(Clone)]
pub struct Sha256 {
    state: [u32; 8],
    block: [u8; 64],
    fill: usize,
    total: u64,
}

impl Default for Sha256 {
    fn default() -> Self {
        Self::new()
    }
}

impl Sha256 {
    pub fn new() -> Self {
        Sha256 {
            state: [0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19],
            block: [0; 64],
            fill: 0,
            total: 0,
        }
    }

    /// Compress whole 64-byte blocks (`data.len()` a multiple of 64): SHA-NI on x86-64 CPUs that have it.
    fn compress(state: &mut [u32; 8], data: &[u8]) {
        #[cfg(target_arch = "x86_64")]
        {
            if shani::available() {
                // SAFETY: the CPU has SHA, SSSE3 and SSE4.1 (checked at run time).
                unsafe { shani::compress(state, data) };
                return;
            }
        }
        compress_portable(state, data);
    }

    pub fn update(&mut self, mut data: &[u8]) {
        self.total = self.total.wrapping_add(data.len() as u64);
        if self.fill > 0 {
            let take = (64 - self.fill).min(data.len());
            self.block[self.fill..self.fill + take].copy_from_slice(&data[..take]);
            self.fill += take;
            data = &data[take..];
            if self.fill < 64 {
                return;
            }
            let block = self.block;
            Self::compress(&mut self.state, &block);
            self.fill = 0;
        }
        let whole = data.len() & !63;
        if whole > 0 {
            Self::compress(&mut self.state, &data[..whole]);
            data = &data[whole..];
        }
        self.block[..data.len()].copy_from_slice(data);
        self.fill = data.len();
    }

    pub fn finalize(mut self) -> [u8; 32] {
        let bits = self.total.wrapping_mul(8);
        let mut pad = [0u8; 72];
        pad[0] = 0x80;
        let zeros = if self.fill < 56 { 55 - self.fill } else { 119 - self.fill };
        pad[1 + zeros..9 + zeros].copy_from_slice(&bits.to_be_bytes());
        let total = self.total;
        self.update(&pad[..9 + zeros]);
        self.total = total;
        debug_assert_eq!(self.fill, 0);
        let mut out = [0u8; 32];
        for (i, s) in self.state.iter().enumerate() {
            out[4 * i..4 * i + 4].copy_from_slice(&s.to_be_bytes());
        }
        out
    }

    pub fn digest(data: &[u8]) -> [u8; 32] {
        let mut h = Sha256::new();
        h.update(data);
        h.finalize()
    }
}

/// The FIPS 180-4 compression function, portable.
pub fn compress_portable(state: &mut [u32; 8], data: &[u8]) {
    for block in data.chunks_exact(64) {
        let mut w = [0u32; 64];
        for i in 0..16 {
            w[i] = u32::from_be_bytes([block[4 * i], block[4 * i + 1], block[4 * i + 2], block[4 * i + 3]]);
        }
        for i in 16..64 {
            let s0 = w[i - 15].rotate_right(7) ^ w[i - 15].rotate_right(18) ^ (w[i - 15] >> 3);
            let s1 = w[i - 2].rotate_right(17) ^ w[i - 2].rotate_right(19) ^ (w[i - 2] >> 10);
            w[i] = w[i - 16].wrapping_add(s0).wrapping_add(w[i - 7]).wrapping_add(s1);
        }
        let [mut a, mut b, mut c, mut d, mut e, mut f, mut g, mut h] = *state;
        for i in 0..64 {
            let s1 = e.rotate_right(6) ^ e.rotate_right(11) ^ e.rotate_right(25);
            let ch = (e & f) ^ (!e & g);
            let t1 = h.wrapping_add(s1).wrapping_add(ch).wrapping_add(K256[i]).wrapping_add(w[i]);
            let s0 = a.rotate_right(2) ^ a.rotate_right(13) ^ a.rotate_right(22);
            let maj = (a & b) ^ (a & c) ^ (b & c);
            let t2 = s0.wrapping_add(maj);
            h = g;
            g = f;
            f = e;
            e = d.wrapping_add(t1);
            d = c;
            c = b;
            b = a;
            a = t1.wrapping_add(t2);
        }
        for (s, v) in state.iter_mut().zip([a, b, c, d, e, f, g, h]) {
            *s = s.wrapping_add(v);
        }
    }
}

/// SHA-256 with the x86 SHA extensions (the usual ABEF/CDGH formulation, Intel's SHA-NI white paper).
#[cfg(target_arch = "x86_64")]
pub mod shani {
    use super::K256;
    use std::arch::x86_64::*;

    pub fn available() -> bool {
        std::is_x86_feature_detected!("sha") && std::is_x86_feature_detected!("sse4.1")
            && std::is_x86_feature_detected!("ssse3")
    }

    #[inline(always)]
    unsafe fn k(i: usize) -> __m128i {
        _mm_loadu_si128(K256.as_ptr().add(4 * i) as *const __m128i)
    }

    macro_rules! rounds4 {
        ($abef:ident, $cdgh:ident, $w:expr, $i:expr) => {{
            let t = _mm_add_epi32($w, k($i));
            $cdgh = _mm_sha256rnds2_epu32($cdgh, $abef, t);
            $abef = _mm_sha256rnds2_epu32($abef, $cdgh, _mm_shuffle_epi32(t, 0x0E));
        }};
    }

    macro_rules! sched {
        ($w0:expr, $w1:expr, $w2:expr, $w3:expr) => {
            _mm_sha256msg2_epu32(_mm_add_epi32(_mm_sha256msg1_epu32($w0, $w1), _mm_alignr_epi8($w3, $w2, 4)), $w3)
        };
    }

    /// # Safety
    /// The CPU must have SHA, SSSE3 and SSE4.1 ([`available`]); `data.len()` a multiple of 64.
    #[target_feature(enable = "sha,sse2,ssse3,sse4.1")]
    pub unsafe fn compress(state: &mut [u32; 8], data: &[u8]) {
        let mask = _mm_set_epi64x(0x0C0D_0E0F_0809_0A0B, 0x0405_0607_0001_0203);
        let sp = state.as_mut_ptr() as *mut __m128i;
        let dcba = _mm_loadu_si128(sp);
        let efgh = _mm_shuffle_epi32(_mm_loadu_si128(sp.add(1)), 0x1B);
        let cdab = _mm_shuffle_epi32(dcba, 0xB1);
        let mut abef = _mm_alignr_epi8(cdab, efgh, 8);
        let mut cdgh = _mm_blend_epi16(efgh, cdab, 0xF0);
        for block in data.chunks_exact(64) {
            let (abef0, cdgh0) = (abef, cdgh);
            let p = block.as_ptr() as *const __m128i;
            let mut w0 = _mm_shuffle_epi8(_mm_loadu_si128(p), mask);
            let mut w1 = _mm_shuffle_epi8(_mm_loadu_si128(p.add(1)), mask);
            let mut w2 = _mm_shuffle_epi8(_mm_loadu_si128(p.add(2)), mask);
            let mut w3 = _mm_shuffle_epi8(_mm_loadu_si128(p.add(3)), mask);
            let mut w4;
            rounds4!(abef, cdgh, w0, 0);
            rounds4!(abef, cdgh, w1, 1);
            rounds4!(abef, cdgh, w2, 2);
            rounds4!(abef, cdgh, w3, 3);
            w4 = sched!(w0, w1, w2, w3); rounds4!(abef, cdgh, w4, 4);
            w0 = sched!(w1, w2, w3, w4); rounds4!(abef, cdgh, w0, 5);
            w1 = sched!(w2, w3, w4, w0); rounds4!(abef, cdgh, w1, 6);
            w2 = sched!(w3, w4, w0, w1); rounds4!(abef, cdgh, w2, 7);
            w3 = sched!(w4, w0, w1, w2); rounds4!(abef, cdgh, w3, 8);
            w4 = sched!(w0, w1, w2, w3); rounds4!(abef, cdgh, w4, 9);
            w0 = sched!(w1, w2, w3, w4); rounds4!(abef, cdgh, w0, 10);
            w1 = sched!(w2, w3, w4, w0); rounds4!(abef, cdgh, w1, 11);
            w2 = sched!(w3, w4, w0, w1); rounds4!(abef, cdgh, w2, 12);
            w3 = sched!(w4, w0, w1, w2); rounds4!(abef, cdgh, w3, 13);
            w4 = sched!(w0, w1, w2, w3); rounds4!(abef, cdgh, w4, 14);
            w0 = sched!(w1, w2, w3, w4); rounds4!(abef, cdgh, w0, 15);
            let _ = w0;
            abef = _mm_add_epi32(abef, abef0);
            cdgh = _mm_add_epi32(cdgh, cdgh0);
        }
        let feba = _mm_shuffle_epi32(abef, 0x1B);
        let dchg = _mm_shuffle_epi32(cdgh, 0xB1);
        _mm_storeu_si128(sp, _mm_blend_epi16(feba, dchg, 0xF0));
        _mm_storeu_si128(sp.add(1), _mm_alignr_epi8(dchg, feba, 8));
    }
}

// ---------------------------------------------------------------------------------------------------------
// The dialect's CRC_EXTRA table
// ---------------------------------------------------------------------------------------------------------

// BEGIN GENERATED by tools/gen_crc_table.py from pymavlink 2.4.50 dialects.v20.ardupilotmega: 301 messages
pub const DIALECT_SOURCE: &str = "pymavlink 2.4.50 dialects.v20.ardupilotmega";
pub const DIALECT_CRC_EXTRA: [(u32, u8); 301] = [
    (0, 50), // HEARTBEAT
    (1, 124), // SYS_STATUS
    (2, 137), // SYSTEM_TIME
    (4, 237), // PING
    (5, 217), // CHANGE_OPERATOR_CONTROL
    (6, 104), // CHANGE_OPERATOR_CONTROL_ACK
    (7, 119), // AUTH_KEY
    (11, 89), // SET_MODE
    (20, 214), // PARAM_REQUEST_READ
    (21, 159), // PARAM_REQUEST_LIST
    (22, 220), // PARAM_VALUE
    (23, 168), // PARAM_SET
    (24, 24), // GPS_RAW_INT
    (25, 23), // GPS_STATUS
    (26, 170), // SCALED_IMU
    (27, 144), // RAW_IMU
    (28, 67), // RAW_PRESSURE
    (29, 115), // SCALED_PRESSURE
    (30, 39), // ATTITUDE
    (31, 246), // ATTITUDE_QUATERNION
    (32, 185), // LOCAL_POSITION_NED
    (33, 104), // GLOBAL_POSITION_INT
    (34, 237), // RC_CHANNELS_SCALED
    (35, 244), // RC_CHANNELS_RAW
    (36, 222), // SERVO_OUTPUT_RAW
    (37, 212), // MISSION_REQUEST_PARTIAL_LIST
    (38, 9), // MISSION_WRITE_PARTIAL_LIST
    (39, 254), // MISSION_ITEM
    (40, 230), // MISSION_REQUEST
    (41, 28), // MISSION_SET_CURRENT
    (42, 28), // MISSION_CURRENT
    (43, 132), // MISSION_REQUEST_LIST
    (44, 221), // MISSION_COUNT
    (45, 232), // MISSION_CLEAR_ALL
    (46, 11), // MISSION_ITEM_REACHED
    (47, 153), // MISSION_ACK
    (48, 41), // SET_GPS_GLOBAL_ORIGIN
    (49, 39), // GPS_GLOBAL_ORIGIN
    (50, 78), // PARAM_MAP_RC
    (51, 196), // MISSION_REQUEST_INT
    (54, 15), // SAFETY_SET_ALLOWED_AREA
    (55, 3), // SAFETY_ALLOWED_AREA
    (61, 167), // ATTITUDE_QUATERNION_COV
    (62, 183), // NAV_CONTROLLER_OUTPUT
    (63, 119), // GLOBAL_POSITION_INT_COV
    (64, 191), // LOCAL_POSITION_NED_COV
    (65, 118), // RC_CHANNELS
    (66, 148), // REQUEST_DATA_STREAM
    (67, 21), // DATA_STREAM
    (69, 243), // MANUAL_CONTROL
    (70, 124), // RC_CHANNELS_OVERRIDE
    (73, 38), // MISSION_ITEM_INT
    (74, 20), // VFR_HUD
    (75, 158), // COMMAND_INT
    (76, 152), // COMMAND_LONG
    (77, 143), // COMMAND_ACK
    (81, 106), // MANUAL_SETPOINT
    (82, 49), // SET_ATTITUDE_TARGET
    (83, 22), // ATTITUDE_TARGET
    (84, 143), // SET_POSITION_TARGET_LOCAL_NED
    (85, 140), // POSITION_TARGET_LOCAL_NED
    (86, 5), // SET_POSITION_TARGET_GLOBAL_INT
    (87, 150), // POSITION_TARGET_GLOBAL_INT
    (89, 231), // LOCAL_POSITION_NED_SYSTEM_GLOBAL_OFFSET
    (90, 183), // HIL_STATE
    (91, 63), // HIL_CONTROLS
    (92, 54), // HIL_RC_INPUTS_RAW
    (93, 47), // HIL_ACTUATOR_CONTROLS
    (100, 175), // OPTICAL_FLOW
    (101, 102), // GLOBAL_VISION_POSITION_ESTIMATE
    (102, 158), // VISION_POSITION_ESTIMATE
    (103, 208), // VISION_SPEED_ESTIMATE
    (104, 56), // VICON_POSITION_ESTIMATE
    (105, 93), // HIGHRES_IMU
    (106, 138), // OPTICAL_FLOW_RAD
    (107, 108), // HIL_SENSOR
    (108, 32), // SIM_STATE
    (109, 185), // RADIO_STATUS
    (110, 84), // FILE_TRANSFER_PROTOCOL
    (111, 34), // TIMESYNC
    (112, 174), // CAMERA_TRIGGER
    (113, 124), // HIL_GPS
    (114, 237), // HIL_OPTICAL_FLOW
    (115, 4), // HIL_STATE_QUATERNION
    (116, 76), // SCALED_IMU2
    (117, 128), // LOG_REQUEST_LIST
    (118, 56), // LOG_ENTRY
    (119, 116), // LOG_REQUEST_DATA
    (120, 134), // LOG_DATA
    (121, 237), // LOG_ERASE
    (122, 203), // LOG_REQUEST_END
    (123, 250), // GPS_INJECT_DATA
    (124, 87), // GPS2_RAW
    (125, 203), // POWER_STATUS
    (126, 220), // SERIAL_CONTROL
    (127, 25), // GPS_RTK
    (128, 226), // GPS2_RTK
    (129, 46), // SCALED_IMU3
    (130, 29), // DATA_TRANSMISSION_HANDSHAKE
    (131, 223), // ENCAPSULATED_DATA
    (132, 85), // DISTANCE_SENSOR
    (133, 6), // TERRAIN_REQUEST
    (134, 229), // TERRAIN_DATA
    (135, 203), // TERRAIN_CHECK
    (136, 1), // TERRAIN_REPORT
    (137, 195), // SCALED_PRESSURE2
    (138, 109), // ATT_POS_MOCAP
    (139, 168), // SET_ACTUATOR_CONTROL_TARGET
    (140, 181), // ACTUATOR_CONTROL_TARGET
    (141, 47), // ALTITUDE
    (142, 72), // RESOURCE_REQUEST
    (143, 131), // SCALED_PRESSURE3
    (144, 127), // FOLLOW_TARGET
    (146, 103), // CONTROL_SYSTEM_STATE
    (147, 154), // BATTERY_STATUS
    (148, 178), // AUTOPILOT_VERSION
    (149, 200), // LANDING_TARGET
    (150, 134), // SENSOR_OFFSETS
    (151, 219), // SET_MAG_OFFSETS
    (152, 208), // MEMINFO
    (153, 188), // AP_ADC
    (154, 84), // DIGICAM_CONFIGURE
    (155, 22), // DIGICAM_CONTROL
    (156, 19), // MOUNT_CONFIGURE
    (157, 21), // MOUNT_CONTROL
    (158, 134), // MOUNT_STATUS
    (160, 78), // FENCE_POINT
    (161, 68), // FENCE_FETCH_POINT
    (162, 189), // FENCE_STATUS
    (163, 127), // AHRS
    (164, 154), // SIMSTATE
    (165, 21), // HWSTATUS
    (166, 21), // RADIO
    (167, 144), // LIMITS_STATUS
    (168, 1), // WIND
    (169, 234), // DATA16
    (170, 73), // DATA32
    (171, 181), // DATA64
    (172, 22), // DATA96
    (173, 83), // RANGEFINDER
    (174, 167), // AIRSPEED_AUTOCAL
    (175, 138), // RALLY_POINT
    (176, 234), // RALLY_FETCH_POINT
    (177, 240), // COMPASSMOT_STATUS
    (178, 47), // AHRS2
    (179, 189), // CAMERA_STATUS
    (180, 52), // CAMERA_FEEDBACK
    (181, 174), // BATTERY2
    (182, 229), // AHRS3
    (183, 85), // AUTOPILOT_VERSION_REQUEST
    (184, 159), // REMOTE_LOG_DATA_BLOCK
    (185, 186), // REMOTE_LOG_BLOCK_STATUS
    (186, 72), // LED_CONTROL
    (191, 92), // MAG_CAL_PROGRESS
    (192, 36), // MAG_CAL_REPORT
    (193, 71), // EKF_STATUS_REPORT
    (194, 98), // PID_TUNING
    (195, 120), // DEEPSTALL
    (200, 134), // GIMBAL_REPORT
    (201, 205), // GIMBAL_CONTROL
    (214, 69), // GIMBAL_TORQUE_CMD_REPORT
    (215, 101), // GOPRO_HEARTBEAT
    (216, 50), // GOPRO_GET_REQUEST
    (217, 202), // GOPRO_GET_RESPONSE
    (218, 17), // GOPRO_SET_REQUEST
    (219, 162), // GOPRO_SET_RESPONSE
    (225, 208), // EFI_STATUS
    (226, 207), // RPM
    (230, 163), // ESTIMATOR_STATUS
    (231, 105), // WIND_COV
    (232, 151), // GPS_INPUT
    (233, 35), // GPS_RTCM_DATA
    (234, 150), // HIGH_LATENCY
    (235, 179), // HIGH_LATENCY2
    (241, 90), // VIBRATION
    (242, 104), // HOME_POSITION
    (243, 85), // SET_HOME_POSITION
    (244, 95), // MESSAGE_INTERVAL
    (245, 130), // EXTENDED_SYS_STATE
    (246, 184), // ADSB_VEHICLE
    (247, 81), // COLLISION
    (248, 8), // V2_EXTENSION
    (249, 204), // MEMORY_VECT
    (250, 49), // DEBUG_VECT
    (251, 170), // NAMED_VALUE_FLOAT
    (252, 44), // NAMED_VALUE_INT
    (253, 83), // STATUSTEXT
    (254, 46), // DEBUG
    (256, 71), // SETUP_SIGNING
    (257, 131), // BUTTON_CHANGE
    (258, 187), // PLAY_TUNE
    (259, 92), // CAMERA_INFORMATION
    (260, 146), // CAMERA_SETTINGS
    (261, 179), // STORAGE_INFORMATION
    (262, 12), // CAMERA_CAPTURE_STATUS
    (263, 133), // CAMERA_IMAGE_CAPTURED
    (264, 49), // FLIGHT_INFORMATION
    (265, 26), // MOUNT_ORIENTATION
    (266, 193), // LOGGING_DATA
    (267, 35), // LOGGING_DATA_ACKED
    (268, 14), // LOGGING_ACK
    (269, 109), // VIDEO_STREAM_INFORMATION
    (270, 59), // VIDEO_STREAM_STATUS
    (271, 22), // CAMERA_FOV_STATUS
    (275, 126), // CAMERA_TRACKING_IMAGE_STATUS
    (276, 18), // CAMERA_TRACKING_GEO_STATUS
    (277, 62), // CAMERA_THERMAL_RANGE
    (280, 70), // GIMBAL_MANAGER_INFORMATION
    (281, 48), // GIMBAL_MANAGER_STATUS
    (282, 123), // GIMBAL_MANAGER_SET_ATTITUDE
    (283, 74), // GIMBAL_DEVICE_INFORMATION
    (284, 99), // GIMBAL_DEVICE_SET_ATTITUDE
    (285, 137), // GIMBAL_DEVICE_ATTITUDE_STATUS
    (286, 210), // AUTOPILOT_STATE_FOR_GIMBAL_DEVICE
    (287, 1), // GIMBAL_MANAGER_SET_PITCHYAW
    (288, 20), // GIMBAL_MANAGER_SET_MANUAL_CONTROL
    (295, 234), // AIRSPEED
    (296, 158), // GLOBAL_POSITION_SENSOR
    (299, 19), // WIFI_CONFIG_AP
    (301, 243), // AIS_VESSEL
    (310, 28), // UAVCAN_NODE_STATUS
    (311, 95), // UAVCAN_NODE_INFO
    (320, 243), // PARAM_EXT_REQUEST_READ
    (321, 88), // PARAM_EXT_REQUEST_LIST
    (322, 243), // PARAM_EXT_VALUE
    (323, 78), // PARAM_EXT_SET
    (324, 132), // PARAM_EXT_ACK
    (330, 23), // OBSTACLE_DISTANCE
    (331, 91), // ODOMETRY
    (332, 236), // TRAJECTORY_REPRESENTATION_WAYPOINTS
    (333, 231), // TRAJECTORY_REPRESENTATION_BEZIER
    (335, 225), // ISBD_LINK_STATUS
    (339, 199), // RAW_RPM
    (340, 99), // UTM_GLOBAL_POSITION
    (345, 209), // PARAM_ERROR
    (350, 232), // DEBUG_FLOAT_ARRAY
    (360, 11), // ORBIT_EXECUTION_STATUS
    (370, 75), // SMART_BATTERY_INFO
    (373, 117), // GENERATOR_STATUS
    (375, 251), // ACTUATOR_OUTPUT_STATUS
    (376, 199), // RELAY_STATUS
    (385, 147), // TUNNEL
    (386, 132), // CAN_FRAME
    (387, 4), // CANFD_FRAME
    (388, 8), // CAN_FILTER_MODIFY
    (390, 156), // ONBOARD_COMPUTER_STATUS
    (9000, 113), // WHEEL_DISTANCE
    (9005, 117), // WINCH_STATUS
    (10001, 209), // UAVIONIX_ADSB_OUT_CFG
    (10002, 186), // UAVIONIX_ADSB_OUT_DYNAMIC
    (10003, 4), // UAVIONIX_ADSB_TRANSCEIVER_HEALTH_REPORT
    (10004, 133), // UAVIONIX_ADSB_OUT_CFG_REGISTRATION
    (10005, 103), // UAVIONIX_ADSB_OUT_CFG_FLIGHTID
    (10006, 193), // UAVIONIX_ADSB_GET
    (10007, 71), // UAVIONIX_ADSB_OUT_CONTROL
    (10008, 240), // UAVIONIX_ADSB_OUT_STATUS
    (10151, 195), // LOWEHEISER_GOV_EFI
    (11000, 134), // DEVICE_OP_READ
    (11001, 15), // DEVICE_OP_READ_REPLY
    (11002, 234), // DEVICE_OP_WRITE
    (11003, 64), // DEVICE_OP_WRITE_REPLY
    (11004, 11), // SECURE_COMMAND
    (11005, 93), // SECURE_COMMAND_REPLY
    (11010, 46), // ADAP_TUNING
    (11011, 106), // VISION_POSITION_DELTA
    (11020, 205), // AOA_SSA
    (11030, 144), // ESC_TELEMETRY_1_TO_4
    (11031, 133), // ESC_TELEMETRY_5_TO_8
    (11032, 85), // ESC_TELEMETRY_9_TO_12
    (11033, 195), // OSD_PARAM_CONFIG
    (11034, 79), // OSD_PARAM_CONFIG_REPLY
    (11035, 128), // OSD_PARAM_SHOW_CONFIG
    (11036, 177), // OSD_PARAM_SHOW_CONFIG_REPLY
    (11037, 130), // OBSTACLE_DISTANCE_3D
    (11038, 47), // WATER_DEPTH
    (11039, 142), // MCU_STATUS
    (11040, 132), // ESC_TELEMETRY_13_TO_16
    (11041, 208), // ESC_TELEMETRY_17_TO_20
    (11042, 201), // ESC_TELEMETRY_21_TO_24
    (11043, 193), // ESC_TELEMETRY_25_TO_28
    (11044, 189), // ESC_TELEMETRY_29_TO_32
    (11060, 162), // NAMED_VALUE_STRING
    (12900, 114), // OPEN_DRONE_ID_BASIC_ID
    (12901, 254), // OPEN_DRONE_ID_LOCATION
    (12902, 140), // OPEN_DRONE_ID_AUTHENTICATION
    (12903, 249), // OPEN_DRONE_ID_SELF_ID
    (12904, 77), // OPEN_DRONE_ID_SYSTEM
    (12905, 49), // OPEN_DRONE_ID_OPERATOR_ID
    (12915, 94), // OPEN_DRONE_ID_MESSAGE_PACK
    (12918, 139), // OPEN_DRONE_ID_ARM_STATUS
    (12919, 7), // OPEN_DRONE_ID_SYSTEM_UPDATE
    (12920, 20), // HYGROMETER_SENSOR
    (42000, 227), // ICAROUS_HEARTBEAT
    (42001, 239), // ICAROUS_KINEMATIC_BANDS
    (50001, 246), // CUBEPILOT_RAW_RC
    (50002, 181), // HERELINK_VIDEO_STREAM_INFORMATION
    (50003, 62), // HERELINK_TELEM
    (50004, 240), // CUBEPILOT_FIRMWARE_UPDATE_START
    (50005, 152), // CUBEPILOT_FIRMWARE_UPDATE_RESP
    (52000, 13), // AIRLINK_AUTH
    (52001, 239), // AIRLINK_AUTH_RESPONSE
];
// END GENERATED

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }

    #[test]
    fn sha256_vectors() {
        assert_eq!(hex(&Sha256::digest(b"")), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
        assert_eq!(hex(&Sha256::digest(b"abc")), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
        assert_eq!(hex(&Sha256::digest(b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq")),
                   "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
        let m = vec![b'a'; 1_000_000];
        assert_eq!(hex(&Sha256::digest(&m)), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
        // streaming in odd pieces
        let mut h = Sha256::new();
        for chunk in m.chunks(37) {
            h.update(chunk);
        }
        assert_eq!(hex(&h.finalize()), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
    }

    #[test]
    fn sha256_backends_agree() {
        let mut x = 0x1234_5678_9abc_def0u64;
        let data: Vec<u8> = (0..64 * 97).map(|_| { x ^= x << 13; x ^= x >> 7; x ^= x << 17; x as u8 }).collect();
        let mut a = [1u32, 2, 3, 4, 5, 6, 7, 8];
        let mut b = a;
        compress_portable(&mut a, &data);
        #[cfg(target_arch = "x86_64")]
        {
            if shani::available() {
                unsafe { shani::compress(&mut b, &data) };
                assert_eq!(a, b);
                eprintln!("SHA-NI checked against the portable compression");
            }
        }
        let _ = b;
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(x25(b"123456789", 0xFFFF), 0x6F91); // CRC-16/MCRF4XX check value
        assert_eq!(x25_bitwise(b"123456789", 0xFFFF), 0x6F91);
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let data: Vec<u8> = (0..300).map(|_| { x ^= x << 13; x ^= x >> 7; x ^= x << 17; x as u8 }).collect();
        for a in 0..40 {
            for n in [0, 1, 7, 8, 9, 15, 16, 17, 63, 200] {
                let d = &data[a..a + n];
                let c0 = (a as u16).wrapping_mul(0x9e37);
                assert_eq!(x25(d, c0), x25_bitwise(d, c0));
            }
        }
    }

    #[test]
    fn table_sorted_and_hot_agree() {
        assert!(DIALECT_CRC_EXTRA.windows(2).all(|w| w[0].0 < w[1].0));
        for id in [30u32, 31, 32, 82] {
            let i = DIALECT_CRC_EXTRA.binary_search_by_key(&id, |&(k, _)| k).unwrap();
            assert_eq!(Some(DIALECT_CRC_EXTRA[i].1), hot_crc_extra(id));
        }
    }

    #[test]
    fn roundtrip_and_framing() {
        let m = Message::SetAttitudeTarget(SetAttitudeTarget {
            time_boot_ms: 1234, target_system: 1, target_component: 1, type_mask: 128, q: [0.0; 4],
            body_roll_rate: 0.1, body_pitch_rate: -0.2, body_yaw_rate: 0.0, thrust: 0.5, thrust_body: [0.0; 3],
        });
        let mut out = Vec::new();
        let mut s = Signer::new(&[7u8; 32], 3, 1000);
        encode(&m, 5, 255, 190, None, &mut out);
        let n1 = out.len();
        encode(&m, 6, 255, 190, Some(&mut s), &mut out);
        out.extend_from_slice(&[1, 2, 3]);
        encode_v1(&m, 7, 1, 1, &mut out);
        out.push(STX_V2);
        let items: Vec<_> = frames(&out).collect();
        assert_eq!(items.len(), 5);
        assert_eq!(items[0].1.kind, Kind::Frame);
        assert_eq!(items[1].0, n1);
        assert!(items[1].1.signed);
        assert_eq!(items[2].1.kind, Kind::Garbage);
        assert_eq!(items[3].1.version, 1);
        assert_eq!(items[4].1.kind, Kind::Truncated);
        for (off, h) in &items[..2] {
            let (_, d) = decode(&out[*off..*off + h.len]).unwrap();
            assert_eq!(d, m);
        }
        let mut v = Verifier::new(&[7u8; 32]);
        let (o, h) = items[1];
        let f = &out[o..o + h.len];
        assert_eq!(v.check(f, Some(EPOCH_2015)), Ok(Verdict::Signed));
        assert_eq!(v.check(f, Some(EPOCH_2015)), Ok(Verdict::Replay));
        assert_eq!(Verifier::new(&[8u8; 32]).check(f, None), Ok(Verdict::BadSignature));
        assert_eq!(Verifier::new(&[7u8; 32]).check(f, None), Ok(Verdict::Replay)); // ts 1000: 2015 is long ago
        assert_eq!(v.check(&out[..n1], None), Ok(Verdict::Unsigned));
    }

    #[test]
    fn float_conversions() {
        assert_eq!(f32_to_py(f32::from_bits(0x7f80_0001)).to_bits(), 0x7ff8_0000_2000_0000);
        assert_eq!(py_to_f32(f64::from_bits(0x7ff0_0000_0000_0001)).unwrap().to_bits(), 0x7fc0_0000);
        assert!(py_to_f32(3.5e38).is_err());
        assert_eq!(py_to_f32(f64::INFINITY).unwrap(), f32::INFINITY);
        assert_eq!(py_to_f32(3.4028235e38).unwrap(), f32::MAX);
    }
}
