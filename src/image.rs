//! 8-bit grayscale images.

/// An 8-bit grayscale image, row-major, no padding.
#[derive(Clone, PartialEq, Eq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl std::fmt::Debug for GrayImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GrayImage({}×{})", self.width, self.height)
    }
}

impl GrayImage {
    pub fn new(width: usize, height: usize) -> Self {
        GrayImage {
            width,
            height,
            data: vec![0; width * height],
        }
    }

    /// `None` when `data` does not hold exactly `width × height` bytes.
    pub fn from_vec(width: usize, height: usize, data: Vec<u8>) -> Option<Self> {
        (width.checked_mul(height)? == data.len()).then_some(GrayImage {
            width,
            height,
            data,
        })
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[u8] {
        &self.data[y * self.width..(y + 1) * self.width]
    }
}

/// A borrowed 8-bit grayscale image (for instance a frame in shared memory), row-major,
/// no padding: the detectors read pixels through this, so no frame is copied to be seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrayView<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [u8],
}

impl<'a> GrayView<'a> {
    /// `None` when `data` does not hold exactly `width × height` bytes.
    pub fn new(width: usize, height: usize, data: &'a [u8]) -> Option<Self> {
        (width.checked_mul(height)? == data.len()).then_some(GrayView {
            width,
            height,
            data,
        })
    }
}

impl GrayView<'_> {
    /// An owned copy of the pixels.
    pub fn to_owned(&self) -> GrayImage {
        GrayImage {
            width: self.width,
            height: self.height,
            data: self.data.to_vec(),
        }
    }
}

impl<'a> From<&'a GrayImage> for GrayView<'a> {
    fn from(img: &'a GrayImage) -> Self {
        GrayView {
            width: img.width,
            height: img.height,
            data: &img.data,
        }
    }
}
