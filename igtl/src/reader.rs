//! A blocking reader of messages from any byte stream (a TCP socket).

use std::io::Read;

use crate::{crc64, Error, Header, Result, HEADER_SIZE};

/// Reads messages one at a time: [`Reader::next_header`], then one of [`Reader::body`]
/// (into the reader's buffer, reused), [`Reader::body_head`] + [`Reader::body_rest_into`]
/// (the rest straight into the caller's memory: a shared-memory sample) or
/// [`Reader::skip_body`]; a body left unread is skipped by the next `next_header`. A body larger
/// than the limit is refused before anything is allocated for it.
#[derive(Debug)]
pub struct Reader<R> {
    inner: R,
    limit: u64,
    buf: Vec<u8>,
    pending: Option<Header>,
    /// A body begun with `body_head`: its header, bytes left, CRC so far.
    rest: Option<(Header, u64, u64)>,
}

impl<R: Read> Reader<R> {
    /// `limit`: the largest body read, bytes.
    pub fn new(inner: R, limit: u64) -> Self {
        Reader {
            inner,
            limit,
            buf: Vec::new(),
            pending: None,
            rest: None,
        }
    }

    pub fn get_ref(&self) -> &R {
        &self.inner
    }

    /// The next message's header; `None` at a clean end of stream (between messages).
    /// A body announced larger than the limit is [`Error::TooLarge`] (the stream cannot
    /// be resynchronised: the caller drops the connection).
    pub fn next_header(&mut self) -> Result<Option<Header>> {
        if let Some(h) = self.pending.take() {
            // The previous body was not consumed: skip it to stay in step.
            self.skip(h.body_size)?;
        }
        if let Some((_, left, _)) = self.rest.take() {
            self.skip(left)?;
        }
        let mut b = [0u8; HEADER_SIZE];
        let mut got = 0;
        while got < HEADER_SIZE {
            match self.inner.read(&mut b[got..]) {
                Ok(0) if got == 0 => return Ok(None),
                Ok(0) => {
                    return Err(Error::Truncated {
                        what: "header",
                        need: HEADER_SIZE,
                        have: got,
                    })
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        let h = Header::decode(&b);
        if h.body_size > self.limit {
            return Err(Error::TooLarge {
                body_size: h.body_size,
                limit: self.limit,
            });
        }
        self.pending = Some(h);
        Ok(Some(h))
    }

    fn take_pending(&mut self) -> Result<Header> {
        self.pending
            .take()
            .ok_or_else(|| Error::Malformed("no message header read before its body".into()))
    }

    fn check(h: &Header, crc: u64) -> Result<()> {
        if crc == h.crc {
            Ok(())
        } else {
            Err(Error::Crc {
                type_name: h.type_name.as_str().into_owned(),
                device_name: h.device_name.as_str().into_owned(),
                header: h.crc,
                body: crc,
            })
        }
    }

    /// The whole body of the message whose header was just read, CRC checked, in the
    /// reader's buffer (grown only when a body is larger than any before).
    pub fn body(&mut self) -> Result<&[u8]> {
        let h = self.take_pending()?;
        let n = h.body_size as usize;
        if self.buf.len() < n {
            self.buf.resize(n, 0);
        }
        read_exact(&mut self.inner, &mut self.buf[..n], "body")?;
        Self::check(&h, crc64(&self.buf[..n], 0))?;
        Ok(&self.buf[..n])
    }

    /// The body's first `head` bytes (into the reader's buffer): for an IMAGE, the
    /// extended and image headers, to decide where the pixels go; then
    /// [`Reader::body_rest_into`] reads the rest straight into that memory (a shared-memory
    /// sample: no copy), the CRC checked over both parts.
    pub fn body_head(&mut self, head: usize) -> Result<&[u8]> {
        let h = self.take_pending()?;
        let n = h.body_size as usize;
        if head > n {
            self.skip(n as u64)?;
            return Err(Error::Malformed(format!(
                "{} body of {n} bytes: its headers alone take {head}",
                h.type_name.as_str()
            )));
        }
        if self.buf.len() < head {
            self.buf.resize(head, 0);
        }
        read_exact(&mut self.inner, &mut self.buf[..head], "body")?;
        let crc = crc64(&self.buf[..head], 0);
        self.rest = Some((h, (n - head) as u64, crc));
        Ok(&self.buf[..head])
    }

    /// The rest of a body begun with [`Reader::body_head`], into `dst` (exactly that
    /// long), CRC checked. A `dst` of another length is refused and the rest skipped.
    pub fn body_rest_into(&mut self, dst: &mut [u8]) -> Result<()> {
        let left = self.rest.as_ref().map_or(0, |r| r.1);
        if self.rest.is_some() && dst.len() as u64 != left {
            self.rest = None;
            self.skip(left)?;
            return Err(Error::Malformed(format!(
                "the body's remaining {left} bytes were given {} bytes to go to",
                dst.len()
            )));
        }
        self.body_next_into(dst)
    }

    /// The next `dst.len()` bytes of a body begun with [`Reader::body_head`], straight into
    /// `dst` (an IMAGE's pixels, when a version-2 body's metadata follows them). The CRC is
    /// checked when the body's last byte is read; more than is left is refused and the rest
    /// skipped.
    pub fn body_next_into(&mut self, dst: &mut [u8]) -> Result<()> {
        let (h, left, crc) = self
            .rest
            .take()
            .ok_or_else(|| Error::Malformed("no body begun with body_head".into()))?;
        if dst.len() as u64 > left {
            self.skip(left)?;
            return Err(Error::Malformed(format!(
                "{} bytes asked of a body with {left} left",
                dst.len()
            )));
        }
        read_exact(&mut self.inner, dst, "body")?;
        let crc = crc64(dst, crc);
        let left = left - dst.len() as u64;
        if left == 0 {
            return Self::check(&h, crc);
        }
        self.rest = Some((h, left, crc));
        Ok(())
    }

    /// What is left of a body begun with [`Reader::body_head`] (a version-2 body's
    /// metadata), into the reader's buffer, the CRC checked over the whole body.
    pub fn body_rest(&mut self) -> Result<&[u8]> {
        let (h, left, crc) = self
            .rest
            .take()
            .ok_or_else(|| Error::Malformed("no body begun with body_head".into()))?;
        let n = left as usize;
        if self.buf.len() < n {
            self.buf.resize(n, 0);
        }
        read_exact(&mut self.inner, &mut self.buf[..n], "body")?;
        Self::check(&h, crc64(&self.buf[..n], crc))?;
        Ok(&self.buf[..n])
    }

    /// Skips the body of the message whose header was just read (an unknown type, a
    /// device nobody asked for), or what is left of one begun with [`Reader::body_head`].
    pub fn skip_body(&mut self) -> Result<()> {
        if let Some((_, left, _)) = self.rest.take() {
            return self.skip(left);
        }
        let h = self.take_pending()?;
        self.skip(h.body_size)
    }

    fn skip(&mut self, n: u64) -> Result<()> {
        let copied = std::io::copy(&mut (&mut self.inner).take(n), &mut std::io::sink())?;
        if copied < n {
            return Err(Error::Truncated {
                what: "body",
                need: n as usize,
                have: copied as usize,
            });
        }
        Ok(())
    }
}

fn read_exact(r: &mut impl Read, dst: &mut [u8], what: &'static str) -> Result<()> {
    let mut got = 0;
    while got < dst.len() {
        match r.read(&mut dst[got..]) {
            Ok(0) => {
                return Err(Error::Truncated {
                    what,
                    need: dst.len(),
                    have: got,
                })
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{encode_message, split_body, Envelope, Name, Transform};

    fn transform_message(device: &str, m: [f32; 12]) -> Vec<u8> {
        let mut out = Vec::new();
        let env = Envelope {
            version: 1,
            type_name: Name::new("TRANSFORM").expect("name"),
            device_name: Name::new(device).expect("name"),
            timestamp: crate::timestamp_from_secs(12.5),
            msg_id: 0,
            metadata: None,
        };
        encode_message(&mut out, &env, |o| Transform(m).encode(o)).expect("encode");
        out
    }

    #[test]
    fn reads_skips_and_checks() {
        let mut stream = transform_message("A", [1.0; 12]);
        stream.extend(transform_message("B", [2.0; 12]));
        let mut broken = transform_message("C", [3.0; 12]);
        let last = broken.len() - 1;
        broken[last] ^= 1;
        stream.extend(broken);
        stream.extend(transform_message("D", [4.0; 12]));
        let mut r = Reader::new(&stream[..], 1 << 20);
        let h = r.next_header().expect("read").expect("a message");
        assert_eq!(h.device_name.as_str(), "A");
        r.skip_body().expect("skip");
        let h = r.next_header().expect("read").expect("a message");
        let body = r.body().expect("body");
        let t = Transform::decode(split_body(&h, body).expect("split").content).expect("t");
        assert_eq!(t.0, [2.0; 12]);
        assert!(r.next_header().expect("read").is_some());
        assert!(matches!(r.body(), Err(Error::Crc { .. })));
        // Still in step after a bad CRC; a header whose body is not read is skipped.
        let h = r.next_header().expect("read").expect("a message");
        assert_eq!(h.device_name.as_str(), "D");
        assert!(r.next_header().expect("read").is_none());
    }

    /// An IMAGE read in two parts: the headers into the reader, the pixels straight into
    /// the caller's memory (a shared-memory sample), the CRC over both.
    #[test]
    fn image_pixels_go_straight_to_the_callers_memory() {
        let pixels: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        let img = crate::Image::grey8(64, 48, [0.1148; 2], [0.0; 3], &pixels);
        let mut m = Vec::new();
        let env = Envelope {
            version: 2,
            type_name: Name::new("IMAGE").expect("name"),
            device_name: Name::new("Image_Reference").expect("name"),
            timestamp: 5,
            msg_id: 1,
            metadata: None,
        };
        encode_message(&mut m, &env, |o| img.encode(o)).expect("encode");
        let mut r = Reader::new(&m[..], 1 << 20);
        r.next_header().expect("read").expect("a message");
        let mut sample = vec![0u8; pixels.len()];
        let head = crate::EXT_HEADER_SIZE + crate::content::IMAGE_HEADER_SIZE;
        let h = r.body_head(head).expect("head");
        let im = crate::Image::decode_header(&h[crate::EXT_HEADER_SIZE..]).expect("image");
        assert_eq!(im.pixel_bytes().expect("size"), pixels.len());
        r.body_rest_into(&mut sample).expect("pixels");
        assert_eq!(sample, pixels);
        // A corrupted pixel is caught by the CRC over both parts.
        let last = m.len() - 1;
        m[last] ^= 0xFF;
        let mut r = Reader::new(&m[..], 1 << 20);
        r.next_header().expect("read").expect("a message");
        r.body_head(head).expect("head");
        let e = r.body_rest_into(&mut sample);
        assert!(matches!(e, Err(Error::Crc { .. })));
    }

    /// A version-2 IMAGE with metadata: pixels into the caller's memory, then the metadata
    /// that follows them, the CRC over all three parts.
    #[test]
    fn pixels_then_metadata() {
        let pixels: Vec<u8> = (0..32 * 16).map(|i| (i % 7) as u8).collect();
        let img = crate::Image::grey8(32, 16, [0.2; 2], [0.0; 3], &pixels);
        let meta = [crate::Meta {
            key: b"SonocalFrame",
            encoding: 3,
            value: b"17",
        }];
        let env = Envelope {
            version: 2,
            type_name: Name::new("IMAGE").expect("name"),
            device_name: Name::new("Image_Reference").expect("name"),
            timestamp: 5,
            msg_id: 1,
            metadata: Some(&meta),
        };
        let mut m = Vec::new();
        encode_message(&mut m, &env, |o| img.encode(o)).expect("encode");
        for corrupt in [false, true] {
            let mut m = m.clone();
            if corrupt {
                let last = m.len() - 1;
                m[last] ^= 1;
            }
            let mut r = Reader::new(&m[..], 1 << 20);
            r.next_header().expect("read").expect("a message");
            let head = crate::EXT_HEADER_SIZE + crate::content::IMAGE_HEADER_SIZE;
            let ext = crate::ExtHeader::decode(r.body_head(head).expect("head")).expect("ext");
            let mut sample = vec![0u8; pixels.len()];
            r.body_next_into(&mut sample).expect("pixels");
            assert_eq!(sample, pixels);
            match r.body_rest() {
                Ok(rest) => {
                    assert!(!corrupt);
                    let md = crate::parse_metadata(&ext, rest).expect("metadata");
                    assert_eq!(crate::meta_value(&md, "SonocalFrame"), Some("17"));
                }
                Err(e) => assert!(corrupt && matches!(e, Error::Crc { .. }), "{e}"),
            }
            assert!(r.next_header().expect("read").is_none());
        }
    }

    #[test]
    fn a_huge_body_is_refused_before_allocation() {
        let mut m = transform_message("A", [0.0; 12]);
        m[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
        let mut r = Reader::new(&m[..], 1 << 20);
        assert!(matches!(r.next_header(), Err(Error::TooLarge { .. })));
        let mut r = Reader::new(&m[..30], 1 << 20);
        assert!(matches!(r.next_header(), Err(Error::Truncated { .. })));
    }
}
