//! The contents sonocal sends and receives: IMAGE, TRANSFORM, STATUS, STRING
//! (`Documents/Protocol/image.md`, `transform.md`, `status.md`, `string.md`).

use crate::{be16, be32, be64, need, Error, Name, Result};

/// An IMAGE's scalar type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    I8 = 2,
    U8 = 3,
    I16 = 4,
    U16 = 5,
    I32 = 6,
    U32 = 7,
    F32 = 10,
    F64 = 11,
}

impl ScalarType {
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            2 => ScalarType::I8,
            3 => ScalarType::U8,
            4 => ScalarType::I16,
            5 => ScalarType::U16,
            6 => ScalarType::I32,
            7 => ScalarType::U32,
            10 => ScalarType::F32,
            11 => ScalarType::F64,
            _ => return None,
        })
    }

    /// Bytes a sample.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }
}

/// An IMAGE: the 72-byte image header and the pixels (of the subvolume it sends).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Image<'a> {
    /// The image header's own version (1).
    pub version: u16,
    /// Samples a pixel (1: scalar).
    pub components: u8,
    pub scalar_type: ScalarType,
    /// The pixels' byte order: 1 big, 2 little (the header is always big-endian).
    pub endian: u8,
    /// 1 RAS, 2 LPS.
    pub coordinate: u8,
    /// Pixels along i, j, k.
    pub size: [u16; 3],
    /// The i, j and k axes in millimetres, each as long as that axis's pixel spacing
    /// (columns of the image → world matrix).
    pub axes: [[f32; 3]; 3],
    /// The world position of the image's *centre*, mm (not its first pixel).
    pub centre: [f32; 3],
    pub subvolume_offset: [u16; 3],
    pub subvolume_size: [u16; 3],
    pub pixels: &'a [u8],
}

/// The image header before the pixels.
pub const IMAGE_HEADER_SIZE: usize = 72;

fn be_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(be32(b, at))
}

impl<'a> Image<'a> {
    /// Decodes an IMAGE content; the pixels must be exactly the subvolume's.
    pub fn decode(c: &'a [u8]) -> Result<Self> {
        let h = Self::decode_header(c)?;
        let want = h.pixel_bytes()?;
        let have = c.len() - IMAGE_HEADER_SIZE;
        if have != want {
            return Err(Error::Malformed(format!(
                "IMAGE of {}×{}×{} × {} × {} bytes: {want} bytes of pixels expected, {have} sent",
                h.subvolume_size[0],
                h.subvolume_size[1],
                h.subvolume_size[2],
                h.components,
                h.scalar_type.size()
            )));
        }
        Ok(Image {
            pixels: &c[IMAGE_HEADER_SIZE..],
            ..h
        })
    }

    /// The image header alone (its `pixels` empty): what a reader needs to place the
    /// pixels that follow before reading them.
    pub fn decode_header(c: &[u8]) -> Result<Image<'static>> {
        need("IMAGE header", c.len(), IMAGE_HEADER_SIZE)?;
        let scalar_type = ScalarType::from_code(c[3])
            .ok_or_else(|| Error::Malformed(format!("IMAGE scalar type {}: unknown", c[3])))?;
        let f = |k: usize| be_f32(c, 12 + 4 * k);
        let h = Image {
            version: be16(c, 0),
            components: c[2],
            scalar_type,
            endian: c[4],
            coordinate: c[5],
            size: [be16(c, 6), be16(c, 8), be16(c, 10)],
            axes: [[f(0), f(1), f(2)], [f(3), f(4), f(5)], [f(6), f(7), f(8)]],
            centre: [f(9), f(10), f(11)],
            subvolume_offset: [be16(c, 60), be16(c, 62), be16(c, 64)],
            subvolume_size: [be16(c, 66), be16(c, 68), be16(c, 70)],
            pixels: &[],
        };
        if h.components == 0 {
            return Err(Error::Malformed("IMAGE of 0 components".into()));
        }
        if !matches!(h.endian, 1 | 2) {
            return Err(Error::Malformed(format!(
                "IMAGE endian {}: 1 (big) or 2 (little)",
                h.endian
            )));
        }
        for k in 0..3 {
            if h.subvolume_offset[k] as u32 + h.subvolume_size[k] as u32 > h.size[k] as u32 {
                return Err(Error::Malformed(format!(
                    "IMAGE subvolume {:?}+{:?} outside its {:?} pixels",
                    h.subvolume_offset, h.subvolume_size, h.size
                )));
            }
        }
        Ok(h)
    }

    /// Bytes of pixels the subvolume holds.
    pub fn pixel_bytes(&self) -> Result<usize> {
        let n = self
            .subvolume_size
            .iter()
            .map(|&v| v as u64)
            .product::<u64>()
            * self.components as u64
            * self.scalar_type.size() as u64;
        usize::try_from(n).map_err(|_| Error::Malformed("IMAGE too large".into()))
    }

    /// A grey 8-bit image of `width` × `height` pixels, one slice, as a tracked probe's frame
    /// is sent: little-endian, LPS, the i and j axes along x and y with lengths `spacing`
    /// (mm), k of 1 mm, its centre at `centre`, the whole image as the subvolume.
    pub fn grey8(
        width: u16,
        height: u16,
        spacing: [f32; 2],
        centre: [f32; 3],
        pixels: &'a [u8],
    ) -> Self {
        let [ku, kv] = spacing;
        Image {
            version: 1,
            components: 1,
            scalar_type: ScalarType::U8,
            endian: 2,
            coordinate: 2,
            size: [width, height, 1],
            axes: [[ku, 0.0, 0.0], [0.0, kv, 0.0], [0.0, 0.0, 1.0]],
            centre,
            subvolume_offset: [0; 3],
            subvolume_size: [width, height, 1],
            pixels,
        }
    }

    /// Each axis's pixel spacing, mm (the axes' lengths).
    pub fn spacing(&self) -> [f32; 3] {
        self.axes
            .map(|a| (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt())
    }

    /// Appends the 72-byte image header (the pixels are appended by the caller).
    pub fn encode_header(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.version.to_be_bytes());
        out.extend_from_slice(&[
            self.components,
            self.scalar_type as u8,
            self.endian,
            self.coordinate,
        ]);
        for v in self.size {
            out.extend_from_slice(&v.to_be_bytes());
        }
        for v in self.axes.iter().flatten().chain(&self.centre) {
            out.extend_from_slice(&v.to_bits().to_be_bytes());
        }
        for v in self.subvolume_offset.iter().chain(&self.subvolume_size) {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }

    /// Appends the whole content: header and pixels.
    pub fn encode(&self, out: &mut Vec<u8>) {
        self.encode_header(out);
        out.extend_from_slice(self.pixels);
    }
}

/// A TRANSFORM: the upper 3 rows of a 4×4 matrix, column by column (R11 R21 R31 R12 … TX
/// TY TZ), mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform(pub [f32; 12]);

/// A TRANSFORM's content.
pub const TRANSFORM_SIZE: usize = 48;

impl Transform {
    pub fn decode(c: &[u8]) -> Result<Self> {
        if c.len() != TRANSFORM_SIZE {
            return Err(Error::Malformed(format!(
                "TRANSFORM of {} bytes: {TRANSFORM_SIZE} expected",
                c.len()
            )));
        }
        let mut m = [0f32; 12];
        for (k, v) in m.iter_mut().enumerate() {
            *v = be_f32(c, 4 * k);
        }
        Ok(Transform(m))
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        for v in self.0 {
            out.extend_from_slice(&v.to_bits().to_be_bytes());
        }
    }

    /// Row-major 4×4 (last row 0 0 0 1).
    pub fn to_rows(&self) -> [[f64; 4]; 4] {
        let m = self.0.map(f64::from);
        [
            [m[0], m[3], m[6], m[9]],
            [m[1], m[4], m[7], m[10]],
            [m[2], m[5], m[8], m[11]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// From a row-major 4×4 (its last row ignored), rounded to f32.
    pub fn from_rows(r: &[[f64; 4]; 4]) -> Self {
        let mut m = [0f32; 12];
        for c in 0..4 {
            for row in 0..3 {
                m[3 * c + row] = r[row][c] as f32;
            }
        }
        Transform(m)
    }
}

/// A STATUS: code (1 OK, 2 generic error, …), device-specific sub-code, error name, and a
/// message (sent NUL-terminated, as the C library does).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status<'a> {
    pub code: u16,
    pub subcode: i64,
    pub error_name: Name<20>,
    pub message: &'a [u8],
}

/// A STATUS content before its message.
pub const STATUS_HEADER_SIZE: usize = 30;

impl<'a> Status<'a> {
    pub fn decode(c: &'a [u8]) -> Result<Self> {
        need("STATUS", c.len(), STATUS_HEADER_SIZE)?;
        let mut name = [0u8; 20];
        name.copy_from_slice(&c[10..30]);
        let msg = &c[STATUS_HEADER_SIZE..];
        let msg = msg.strip_suffix(&[0]).unwrap_or(msg);
        Ok(Status {
            code: be16(c, 0),
            subcode: be64(c, 2) as i64,
            error_name: Name(name),
            message: msg,
        })
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.code.to_be_bytes());
        out.extend_from_slice(&self.subcode.to_be_bytes());
        out.extend_from_slice(&self.error_name.0);
        out.extend_from_slice(self.message);
        out.push(0);
    }
}

/// A STRING: its character encoding (IANA MIBenum: 3 ASCII, 106 UTF-8) and bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StringMsg<'a> {
    pub encoding: u16,
    pub text: &'a [u8],
}

impl<'a> StringMsg<'a> {
    pub fn decode(c: &'a [u8]) -> Result<Self> {
        need("STRING", c.len(), 4)?;
        let n = be16(c, 2) as usize;
        need("STRING text", c.len() - 4, n)?;
        Ok(StringMsg {
            encoding: be16(c, 0),
            text: &c[4..4 + n],
        })
    }

    pub fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = u16::try_from(self.text.len())
            .map_err(|_| Error::Malformed("STRING longer than 65535 bytes".into()))?;
        out.extend_from_slice(&self.encoding.to_be_bytes());
        out.extend_from_slice(&n.to_be_bytes());
        out.extend_from_slice(self.text);
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::expect_used)]
mod tests {
    use super::*;

    /// STATUS has no pyigtl twin: checked against the layout `Documents/Protocol/status.md`
    /// gives and the C library's NUL-terminated message, written out by hand.
    #[test]
    fn status_matches_the_specification_layout() {
        let mut want = Vec::new();
        want.extend_from_slice(&1u16.to_be_bytes());
        want.extend_from_slice(&(-5i64).to_be_bytes());
        let mut name = [0u8; 20];
        name[..2].copy_from_slice(b"OK");
        want.extend_from_slice(&name);
        want.extend_from_slice(b"cycle 3\0");
        let s = Status::decode(&want).expect("status");
        assert_eq!((s.code, s.subcode, s.message), (1, -5, &b"cycle 3"[..]));
        assert_eq!(s.error_name.as_str(), "OK");
        let mut out = Vec::new();
        s.encode(&mut out);
        assert_eq!(out, want);
        assert!(Status::decode(&want[..29]).is_err());
    }

    #[test]
    fn image_refuses_pixels_that_do_not_fit() {
        let img = Image {
            version: 1,
            components: 1,
            scalar_type: ScalarType::U8,
            endian: 2,
            coordinate: 2,
            size: [4, 3, 1],
            axes: [[0.5, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 1.0]],
            centre: [0.0; 3],
            subvolume_offset: [0; 3],
            subvolume_size: [4, 3, 1],
            pixels: &[7; 12],
        };
        let mut out = Vec::new();
        img.encode(&mut out);
        assert_eq!(out.len(), IMAGE_HEADER_SIZE + 12);
        assert_eq!(Image::decode(&out).expect("image"), img);
        assert_eq!(img.spacing(), [0.5, 0.25, 1.0]);
        assert!(Image::decode(&out[..out.len() - 1]).is_err());
        let mut bad = out.clone();
        bad[67] = 9; // subvolume wider than the image
        assert!(Image::decode(&bad).is_err());
    }
}
