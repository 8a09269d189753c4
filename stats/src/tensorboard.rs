//! TensorBoard event files, as bytes: what `tf.summary.scalar` writes, minus TensorFlow.
//!
//! An event file is a sequence of TFRecords, each
//!
//! ```text
//! u64 length (LE) · u32 masked_crc32c(length bytes) · data · u32 masked_crc32c(data)
//! ```
//!
//! where `masked_crc32c(x) = ((crc >> 15) | (crc << 17)) + 0xa282ead8` (wrapping) over the
//! CRC-32C (Castagnoli) of x. Each record's data is one `tensorflow.Event` protobuf. The
//! first event carries `file_version = "brain.Event:2"`; every other one here is a scalar:
//!
//! ```text
//! Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
//! Summary { repeated Value value = 1; }
//! Value   { string tag = 1; float simple_value = 2; }
//! ```
//!
//! The protobuf is encoded by hand (these three messages only), so the crate needs no
//! protobuf dependency. [`EventWriter`] builds a file, [`read_events`] parses one back (every
//! CRC checked), for tests and for tools that want to look at an export.
//!
//! ```
//! use stats::tensorboard::{EventWriter, read_events};
//!
//! let mut file = EventWriter::new(1_700_000_000.0);
//! file.scalar("eval/d3t0", 5120, 1_700_000_012.5, 0.75);
//! let events = read_events(file.as_bytes())?;
//! assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
//! assert_eq!(events[1].step, 5120);
//! assert_eq!(events[1].scalars, [("eval/d3t0".to_owned(), 0.75)]);
//! # Ok::<(), stats::tensorboard::DecodeError>(())
//! ```

/// `file_version` of the first event: the format TensorBoard expects.
pub const FILE_VERSION: &str = "brain.Event:2";

/// Protobuf wire types used by the three messages.
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const FIXED32: u8 = 5;

/// An event file being built in memory: the `file_version` event, then scalars in the order
/// they are added.
#[derive(Debug, Clone)]
pub struct EventWriter {
    bytes: Vec<u8>,
}

impl EventWriter {
    /// A file whose first event (the version) is stamped `wall_time` (seconds since the Unix
    /// epoch).
    pub fn new(wall_time: f64) -> Self {
        let mut event = Vec::new();
        put_fixed64(&mut event, 1, wall_time.to_bits());
        put_bytes(&mut event, 3, FILE_VERSION.as_bytes());
        let mut writer = EventWriter { bytes: Vec::new() };
        writer.record(&event);
        writer
    }

    /// Appends the scalar `tag` = `value` at `step`, logged at `wall_time`. TensorBoard
    /// stores scalars as f32, as `simple_value` is.
    pub fn scalar(&mut self, tag: &str, step: u64, wall_time: f64, value: f32) {
        let mut value_msg = Vec::new();
        put_bytes(&mut value_msg, 1, tag.as_bytes());
        put_fixed32(&mut value_msg, 2, value.to_bits());
        let mut summary = Vec::new();
        put_bytes(&mut summary, 1, &value_msg);
        let mut event = Vec::new();
        put_fixed64(&mut event, 1, wall_time.to_bits());
        // int64 on the wire; a step past i64::MAX would read back negative.
        put_varint_field(&mut event, 2, step);
        put_bytes(&mut event, 5, &summary);
        self.record(&event);
    }

    /// The file's bytes so far.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    pub fn into_bytes(self) -> Vec<u8> {
        self.bytes
    }

    /// Takes the bytes added since the last call (for a writer that appends to a file as
    /// it goes).
    pub fn take_bytes(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.bytes)
    }

    fn record(&mut self, data: &[u8]) {
        let len = (data.len() as u64).to_le_bytes();
        self.bytes.extend_from_slice(&len);
        self.bytes
            .extend_from_slice(&masked_crc32c(&len).to_le_bytes());
        self.bytes.extend_from_slice(data);
        self.bytes
            .extend_from_slice(&masked_crc32c(data).to_le_bytes());
    }
}

/// One event as read back: the fields [`EventWriter`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub file_version: Option<String>,
    /// `(tag, simple_value)` of every summary value, in order.
    pub scalars: Vec<(String, f32)>,
}

/// An event file that does not parse; the offset is of the record (framing) or of the field
/// within the record's data (protobuf).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The file ends inside a record.
    #[error("record at byte {offset}: truncated, {needed} bytes needed, {left} left")]
    Truncated {
        offset: usize,
        needed: usize,
        left: usize,
    },
    /// A stored CRC does not match the bytes it covers.
    #[error(
        "record at byte {offset}: the {part} CRC is {stored:#010x}, the bytes give {computed:#010x}"
    )]
    Crc {
        offset: usize,
        /// `length` or `data`.
        part: &'static str,
        stored: u32,
        computed: u32,
    },
    /// The record's data is not a well-formed Event of the fields above.
    #[error("record at byte {offset}: bad protobuf: {reason}")]
    Protobuf { offset: usize, reason: String },
}

/// Every event of an event file, in order, after checking both CRCs of every record.
pub fn read_events(bytes: &[u8]) -> Result<Vec<Event>, DecodeError> {
    let mut events = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        let offset = pos;
        let take = |pos: &mut usize, n: usize| -> Result<&[u8], DecodeError> {
            let left = bytes.len() - *pos;
            if left < n {
                return Err(DecodeError::Truncated {
                    offset,
                    needed: n,
                    left,
                });
            }
            let out = &bytes[*pos..*pos + n];
            *pos += n;
            Ok(out)
        };
        let len_bytes = take(&mut pos, 8)?;
        check_crc(offset, "length", len_bytes, take(&mut pos, 4)?)?;
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        let len = usize::try_from(len).map_err(|_| DecodeError::Truncated {
            offset,
            needed: usize::MAX,
            left: bytes.len() - pos,
        })?;
        let data = take(&mut pos, len)?;
        check_crc(offset, "data", data, take(&mut pos, 4)?)?;
        events.push(decode_event(data).map_err(|reason| DecodeError::Protobuf { offset, reason })?);
    }
    Ok(events)
}

fn check_crc(
    offset: usize,
    part: &'static str,
    covered: &[u8],
    stored: &[u8],
) -> Result<(), DecodeError> {
    let stored = u32::from_le_bytes(stored.try_into().expect("4 bytes"));
    let computed = masked_crc32c(covered);
    if stored == computed {
        Ok(())
    } else {
        Err(DecodeError::Crc {
            offset,
            part,
            stored,
            computed,
        })
    }
}

/// The TFRecord checksum: CRC-32C, rotated right by 15 bits and offset, so that a CRC of
/// data that itself holds CRCs is not trivially zero.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82f63b78, init and final XOR 0xffffffff).
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82f6_3b78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ u32::from(b)) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_key(out: &mut Vec<u8>, field: u32, wire: u8) {
    put_varint(out, (u64::from(field) << 3) | u64::from(wire));
}

fn put_varint_field(out: &mut Vec<u8>, field: u32, v: u64) {
    put_key(out, field, VARINT);
    put_varint(out, v);
}

fn put_fixed64(out: &mut Vec<u8>, field: u32, v: u64) {
    put_key(out, field, FIXED64);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_fixed32(out: &mut Vec<u8>, field: u32, v: u32) {
    put_key(out, field, FIXED32);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_key(out, field, LEN);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// A protobuf field as read: its number and payload.
enum Field<'a> {
    Varint(u64),
    Fixed64(u64),
    Len(&'a [u8]),
    Fixed32(u32),
}

/// Splits a message into its fields (unknown fields included, for the caller to skip).
fn fields(mut msg: &[u8]) -> Result<Vec<(u32, Field<'_>)>, String> {
    fn varint(msg: &mut &[u8]) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&b, rest) = msg.split_first().ok_or("truncated varint")?;
            *msg = rest;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("varint longer than 10 bytes".to_owned())
    }
    fn fixed<'a>(msg: &mut &'a [u8], n: usize) -> Result<&'a [u8], String> {
        if msg.len() < n {
            return Err(format!("{n}-byte field with {} bytes left", msg.len()));
        }
        let (head, rest) = msg.split_at(n);
        *msg = rest;
        Ok(head)
    }
    let mut out = Vec::new();
    while !msg.is_empty() {
        let key = varint(&mut msg)?;
        let number = u32::try_from(key >> 3).map_err(|_| format!("field number {}", key >> 3))?;
        let field = match (key & 7) as u8 {
            VARINT => Field::Varint(varint(&mut msg)?),
            FIXED64 => Field::Fixed64(u64::from_le_bytes(
                fixed(&mut msg, 8)?.try_into().expect("8 bytes"),
            )),
            LEN => {
                let n = usize::try_from(varint(&mut msg)?).map_err(|e| e.to_string())?;
                Field::Len(fixed(&mut msg, n)?)
            }
            FIXED32 => Field::Fixed32(u32::from_le_bytes(
                fixed(&mut msg, 4)?.try_into().expect("4 bytes"),
            )),
            wire => return Err(format!("field {number} has wire type {wire}")),
        };
        out.push((number, field));
    }
    Ok(out)
}

fn decode_event(data: &[u8]) -> Result<Event, String> {
    let mut event = Event {
        wall_time: 0.0,
        step: 0,
        file_version: None,
        scalars: Vec::new(),
    };
    for (number, field) in fields(data)? {
        match (number, field) {
            (1, Field::Fixed64(bits)) => event.wall_time = f64::from_bits(bits),
            (2, Field::Varint(v)) => event.step = v as i64,
            (3, Field::Len(s)) => event.file_version = Some(utf8(s, "file_version")?),
            (5, Field::Len(summary)) => {
                for (number, field) in fields(summary)? {
                    if let (1, Field::Len(value)) = (number, field) {
                        event.scalars.push(decode_value(value)?);
                    }
                }
            }
            (1 | 2 | 3 | 5, _) => return Err(format!("Event field {number} has the wrong type")),
            _ => {}
        }
    }
    Ok(event)
}

fn decode_value(msg: &[u8]) -> Result<(String, f32), String> {
    let (mut tag, mut value) = (None, None);
    for (number, field) in fields(msg)? {
        match (number, field) {
            (1, Field::Len(s)) => tag = Some(utf8(s, "tag")?),
            (2, Field::Fixed32(bits)) => value = Some(f32::from_bits(bits)),
            _ => {}
        }
    }
    match (tag, value) {
        (Some(tag), Some(value)) => Ok((tag, value)),
        _ => Err("a summary value without tag or simple_value".to_owned()),
    }
}

fn utf8(bytes: &[u8], field: &str) -> Result<String, String> {
    String::from_utf8(bytes.to_vec()).map_err(|_| format!("{field} is not UTF-8"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_values() {
        // RFC 3720 B.4 and the catalogue's check value of "123456789".
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62a8_ab43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46dd_794e);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn the_version_record_is_framed_as_tfrecord() {
        // Length 24 (u64 LE), the masked CRC of those 8 bytes, the Event, the data's CRC.
        let file = EventWriter::new(0.0);
        let bytes = file.as_bytes();
        assert_eq!(&bytes[..8], &24u64.to_le_bytes());
        assert_eq!(
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()),
            masked_crc32c(&24u64.to_le_bytes())
        );
        // Event{wall_time: 0.0, file_version: "brain.Event:2"}.
        let mut want = vec![0x09];
        want.extend_from_slice(&[0; 8]);
        want.extend_from_slice(&[0x1a, 13]);
        want.extend_from_slice(b"brain.Event:2");
        assert_eq!(&bytes[12..36], want.as_slice());
        assert_eq!(bytes.len(), 8 + 4 + 24 + 4);
    }

    #[test]
    fn scalars_read_back() {
        let mut file = EventWriter::new(10.0);
        file.scalar("eval/d3t0", 0, 10.5, 0.0);
        file.scalar("train/episode_return", 300, 11.25, -0.125);
        file.scalar("train/fps", 1 << 40, 12.0, 5123.5);
        let events = read_events(file.as_bytes()).unwrap();
        assert_eq!(events.len(), 4);
        assert_eq!(events[0].wall_time, 10.0);
        assert!(events[0].scalars.is_empty());
        assert_eq!(events[1].scalars, [("eval/d3t0".to_owned(), 0.0)]);
        assert_eq!(
            (events[2].step, events[2].wall_time),
            (300, 11.25),
            "{events:?}"
        );
        assert_eq!(events[2].scalars[0].1, -0.125);
        assert_eq!(events[3].step, 1 << 40);
        assert_eq!(events[3].file_version, None);
    }

    #[test]
    fn a_flipped_bit_or_a_cut_is_reported() {
        let mut file = EventWriter::new(1.0);
        file.scalar("x", 1, 2.0, 3.0);
        let good = file.into_bytes();
        let second = 8 + 4 + 24 + 4;
        let mut bad = good.clone();
        bad[second + 20] ^= 1;
        assert!(
            matches!(
                read_events(&bad),
                Err(DecodeError::Crc { offset, part: "data", .. }) if offset == second
            ),
            "{:?}",
            read_events(&bad)
        );
        let mut bad = good.clone();
        bad[second] ^= 1;
        assert!(matches!(
            read_events(&bad),
            Err(DecodeError::Crc { part: "length", .. })
        ));
        let cut = &good[..good.len() - 2];
        let err = read_events(cut).unwrap_err();
        assert!(
            err.to_string()
                .starts_with(&format!("record at byte {second}: truncated")),
            "{err}"
        );
    }
}
