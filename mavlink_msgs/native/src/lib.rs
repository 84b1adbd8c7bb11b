//! `mavlink_msgs._native`: PyO3 glue over `mavlink.rs` (the pure-Rust codec; see its header).
//!
//! Python API (all data arguments are `bytes`):
//!
//! * `peek(data) -> list[(offset, length, kind, msgid, sysid, compid, seq, signed, crc_ok)]`: the datagram's
//!   items as pymavlink's robust parser cuts them; `kind` FRAME / GARBAGE / TRUNCATED / BAD_FLAGS; `crc_ok`
//!   True/False for a FRAME of a dialect id, None otherwise (an id outside the dialect: pymavlink's UNKNOWN_<id>).
//! * `parse(data) -> list[(offset, length, kind, msgid, sysid, compid, seq, signed, crc_ok, fields)]`: `peek`
//!   plus the fields of each good-CRC frame of the four hot ids (else None), in one call.
//! * `decode(data, offset=0) -> (msgid, fields)`: the hot frame at `offset` (CRC checked), ValueError otherwise.
//! * `decode_payload(msgid, payload) -> fields | None`.
//! * `fields` are pymavlink's fields in `fieldnames` order, arrays as tuples:
//!   ATTITUDE (time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed);
//!   ATTITUDE_QUATERNION (time_boot_ms, q1, q2, q3, q4, rollspeed, pitchspeed, yawspeed, repr_offset_q);
//!   LOCAL_POSITION_NED (time_boot_ms, x, y, z, vx, vy, vz);
//!   SET_ATTITUDE_TARGET (time_boot_ms, target_system, target_component, type_mask, q, body_roll_rate,
//!   body_pitch_rate, body_yaw_rate, thrust).
//! * `encode_attitude(seq, sysid, compid, time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed, *,
//!   signer=None, v1=False)`, `encode_attitude_quaternion(seq, sysid, compid, time_boot_ms, q1, q2, q3, q4,
//!   rollspeed, pitchspeed, yawspeed, repr_offset_q=(0, 0, 0, 0), *, signer=None, v1=False)`,
//!   `encode_local_position_ned(seq, sysid, compid, time_boot_ms, x, y, z, vx, vy, vz, *, signer=None, v1=False)`,
//!   `encode_set_attitude_target(seq, sysid, compid, time_boot_ms, target_system, target_component, type_mask, q,
//!   body_roll_rate, body_pitch_rate, body_yaw_rate, thrust, thrust_body=None, *, signer=None, v1=False)`
//!   -> bytes: pymavlink's `pack` byte for byte (a signer's timestamp advances per signed frame).
//! * `Signer(key, link_id=0, timestamp=None)` (None: now, as signing.enable_outgoing), attributes `link_id`,
//!   `timestamp` (read/write), `key`.
//! * `Verifier(key)`: `check(raw, wall=None) -> str` (signing.SignatureCheck.check), `check_frame(data, offset,
//!   length, wall=None)`, `counts` (dict), `streams` (dict), `key`.
//! * `crc_ok(frame, crc_extra)`, `crc_extra(msgid)`, `x25(data, crc=0xFFFF)`, `x25_bitwise(data, crc=0xFFFF)`,
//!   `sha256(data)`, `now_ticks(wall=None)`.
mod mavlink;

use mavlink as mv;
use pyo3::exceptions::{PyOverflowError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyString, PyTuple};
use pyo3::{intern, IntoPyObjectExt};

fn f(x: f32) -> f64 {
    mv::f32_to_py(x)
}

fn fields<'py>(py: Python<'py>, m: &mv::Message) -> PyResult<Bound<'py, PyTuple>> {
    Ok(match m {
        mv::Message::Attitude(a) => {
            (a.time_boot_ms, f(a.roll), f(a.pitch), f(a.yaw), f(a.rollspeed), f(a.pitchspeed), f(a.yawspeed))
                .into_pyobject(py)?
        }
        mv::Message::AttitudeQuaternion(a) => {
            let r = a.repr_offset_q;
            (a.time_boot_ms, f(a.q1), f(a.q2), f(a.q3), f(a.q4), f(a.rollspeed), f(a.pitchspeed), f(a.yawspeed),
             (f(r[0]), f(r[1]), f(r[2]), f(r[3])))
                .into_pyobject(py)?
        }
        mv::Message::LocalPositionNed(a) => {
            (a.time_boot_ms, f(a.x), f(a.y), f(a.z), f(a.vx), f(a.vy), f(a.vz)).into_pyobject(py)?
        }
        mv::Message::SetAttitudeTarget(a) => {
            let q = a.q;
            (a.time_boot_ms, a.target_system, a.target_component, a.type_mask, (f(q[0]), f(q[1]), f(q[2]), f(q[3])),
             f(a.body_roll_rate), f(a.body_pitch_rate), f(a.body_yaw_rate), f(a.thrust))
                .into_pyobject(py)?
        }
    })
}

type PeekRow = (usize, usize, u8, u32, u8, u8, u8, bool, Option<bool>);

fn row(off: usize, h: &mv::Header, crc: Option<bool>) -> PeekRow {
    (off, h.len, h.kind as u8, h.msgid, h.sysid, h.compid, h.seq, h.signed, crc)
}

/// The datagram's items: (offset, length, kind, msgid, sysid, compid, seq, signed, crc_ok).
#[pyfunction]
fn peek(data: &[u8]) -> Vec<PeekRow> {
    mv::frames(data)
        .map(|(off, h)| {
            let crc = mv::frame_crc_verdict(&data[off..off + h.len], &h);
            row(off, &h, crc)
        })
        .collect()
}

/// `peek` plus the decoded fields of every good hot frame: (offset, length, kind, msgid, sysid, compid, seq,
/// signed, crc_ok, fields or None).
#[pyfunction]
fn parse<'py>(py: Python<'py>, data: &[u8]) -> PyResult<Vec<Bound<'py, PyTuple>>> {
    let mut out = Vec::with_capacity(4);
    for (off, h) in mv::frames(data) {
        let frame = &data[off..off + h.len];
        let crc = mv::frame_crc_verdict(frame, &h);
        let flds = if crc == Some(true) {
            match mv::decode_payload(h.msgid, &frame[h.payload_range()]) {
                Some(m) => fields(py, &m)?.into_any(),
                None => py.None().into_bound(py),
            }
        } else {
            py.None().into_bound(py)
        };
        out.push((off, h.len, h.kind as u8, h.msgid, h.sysid, h.compid, h.seq, h.signed, crc, flds)
            .into_pyobject(py)?);
    }
    Ok(out)
}

/// (msgid, fields) of the hot frame at `offset`; ValueError if there is none (or its CRC is bad).
#[pyfunction]
#[pyo3(signature = (data, offset=0))]
fn decode<'py>(py: Python<'py>, data: &[u8], offset: usize) -> PyResult<(u32, Bound<'py, PyTuple>)> {
    let buf = data.get(offset..).ok_or_else(|| PyValueError::new_err("offset beyond the data"))?;
    let (h, m) = mv::decode(buf).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok((h.msgid, fields(py, &m)?))
}

/// The fields of a hot message from its payload (zero-extended if short), None for other ids.
#[pyfunction]
fn decode_payload<'py>(py: Python<'py>, msgid: u32, payload: &[u8]) -> PyResult<Option<Bound<'py, PyTuple>>> {
    mv::decode_payload(msgid, payload).map(|m| fields(py, &m)).transpose()
}

fn f32_of(x: f64) -> PyResult<f32> {
    mv::py_to_f32(x).map_err(|_| PyOverflowError::new_err("float too large to pack with f format"))
}

fn finish<'py>(py: Python<'py>, msg: &mv::Message, seq: u8, sysid: u8, compid: u8, signer: Option<&Bound<'py, Signer>>,
               v1: bool) -> PyResult<Bound<'py, PyBytes>> {
    let mut out = Vec::with_capacity(80);
    if v1 {
        mv::encode_v1(msg, seq, sysid, compid, &mut out);
    } else {
        match signer {
            Some(s) => {
                let mut s = s.borrow_mut();
                mv::encode(msg, seq, sysid, compid, Some(&mut s.0), &mut out);
            }
            None => {
                mv::encode(msg, seq, sysid, compid, None, &mut out);
            }
        }
    }
    Ok(PyBytes::new(py, &out))
}

#[pyfunction]
#[pyo3(signature = (seq, sysid, compid, time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed, *,
                    signer=None, v1=false))]
#[allow(clippy::too_many_arguments)]
fn encode_attitude<'py>(py: Python<'py>, seq: u8, sysid: u8, compid: u8, time_boot_ms: u32, roll: f64, pitch: f64,
                        yaw: f64, rollspeed: f64, pitchspeed: f64, yawspeed: f64,
                        signer: Option<&Bound<'py, Signer>>, v1: bool) -> PyResult<Bound<'py, PyBytes>> {
    let m = mv::Message::Attitude(mv::Attitude {
        time_boot_ms, roll: f32_of(roll)?, pitch: f32_of(pitch)?, yaw: f32_of(yaw)?, rollspeed: f32_of(rollspeed)?,
        pitchspeed: f32_of(pitchspeed)?, yawspeed: f32_of(yawspeed)?,
    });
    finish(py, &m, seq, sysid, compid, signer, v1)
}

#[pyfunction]
#[pyo3(signature = (seq, sysid, compid, time_boot_ms, q1, q2, q3, q4, rollspeed, pitchspeed, yawspeed,
                    repr_offset_q=[0.0; 4], *, signer=None, v1=false))]
#[allow(clippy::too_many_arguments)]
fn encode_attitude_quaternion<'py>(py: Python<'py>, seq: u8, sysid: u8, compid: u8, time_boot_ms: u32, q1: f64,
                                   q2: f64, q3: f64, q4: f64, rollspeed: f64, pitchspeed: f64, yawspeed: f64,
                                   repr_offset_q: [f64; 4], signer: Option<&Bound<'py, Signer>>, v1: bool)
                                   -> PyResult<Bound<'py, PyBytes>> {
    let r = repr_offset_q;
    let m = mv::Message::AttitudeQuaternion(mv::AttitudeQuaternion {
        time_boot_ms, q1: f32_of(q1)?, q2: f32_of(q2)?, q3: f32_of(q3)?, q4: f32_of(q4)?,
        rollspeed: f32_of(rollspeed)?, pitchspeed: f32_of(pitchspeed)?, yawspeed: f32_of(yawspeed)?,
        repr_offset_q: [f32_of(r[0])?, f32_of(r[1])?, f32_of(r[2])?, f32_of(r[3])?],
    });
    finish(py, &m, seq, sysid, compid, signer, v1)
}

#[pyfunction]
#[pyo3(signature = (seq, sysid, compid, time_boot_ms, x, y, z, vx, vy, vz, *, signer=None, v1=false))]
#[allow(clippy::too_many_arguments)]
fn encode_local_position_ned<'py>(py: Python<'py>, seq: u8, sysid: u8, compid: u8, time_boot_ms: u32, x: f64,
                                  y: f64, z: f64, vx: f64, vy: f64, vz: f64, signer: Option<&Bound<'py, Signer>>,
                                  v1: bool) -> PyResult<Bound<'py, PyBytes>> {
    let m = mv::Message::LocalPositionNed(mv::LocalPositionNed {
        time_boot_ms, x: f32_of(x)?, y: f32_of(y)?, z: f32_of(z)?, vx: f32_of(vx)?, vy: f32_of(vy)?, vz: f32_of(vz)?,
    });
    finish(py, &m, seq, sysid, compid, signer, v1)
}

#[pyfunction]
#[pyo3(signature = (seq, sysid, compid, time_boot_ms, target_system, target_component, type_mask, q,
                    body_roll_rate, body_pitch_rate, body_yaw_rate, thrust, thrust_body=None, *, signer=None,
                    v1=false))]
#[allow(clippy::too_many_arguments)]
fn encode_set_attitude_target<'py>(py: Python<'py>, seq: u8, sysid: u8, compid: u8, time_boot_ms: u32,
                                   target_system: u8, target_component: u8, type_mask: u8, q: [f64; 4],
                                   body_roll_rate: f64, body_pitch_rate: f64, body_yaw_rate: f64, thrust: f64,
                                   thrust_body: Option<[f64; 3]>, signer: Option<&Bound<'py, Signer>>, v1: bool)
                                   -> PyResult<Bound<'py, PyBytes>> {
    let tb = match thrust_body {
        Some(t) => [f32_of(t[0])?, f32_of(t[1])?, f32_of(t[2])?],
        None => [0.0; 3],
    };
    let m = mv::Message::SetAttitudeTarget(mv::SetAttitudeTarget {
        time_boot_ms, target_system, target_component, type_mask,
        q: [f32_of(q[0])?, f32_of(q[1])?, f32_of(q[2])?, f32_of(q[3])?],
        body_roll_rate: f32_of(body_roll_rate)?, body_pitch_rate: f32_of(body_pitch_rate)?,
        body_yaw_rate: f32_of(body_yaw_rate)?, thrust: f32_of(thrust)?, thrust_body: tb,
    });
    finish(py, &m, seq, sysid, compid, signer, v1)
}

/// Whether the whole frame at the start of `frame` has a good CRC under `crc_extra`.
#[pyfunction]
fn crc_ok(frame: &[u8], crc_extra: u8) -> bool {
    mv::crc_ok(frame, crc_extra)
}

/// CRC_EXTRA of a message id of the dialect (None outside it).
#[pyfunction]
fn crc_extra(msgid: u32) -> Option<u8> {
    mv::dialect_crc_extra(msgid)
}

#[pyfunction]
#[pyo3(signature = (data, crc=0xFFFF))]
fn x25(data: &[u8], crc: u16) -> u16 {
    mv::x25(data, crc)
}

/// The byte-at-a-time reference CRC (mavlink's checksum.h).
#[pyfunction]
#[pyo3(signature = (data, crc=0xFFFF))]
fn x25_bitwise(data: &[u8], crc: u16) -> u16 {
    mv::x25_bitwise(data, crc)
}

#[pyfunction]
fn sha256<'py>(py: Python<'py>, data: &[u8]) -> Bound<'py, PyBytes> {
    PyBytes::new(py, &mv::Sha256::digest(data))
}

fn clock_err(e: mv::ClockError) -> PyErr {
    match e {
        mv::ClockError::NaN => PyValueError::new_err("cannot convert float NaN to integer"),
        mv::ClockError::Infinite => PyOverflowError::new_err("cannot convert float infinity to integer"),
    }
}

/// signing.now_ticks(wall): 10 µs units since 2015.
#[pyfunction]
#[pyo3(signature = (wall=None))]
fn now_ticks(wall: Option<f64>) -> PyResult<u64> {
    mv::now_ticks(wall.unwrap_or_else(mv::wall_now)).map_err(clock_err)
}

/// Outgoing signing state (pymavlink's MAVLinkSigning with sign_outgoing).
#[pyclass(module = "mavlink_msgs._native")]
struct Signer(mv::Signer);

#[pymethods]
impl Signer {
    #[new]
    #[pyo3(signature = (key, link_id=0, timestamp=None))]
    fn new(key: &[u8], link_id: u8, timestamp: Option<u64>) -> PyResult<Self> {
        let ts = match timestamp {
            Some(t) => t,
            None => mv::now_ticks(mv::wall_now()).map_err(clock_err)?,
        };
        Ok(Signer(mv::Signer::new(key, link_id, ts)))
    }

    #[getter]
    fn key<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.0.key)
    }

    #[getter]
    fn get_link_id(&self) -> u8 {
        self.0.link_id
    }

    #[setter]
    fn set_link_id(&mut self, v: u8) {
        self.0.link_id = v;
    }

    #[getter]
    fn get_timestamp(&self) -> u64 {
        self.0.timestamp
    }

    #[setter]
    fn set_timestamp(&mut self, v: u64) {
        self.0.timestamp = v;
    }
}

/// One receiving link's signature state (mavlink_msgs.signing.SignatureCheck).
#[pyclass(module = "mavlink_msgs._native")]
struct Verifier(mv::Verifier);

fn verdict_str<'py>(py: Python<'py>, v: mv::Verdict) -> Bound<'py, PyString> {
    match v {
        mv::Verdict::Signed => intern!(py, "signed").clone(),
        mv::Verdict::Unsigned => intern!(py, "unsigned").clone(),
        mv::Verdict::BadSignature => intern!(py, "bad signature").clone(),
        mv::Verdict::Replay => intern!(py, "replayed").clone(),
    }
}

#[pymethods]
impl Verifier {
    #[new]
    fn new(key: &[u8]) -> Self {
        Verifier(mv::Verifier::new(key))
    }

    /// SIGNED, UNSIGNED, BAD_SIGNATURE or REPLAY for one whole frame's bytes (`wall`: time.time() if None).
    #[pyo3(signature = (raw, wall=None))]
    fn check<'py>(&mut self, py: Python<'py>, raw: &[u8], wall: Option<f64>) -> PyResult<Bound<'py, PyString>> {
        Ok(verdict_str(py, self.0.check(raw, wall).map_err(clock_err)?))
    }

    /// `check(data[offset:offset + length], wall)` without the slice.
    #[pyo3(signature = (data, offset, length, wall=None))]
    fn check_frame<'py>(&mut self, py: Python<'py>, data: &[u8], offset: usize, length: usize, wall: Option<f64>)
                        -> PyResult<Bound<'py, PyString>> {
        let raw = data.get(offset..offset.saturating_add(length))
            .ok_or_else(|| PyValueError::new_err("frame beyond the data"))?;
        Ok(verdict_str(py, self.0.check(raw, wall).map_err(clock_err)?))
    }

    #[getter]
    fn key<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.0.key)
    }

    /// {SIGNED: n, UNSIGNED: n, BAD_SIGNATURE: n, REPLAY: n}, as SignatureCheck.counts.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for v in [mv::Verdict::Signed, mv::Verdict::Unsigned, mv::Verdict::BadSignature, mv::Verdict::Replay] {
            d.set_item(verdict_str(py, v), self.0.counts[v as usize])?;
        }
        Ok(d)
    }

    /// {(link_id, sysid, compid): newest accepted timestamp}, as SignatureCheck.streams.
    #[getter]
    fn streams<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in &self.0.streams {
            d.set_item(k.into_py_any(py)?, v)?;
        }
        Ok(d)
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(peek, m)?)?;
    m.add_function(wrap_pyfunction!(parse, m)?)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_payload, m)?)?;
    m.add_function(wrap_pyfunction!(encode_attitude, m)?)?;
    m.add_function(wrap_pyfunction!(encode_attitude_quaternion, m)?)?;
    m.add_function(wrap_pyfunction!(encode_local_position_ned, m)?)?;
    m.add_function(wrap_pyfunction!(encode_set_attitude_target, m)?)?;
    m.add_function(wrap_pyfunction!(crc_ok, m)?)?;
    m.add_function(wrap_pyfunction!(crc_extra, m)?)?;
    m.add_function(wrap_pyfunction!(x25, m)?)?;
    m.add_function(wrap_pyfunction!(x25_bitwise, m)?)?;
    m.add_function(wrap_pyfunction!(sha256, m)?)?;
    m.add_function(wrap_pyfunction!(now_ticks, m)?)?;
    m.add_class::<Signer>()?;
    m.add_class::<Verifier>()?;
    m.add("FRAME", mv::Kind::Frame as u8)?;
    m.add("GARBAGE", mv::Kind::Garbage as u8)?;
    m.add("TRUNCATED", mv::Kind::Truncated as u8)?;
    m.add("BAD_FLAGS", mv::Kind::BadFlags as u8)?;
    m.add("SIGNED", mv::Verdict::Signed.as_str())?;
    m.add("UNSIGNED", mv::Verdict::Unsigned.as_str())?;
    m.add("BAD_SIGNATURE", mv::Verdict::BadSignature.as_str())?;
    m.add("REPLAY", mv::Verdict::Replay.as_str())?;
    m.add("DIALECT", mv::DIALECT_SOURCE)?;
    m.add("DIALECT_MESSAGES", mv::DIALECT_CRC_EXTRA.len())?;
    m.add("HOT_IDS", (mv::MSG_ID_ATTITUDE, mv::MSG_ID_ATTITUDE_QUATERNION, mv::MSG_ID_LOCAL_POSITION_NED,
                      mv::MSG_ID_SET_ATTITUDE_TARGET))?;
    Ok(())
}
