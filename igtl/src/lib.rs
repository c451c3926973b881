//! OpenIGTLink, the IGT community's network protocol, as sonocal speaks it: written here
//! from the protocol specification (openigtlink/OpenIGTLink `Documents/Protocol/`,
//! protocol version 3): the 58-byte header (big-endian), header version 1 (protocol 1–2)
//! and 2 (protocol 3: a 12-byte extended header, metadata after the content, a message
//! id), the body's 64-bit CRC (ECMA-182), and the contents sonocal needs — IMAGE,
//! TRANSFORM, STATUS, STRING. Any other type is carried as bytes and can be skipped by
//! its size. No allocation per message beyond the body; no async runtime: a blocking
//! [`Reader`] over any `Read` with a body-size limit checked before allocating.
//!
//! Uses the standard library only (no sonocal type): the engine's bridge
//! (`sonocal::live::stream`) and the tests use it.
//!
//! Conventions (the specification's): every number big-endian (an IMAGE's pixels in the
//! endianness its header states); names NUL-padded ASCII; a timestamp is seconds since
//! 1970 in the high 32 bits and a binary fraction of a second in the low 32.

pub mod content;
mod crc;
mod reader;

pub use content::{Image, ScalarType, Status, StringMsg, Transform};
pub use crc::crc64;
pub use reader::Reader;

/// The header every message starts with.
pub const HEADER_SIZE: usize = 58;
/// Header version 2's extended header at the start of the body.
pub const EXT_HEADER_SIZE: usize = 12;

/// What went wrong reading or decoding a message.
#[derive(Debug)]
pub enum Error {
    /// The stream or a slice ended inside `what`.
    Truncated {
        what: &'static str,
        need: usize,
        have: usize,
    },
    /// A header announces a body larger than the reader accepts (checked before any
    /// allocation).
    TooLarge { body_size: u64, limit: u64 },
    /// The body's CRC is not the header's (the body was read: the stream is still in
    /// step and the next message can be read).
    Crc {
        type_name: String,
        device_name: String,
        header: u64,
        body: u64,
    },
    /// A field that cannot be what it says.
    Malformed(String),
    /// The transport failed.
    Io(std::io::Error),
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Error::Truncated { what, need, have } => {
                write!(f, "{what}: {need} bytes needed, {have} there")
            }
            Error::TooLarge { body_size, limit } => write!(
                f,
                "a body of {body_size} bytes announced; at most {limit} are read"
            ),
            Error::Crc {
                type_name,
                device_name,
                header,
                body,
            } => write!(
                f,
                "{type_name} from {device_name:?}: body CRC {body:#018x}, header says {header:#018x}"
            ),
            Error::Malformed(m) => f.write_str(m),
            Error::Io(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for Error {}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e)
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A NUL-padded ASCII name of `N` bytes (a type name: 12; a device name: 20).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Name<const N: usize>(pub [u8; N]);

impl<const N: usize> Name<N> {
    /// `s` padded with NULs; an error when it is longer than `N` bytes or not ASCII.
    pub fn new(s: &str) -> Result<Self> {
        if s.len() > N || !s.is_ascii() {
            return Err(Error::Malformed(format!(
                "{s:?}: a name is at most {N} ASCII characters"
            )));
        }
        let mut b = [0u8; N];
        b[..s.len()].copy_from_slice(s.as_bytes());
        Ok(Name(b))
    }

    /// Up to the first NUL (bytes that are not UTF-8 shown replaced).
    pub fn as_str(&self) -> std::borrow::Cow<'_, str> {
        let end = self.0.iter().position(|&b| b == 0).unwrap_or(N);
        String::from_utf8_lossy(&self.0[..end])
    }
}

impl<const N: usize> std::fmt::Debug for Name<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// The 58-byte header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// 1 (protocol 1–2) or 2 (protocol 3: the body starts with an extended header).
    pub version: u16,
    pub type_name: Name<12>,
    pub device_name: Name<20>,
    /// Seconds since 1970 (high 32 bits) and a fraction of a second (low 32).
    pub timestamp: u64,
    pub body_size: u64,
    pub crc: u64,
}

fn be16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}

fn be32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn be64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_be_bytes(a)
}

impl Header {
    pub fn decode(b: &[u8; HEADER_SIZE]) -> Header {
        let mut type_name = [0u8; 12];
        type_name.copy_from_slice(&b[2..14]);
        let mut device_name = [0u8; 20];
        device_name.copy_from_slice(&b[14..34]);
        Header {
            version: be16(b, 0),
            type_name: Name(type_name),
            device_name: Name(device_name),
            timestamp: be64(b, 34),
            body_size: be64(b, 42),
            crc: be64(b, 50),
        }
    }

    pub fn encode(&self) -> [u8; HEADER_SIZE] {
        let mut b = [0u8; HEADER_SIZE];
        b[0..2].copy_from_slice(&self.version.to_be_bytes());
        b[2..14].copy_from_slice(&self.type_name.0);
        b[14..34].copy_from_slice(&self.device_name.0);
        b[34..42].copy_from_slice(&self.timestamp.to_be_bytes());
        b[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        b[50..58].copy_from_slice(&self.crc.to_be_bytes());
        b
    }

    /// The timestamp in seconds since 1970.
    pub fn timestamp_s(&self) -> f64 {
        timestamp_secs(self.timestamp)
    }

    /// The timestamp in nanoseconds since 1970, exact.
    pub fn timestamp_ns(&self) -> u64 {
        timestamp_nanos(self.timestamp)
    }
}

/// Nanoseconds as a fraction of a second in 2⁻³² units, bit by bit as the protocol's
/// reference library converts them (OpenIGTLink `igtl_util.c`, `igtl_nanosec_to_frac`:
/// each bit worth half the previous one rounded up, from 0.5 s down). Not the exact
/// scaling — it differs by up to ~9 ns — but what every C++ server (PlusServer) sends, and
/// [`frac_to_nanosec`] gives its nanoseconds back exactly.
pub fn nanosec_to_frac(mut ns: u32) -> u32 {
    let (mut base, mut mask, mut r) = (1_000_000_000u32, 0x8000_0000u32, 0u32);
    while mask != 0 {
        base = (base + 1) >> 1;
        if ns >= base {
            r |= mask;
            ns -= base;
        }
        mask >>= 1;
    }
    r
}

/// The inverse of [`nanosec_to_frac`] (`igtl_frac_to_nanosec`): the sum of each set bit's
/// worth. A fraction written by exact scaling may come to a little over 10⁹.
pub fn frac_to_nanosec(frac: u32) -> u32 {
    let (mut base, mut mask, mut r) = (1_000_000_000u32, 0x8000_0000u32, 0u32);
    while mask != 0 {
        base = (base + 1) >> 1;
        if frac & mask != 0 {
            r += base;
        }
        mask >>= 1;
    }
    r
}

/// A header timestamp as nanoseconds since 1970 (the fraction read as the reference library
/// reads it), exact: a PlusServer's nanoseconds come back as it had them.
pub fn timestamp_nanos(t: u64) -> u64 {
    (t >> 32) * 1_000_000_000 + frac_to_nanosec((t & 0xFFFF_FFFF) as u32) as u64
}

/// A header timestamp as seconds (of f64 precision: ~0.2 µs at today's dates; see
/// [`timestamp_nanos`] for the exact value).
pub fn timestamp_secs(t: u64) -> f64 {
    (t >> 32) as f64 + frac_to_nanosec((t & 0xFFFF_FFFF) as u32) as f64 * 1e-9
}

/// Nanoseconds since 1970 (up to 2³² s) as a header timestamp, the fraction as the
/// reference library writes it.
pub fn timestamp_from_nanos(ns: u64) -> u64 {
    let secs = (ns / 1_000_000_000).min(u32::MAX as u64);
    let frac = nanosec_to_frac((ns - secs * 1_000_000_000).min(999_999_999) as u32);
    (secs << 32) | frac as u64
}

/// Seconds (0 to 2³²) as a header timestamp: rounded to the nanosecond, then as
/// [`timestamp_from_nanos`].
pub fn timestamp_from_secs(s: f64) -> u64 {
    if !(s.is_finite() && s > 0.0) {
        return 0;
    }
    let whole = s.floor().min(u32::MAX as f64);
    let ns = ((s - whole) * 1e9).round().min(999_999_999.0) as u64;
    timestamp_from_nanos(whole as u64 * 1_000_000_000 + ns)
}

/// Header version 2's extended header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExtHeader {
    /// Its own size (12; a larger value leaves room the reader skips).
    pub ext_header_size: u16,
    /// The metadata header's size: 2 + 8 per entry.
    pub meta_header_size: u16,
    /// The metadata's keys and values.
    pub meta_size: u32,
    pub msg_id: u32,
}

impl ExtHeader {
    /// The extended header at the start of a version-2 body (its size at least 12).
    pub fn decode(body: &[u8]) -> Result<ExtHeader> {
        need("extended header", body.len(), EXT_HEADER_SIZE)?;
        let ext = ExtHeader {
            ext_header_size: be16(body, 0),
            meta_header_size: be16(body, 2),
            meta_size: be32(body, 4),
            msg_id: be32(body, 8),
        };
        if (ext.ext_header_size as usize) < EXT_HEADER_SIZE {
            return Err(Error::Malformed(format!(
                "extended header size {}: at least {EXT_HEADER_SIZE}",
                ext.ext_header_size
            )));
        }
        Ok(ext)
    }

    /// The metadata's bytes at the end of the body: its header and its entries.
    pub fn meta_len(&self) -> usize {
        self.meta_header_size as usize + self.meta_size as usize
    }
}

/// The metadata entries of `meta` (the body's last [`ExtHeader::meta_len`] bytes).
pub fn parse_metadata<'a>(ext: &ExtHeader, meta: &'a [u8]) -> Result<Vec<Meta<'a>>> {
    let mut metadata = Vec::new();
    need("metadata", meta.len(), ext.meta_len())?;
    if ext.meta_header_size > 0 {
        need("metadata header", meta.len(), 2)?;
        let count = be16(meta, 0) as usize;
        if 2 + 8 * count != ext.meta_header_size as usize {
            return Err(Error::Malformed(format!(
                "metadata header of {} bytes for {count} entries (2 + 8 each)",
                ext.meta_header_size
            )));
        }
        let mut at = ext.meta_header_size as usize;
        for i in 0..count {
            let h = 2 + 8 * i;
            let (k, enc, v) = (
                be16(meta, h) as usize,
                be16(meta, h + 2),
                be32(meta, h + 4) as usize,
            );
            need("metadata", meta.len(), at + k + v)?;
            metadata.push(Meta {
                key: &meta[at..at + k],
                encoding: enc,
                value: &meta[at + k..at + k + v],
            });
            at += k + v;
        }
        if at != meta.len() {
            return Err(Error::Malformed(format!(
                "metadata of {} bytes, its entries use {}",
                meta.len() - ext.meta_header_size as usize,
                at - ext.meta_header_size as usize
            )));
        }
    } else if ext.meta_size != 0 {
        return Err(Error::Malformed(
            "metadata without a metadata header".into(),
        ));
    }
    Ok(metadata)
}

/// The value of metadata entry `key`, when it is there and text.
pub fn meta_value<'a>(metadata: &[Meta<'a>], key: &str) -> Option<&'a str> {
    metadata
        .iter()
        .find(|m| m.key == key.as_bytes())
        .and_then(|m| std::str::from_utf8(m.value).ok())
}

/// One metadata entry: key, value's character encoding (IANA MIBenum: 3 ASCII, 106
/// UTF-8) and value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Meta<'a> {
    pub key: &'a [u8],
    pub encoding: u16,
    pub value: &'a [u8],
}

/// A body split into its parts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Body<'a> {
    pub ext: Option<ExtHeader>,
    /// The message's content (what its type defines).
    pub content: &'a [u8],
    pub metadata: Vec<Meta<'a>>,
}

fn need(what: &'static str, have: usize, n: usize) -> Result<()> {
    if have < n {
        Err(Error::Truncated {
            what,
            need: n,
            have,
        })
    } else {
        Ok(())
    }
}

/// Splits a body by its header's version: version 1 is all content; version 2 starts
/// with the extended header and ends with the metadata.
pub fn split_body<'a>(header: &Header, body: &'a [u8]) -> Result<Body<'a>> {
    if header.version < 2 {
        return Ok(Body {
            ext: None,
            content: body,
            metadata: Vec::new(),
        });
    }
    let ext = ExtHeader::decode(body)?;
    let start = ext.ext_header_size as usize;
    let meta_len = ext.meta_len();
    need("extended header and metadata", body.len(), start + meta_len)?;
    let content_end = body.len() - meta_len;
    let content = &body[start..content_end];
    let metadata = parse_metadata(&ext, &body[content_end..])?;
    Ok(Body {
        ext: Some(ext),
        content,
        metadata,
    })
}

/// How a message is written: header version, type, device, timestamp, and for
/// version 2 the message id and metadata.
#[derive(Debug, Clone, Copy)]
pub struct Envelope<'a> {
    pub version: u16,
    pub type_name: Name<12>,
    pub device_name: Name<20>,
    pub timestamp: u64,
    pub msg_id: u32,
    /// Version 2's metadata: `None` writes no metadata header (sizes 0), `Some(&[])` a
    /// header of no entries (2 bytes, as pyigtl writes it).
    pub metadata: Option<&'a [Meta<'a>]>,
}

/// Appends a whole message to `out`: the header, then (version 2) the extended header,
/// the content `content` writes, then the metadata; the body size and CRC filled in.
pub fn encode_message(
    out: &mut Vec<u8>,
    env: &Envelope<'_>,
    content: impl FnOnce(&mut Vec<u8>),
) -> Result<()> {
    let start = out.len();
    out.extend_from_slice(&[0u8; HEADER_SIZE]);
    let body_start = out.len();
    let v2 = env.version >= 2;
    let metadata = env.metadata.unwrap_or(&[]);
    if v2 {
        let meta_header = if env.metadata.is_none() {
            0
        } else {
            2 + 8 * metadata.len()
        };
        let meta_size: usize = metadata.iter().map(|m| m.key.len() + m.value.len()).sum();
        let too_many = || Error::Malformed("metadata too large for its header fields".into());
        out.extend_from_slice(&(EXT_HEADER_SIZE as u16).to_be_bytes());
        out.extend_from_slice(
            &u16::try_from(meta_header)
                .map_err(|_| too_many())?
                .to_be_bytes(),
        );
        out.extend_from_slice(
            &u32::try_from(meta_size)
                .map_err(|_| too_many())?
                .to_be_bytes(),
        );
        out.extend_from_slice(&env.msg_id.to_be_bytes());
    } else if !metadata.is_empty() {
        return Err(Error::Malformed("metadata needs header version 2".into()));
    }
    content(out);
    if v2 && env.metadata.is_some() {
        out.extend_from_slice(&(metadata.len() as u16).to_be_bytes());
        for m in metadata {
            let k = u16::try_from(m.key.len())
                .map_err(|_| Error::Malformed("metadata key longer than 65535 bytes".into()))?;
            out.extend_from_slice(&k.to_be_bytes());
            out.extend_from_slice(&m.encoding.to_be_bytes());
            out.extend_from_slice(&(m.value.len() as u32).to_be_bytes());
        }
        for m in metadata {
            out.extend_from_slice(m.key);
            out.extend_from_slice(m.value);
        }
    }
    let body = &out[body_start..];
    let header = Header {
        version: env.version,
        type_name: env.type_name,
        device_name: env.device_name,
        timestamp: env.timestamp,
        body_size: body.len() as u64,
        crc: crc64(body, 0),
    };
    out[start..body_start].copy_from_slice(&header.encode());
    Ok(())
}

#[cfg(test)]
#[allow(clippy::expect_used)]
mod tests {
    use super::*;

    /// The reference library's fraction: nanoseconds come back exactly, and the values
    /// are its (a few checked by hand against `igtl_nanosec_to_frac`'s halving bases).
    #[test]
    fn timestamp_fractions_are_the_reference_librarys() {
        assert_eq!(nanosec_to_frac(500_000_000), 0x8000_0000);
        assert_eq!(nanosec_to_frac(250_000_000), 0x4000_0000);
        assert_eq!(nanosec_to_frac(999_999_999), 4_294_967_256);
        assert_eq!(frac_to_nanosec(0xFFFF_FFFF), 1_000_000_010);
        let mut x = 12345u64;
        for _ in 0..100_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let ns = ((x >> 33) % 1_000_000_000) as u32;
            assert_eq!(frac_to_nanosec(nanosec_to_frac(ns)), ns);
        }
        let t = 1_700_000_000 * 1_000_000_000 + 123_456_789;
        assert_eq!(timestamp_nanos(timestamp_from_nanos(t)), t);
    }

    #[test]
    fn header_round_trips_and_timestamps_convert() {
        let h = Header {
            version: 2,
            type_name: Name::new("TRANSFORM").unwrap_or(Name([0; 12])),
            device_name: Name::new("ProbeToTracker").unwrap_or(Name([0; 20])),
            timestamp: timestamp_from_secs(1_700_000_000.25),
            body_size: 48,
            crc: 7,
        };
        assert_eq!(Header::decode(&h.encode()), h);
        assert_eq!(h.timestamp_s(), 1_700_000_000.25);
        assert_eq!(h.device_name.as_str(), "ProbeToTracker");
        assert!(Name::<12>::new("THIRTEEN_CHAR").is_err());
    }

    #[test]
    fn version_2_body_splits_into_its_parts() {
        let meta = [
            Meta {
                key: b"phase",
                encoding: 3,
                value: b"12",
            },
            Meta {
                key: b"cycle",
                encoding: 3,
                value: b"1",
            },
        ];
        let env = Envelope {
            version: 2,
            type_name: Name::new("STRING").unwrap_or(Name([0; 12])),
            device_name: Name::new("d").unwrap_or(Name([0; 20])),
            timestamp: 1,
            msg_id: 9,
            metadata: Some(&meta),
        };
        let mut out = Vec::new();
        assert!(encode_message(&mut out, &env, |o| o.extend_from_slice(b"hello")).is_ok());
        let mut hb = [0u8; HEADER_SIZE];
        hb.copy_from_slice(&out[..HEADER_SIZE]);
        let h = Header::decode(&hb);
        assert_eq!(h.body_size as usize, out.len() - HEADER_SIZE);
        assert_eq!(h.crc, crc64(&out[HEADER_SIZE..], 0));
        let body = split_body(&h, &out[HEADER_SIZE..]).expect("splits");
        assert_eq!(body.content, b"hello");
        assert_eq!(body.metadata, meta);
        assert_eq!(body.ext.map(|e| e.msg_id), Some(9));
        // A metadata size that runs past the body is refused, not read.
        let mut bad = out[HEADER_SIZE..].to_vec();
        bad[4..8].copy_from_slice(&1000u32.to_be_bytes());
        assert!(matches!(split_body(&h, &bad), Err(Error::Truncated { .. })));
    }
}
