//! 8-bit grayscale PNG, nothing else (docs/formats.md).

use std::path::Path;

use crate::error::{Error, Result};
use crate::image::GrayImage;

/// The largest width or height read (the same cap as `dataset.json`'s image size): a
/// small file claiming a huge image is refused before its pixels are allocated.
pub const MAX_SIDE: usize = 16384;

/// Reads an 8-bit grayscale PNG; any other colour type or depth is refused.
pub fn read_gray8(path: &Path) -> Result<GrayImage> {
    read_gray8_sized(path, None)
}

/// [`read_gray8`], refusing before decoding the pixels a PNG whose header gives another
/// size than `expected` (width, height): a hostile header cannot make it allocate.
pub fn read_gray8_sized(path: &Path, expected: Option<(usize, usize)>) -> Result<GrayImage> {
    let file = crate::io::open_regular(path, crate::io::limits::PNG, "a PNG")?;
    decode_gray8_sized(std::io::BufReader::new(file), expected)
        .map_err(|msg| Error::file(path, msg))
}

pub fn decode_gray8(r: impl std::io::Read) -> Result<GrayImage, String> {
    decode_gray8_sized(r, None)
}

fn decode_gray8_sized(
    r: impl std::io::Read,
    expected: Option<(usize, usize)>,
) -> Result<GrayImage, String> {
    let decoder = ::png::Decoder::new(r);
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let info = reader.info();
    if info.color_type != ::png::ColorType::Grayscale || info.bit_depth != ::png::BitDepth::Eight {
        return Err(format!(
            "PNG is {:?} at {} bits; frames must be 8-bit grayscale",
            info.color_type, info.bit_depth as u8
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(format!(
            "image is {w}×{h}; at most {MAX_SIDE} pixels a side are read"
        ));
    }
    if let Some((ew, eh)) = expected {
        if (w, h) != (ew, eh) {
            return Err(format!("image is {w}×{h}, dataset.json says {ew}×{eh}"));
        }
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG data is damaged: {e}"))?;
    buf.truncate(frame.buffer_size());
    if frame.line_size != w {
        return Err(format!(
            "unexpected PNG row size {} for width {w}",
            frame.line_size
        ));
    }
    GrayImage::from_vec(w, h, buf).ok_or_else(|| "PNG size does not match its data".to_string())
}

/// Encodes an 8-bit grayscale PNG (fast compression: frames are mostly speckle).
pub fn encode_gray8(img: &GrayImage) -> Result<Vec<u8>, String> {
    encode(
        img.width,
        img.height,
        ::png::ColorType::Grayscale,
        &img.data,
    )
}

/// Encodes an RGB PNG (figures).
pub fn encode_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    encode(width, height, ::png::ColorType::Rgb, rgb)
}

fn encode(
    width: usize,
    height: usize,
    color: ::png::ColorType,
    data: &[u8],
) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    {
        let mut enc = ::png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(color);
        enc.set_depth(::png::BitDepth::Eight);
        enc.set_compression(::png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(data).map_err(|e| e.to_string())?;
    }
    Ok(out)
}
