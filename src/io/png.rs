//! Frame images. Read: PNG, JPEG, TIFF and BMP (what ultrasound machines export), by
//! content, through the `image` crate with its limits set from [`MAX_SIDE`]; 8-bit grey as
//! it is, grey stored as colour (every pixel R = G = B, opaque) taken as grey, anything else
//! (true colour, transparency, 16-bit or float samples) refused by rule with the reason
//! (docs/formats.md). Written: 8-bit grey PNG (frames), RGB PNG (figures).

use std::io::{BufRead, Seek};
use std::path::Path;

use crate::error::{Error, Result};
use crate::image::GrayImage;

/// The largest width or height read (the same cap as `dataset.json`'s image size): a
/// small file claiming a huge image is refused before its pixels are allocated.
pub const MAX_SIDE: usize = 16384;
/// The most pixels an image read may have (16 Mi: 4096 × 4096, 5461 × 3072): a few
/// kilobytes of JPEG claiming 16384 × 16384 would decode to 256 MiB and take ORB's
/// pyramid and corners past gigabytes. The memory an image costs is bounded by it.
pub const MAX_PIXELS: usize = 16 << 20;

/// Reads a frame image (PNG, JPEG, TIFF or BMP) as 8-bit grey; see the module's rules.
pub fn read_gray8(path: &Path) -> Result<GrayImage> {
    read_gray8_sized(path, None)
}

/// [`read_gray8`], refusing before decoding the pixels an image whose header gives another
/// size than `expected` (width, height): a hostile header cannot make it allocate.
pub fn read_gray8_sized(path: &Path, expected: Option<(usize, usize)>) -> Result<GrayImage> {
    let file = crate::io::open_regular(path, crate::io::limits::IMAGE, "an image")?;
    decode_gray8_sized(std::io::BufReader::new(file), expected)
        .map_err(|msg| Error::file(path, msg))
}

/// Decodes an image held in a reader (see [`read_gray8`]).
pub fn decode_gray8(r: impl BufRead + Seek) -> Result<GrayImage, String> {
    decode_gray8_sized(r, None)
}

fn decode_gray8_sized(
    r: impl BufRead + Seek,
    expected: Option<(usize, usize)>,
) -> Result<GrayImage, String> {
    use image::{ColorType, ImageDecoder, ImageFormat};
    let mut reader = image::ImageReader::new(r)
        .with_guessed_format()
        .map_err(|e| format!("cannot read: {e}"))?;
    match reader.format() {
        Some(ImageFormat::Png | ImageFormat::Jpeg | ImageFormat::Tiff | ImageFormat::Bmp) => {}
        Some(f) => return Err(format!("is {f:?}; frames are PNG, JPEG, TIFF or BMP")),
        None => return Err("not an image sonocal reads (PNG, JPEG, TIFF or BMP)".into()),
    }
    // The size is checked below from the header (with its numbers in the message); the
    // decoder's own allocations are held to what the largest frame read needs.
    let mut limits = image::Limits::default();
    limits.max_alloc = Some((MAX_PIXELS * 4 + (16 << 20)) as u64);
    reader.limits(limits);
    let format = reader
        .format()
        .map_or("image".to_string(), |f| format!("{f:?}"));
    let decoder = reader.into_decoder().map_err(|e| match e {
        image::ImageError::Limits(_) => {
            format!(
                "{format} needs more memory to decode than an image of {} Mi pixels",
                MAX_PIXELS >> 20
            )
        }
        e => format!("not a readable {format}: {e}"),
    })?;
    let (w, h) = decoder.dimensions();
    let (w, h) = (w as usize, h as usize);
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(format!(
            "image is {w}×{h}; at most {MAX_SIDE} pixels a side are read"
        ));
    }
    if w * h > MAX_PIXELS {
        return Err(format!(
            "image is {w}×{h} ({} Mi pixels); at most {} Mi pixels are read (4096×4096)",
            (w * h) >> 20,
            MAX_PIXELS >> 20
        ));
    }
    if let Some((ew, eh)) = expected {
        if (w, h) != (ew, eh) {
            return Err(format!("image is {w}×{h}, dataset.json says {ew}×{eh}"));
        }
    }
    let color = decoder.color_type();
    let channels = match color {
        ColorType::L8 => 1,
        ColorType::La8 => 2,
        ColorType::Rgb8 => 3,
        ColorType::Rgba8 => 4,
        other => {
            return Err(format!(
                "{format} of {other:?} samples ({} bits a pixel); frames must be 8-bit grey (export them at the scanner's display mapping)",
                other.bits_per_pixel()
            ))
        }
    };
    let mut buf = vec![0u8; decoder.total_bytes() as usize];
    decoder
        .read_image(&mut buf)
        .map_err(|e| format!("{format} data is damaged: {e}"))?;
    if buf.len() != w * h * channels {
        return Err(format!("{format} size does not match its data"));
    }
    let data = if channels == 1 {
        buf
    } else {
        grey_of(&buf, w, channels, &format)?
    };
    GrayImage::from_vec(w, h, data).ok_or_else(|| format!("{format} size does not match its data"))
}

/// The grey of pixels stored as colour: every pixel R = G = B and opaque, else refused
/// naming the first pixel that is not (a colour overlay or transparency is not B-mode).
fn grey_of(buf: &[u8], w: usize, channels: usize, format: &str) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(buf.len() / channels);
    for (i, px) in buf.chunks_exact(channels).enumerate() {
        let (grey, alpha) = match channels {
            2 => (true, px[1]),
            3 => (px[0] == px[1] && px[1] == px[2], 255),
            _ => (px[0] == px[1] && px[1] == px[2], px[3]),
        };
        if !grey {
            return Err(format!(
                "{format} has colour: pixel ({}, {}) is {:?}; a B-mode frame is grey (export it without colour overlays)",
                i % w,
                i / w,
                &px[..3]
            ));
        }
        if alpha != 255 {
            return Err(format!(
                "{format} is transparent at pixel ({}, {}) (alpha {alpha}); frames are opaque",
                i % w,
                i / w
            ));
        }
        out.push(px[0]);
    }
    Ok(out)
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
