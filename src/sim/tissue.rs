//! Real B-mode tissue below the simulated skin (`sonocal simulate --tissue FILE`): the
//! frames of a recording, cropped to their scanned area, drawn under the skin line as the
//! tissue's envelope, its texture, structures and shadows as recorded (docs/simulator.md,
//! "Real tissue below the skin").

use crate::image::GrayImage;

/// The frames of a real recording, cropped to the area they scanned.
#[derive(Debug, Clone, PartialEq)]
pub struct TissueBackground {
    /// Where the frames came from (a file's path), for what `simulate` prints.
    pub source: String,
    /// The frames, cropped; all the same size, each side at least [`MIN_SIDE`].
    pub frames: Vec<GrayImage>,
    /// The median grey of the cropped frames (what `simulate` prints; 0 is refused).
    pub median_grey: f64,
}

/// Where one simulated frame shows the recording: which of its frames, and the image
/// pixel its top-left corner falls on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TissuePlace {
    pub frame: usize,
    pub left: i64,
    pub top: i64,
}

/// Seconds of a sequence each recorded frame is shown for (the probe slides over new
/// tissue as the robot follows the curve).
pub const HOLD_S: f64 = 1.5;
/// Frames a reader keeps of a longer recording (evenly spaced:
/// [`crate::io::recordings::read_tissue`]).
pub const MAX_FRAMES: usize = 64;
/// The scanned area's least width and height, pixels.
pub const MIN_SIDE: usize = 64;
/// A pixel is scanned area when its grey, averaged over the frames, is above this.
const SCANNED_GREY: f64 = 2.0;

impl TissueBackground {
    /// The background of `frames` (of one size): cropped to the bounding box of the columns
    /// and rows that are scanned area in more than half of their pixels (a frame grab's
    /// black margins left out). The error says why none could be made.
    pub fn from_frames(source: String, frames: Vec<GrayImage>) -> Result<Self, String> {
        let Some(first) = frames.first() else {
            return Err("no frame with pixels".into());
        };
        let (w, h) = (first.width, first.height);
        if let Some((k, f)) = frames
            .iter()
            .enumerate()
            .find(|(_, f)| (f.width, f.height) != (w, h))
        {
            return Err(format!(
                "frame {k}: {}×{}, the first is {w}×{h}",
                f.width, f.height
            ));
        }
        let mut mean = vec![0.0f64; w * h];
        for f in &frames {
            for (m, &g) in mean.iter_mut().zip(&f.data) {
                *m += g as f64;
            }
        }
        let n = frames.len() as f64;
        let scanned: Vec<bool> = mean.iter().map(|m| m / n > SCANNED_GREY).collect();
        let cols: Vec<usize> = (0..w)
            .filter(|&x| (0..h).filter(|&y| scanned[y * w + x]).count() * 2 > h)
            .collect();
        let rows: Vec<usize> = (0..h)
            .filter(|&y| scanned[y * w..(y + 1) * w].iter().filter(|&&s| s).count() * 2 > w)
            .collect();
        let (Some(&x0), Some(&x1), Some(&y0), Some(&y1)) =
            (cols.first(), cols.last(), rows.first(), rows.last())
        else {
            return Err("the frames are black: no scanned area".into());
        };
        let (cw, ch) = (x1 + 1 - x0, y1 + 1 - y0);
        if cw < MIN_SIDE || ch < MIN_SIDE {
            return Err(format!(
                "the scanned area is {cw}×{ch} pixels: at least {MIN_SIDE}×{MIN_SIDE} needed"
            ));
        }
        let cropped: Vec<GrayImage> = frames
            .iter()
            .map(|f| GrayImage {
                width: cw,
                height: ch,
                data: (y0..=y1)
                    .flat_map(|y| f.data[y * w + x0..=y * w + x1].iter().copied())
                    .collect(),
            })
            .collect();
        let mut histogram = [0usize; 256];
        for f in &cropped {
            for &g in &f.data {
                histogram[g as usize] += 1;
            }
        }
        let total: usize = histogram.iter().sum();
        let mut seen = 0;
        let median = histogram
            .iter()
            .position(|&c| {
                seen += c;
                seen * 2 >= total
            })
            .unwrap_or(0);
        if median == 0 {
            return Err("the scanned area is mostly black (its median grey is 0)".into());
        }
        Ok(TissueBackground {
            source,
            frames: cropped,
            median_grey: median as f64,
        })
    }

    /// The frame shown at `t_s` seconds into `sequence` (1 or 2; the second starts half
    /// way through the recording).
    pub fn frame_for(&self, sequence: u8, t_s: f64) -> usize {
        let n = self.frames.len() as i64;
        let held = if t_s.is_finite() {
            (t_s / HOLD_S).floor() as i64
        } else {
            0
        };
        (held + (sequence as i64 - 1) * n / 2).rem_euclid(n) as usize
    }

    /// The recording as a frame `t_s` seconds into `sequence` shows it: its centre column
    /// at image column `centre`, its top row at image row `top` (one shift a frame, so
    /// that the texture moves with the skin in one piece).
    pub fn place(&self, sequence: u8, t_s: f64, centre: f64, top: f64) -> TissuePlace {
        TissuePlace {
            frame: self.frame_for(sequence, t_s),
            left: centre.round() as i64 - self.frames[0].width as i64 / 2,
            top: top.round() as i64,
        }
    }

    /// Grey of the placed frame at image pixel `(x, y)`, the frame mirrored beyond its
    /// edges.
    pub fn grey(&self, at: &TissuePlace, x: i64, y: i64) -> u8 {
        let f = &self.frames[at.frame.min(self.frames.len() - 1)];
        f.data[mirror(y - at.top, f.height) * f.width + mirror(x - at.left, f.width)]
    }

    /// Linear envelope of each grey level for a log compression of `dynamic_range_db`
    /// that draws unit amplitude at `unit_grey`: alone, the recording's greys come back as
    /// recorded (the lab's gain), and a ball's echo adds to them as to any tissue.
    pub fn amplitudes(dynamic_range_db: f64, unit_grey: f64) -> [f32; 256] {
        std::array::from_fn(|g| {
            let db = (g as f64 - unit_grey) / 255.0 * dynamic_range_db;
            10f64.powf(db / 20.0) as f32
        })
    }
}

/// `i` reflected into `0..n` (…, 1, 0, 1, …, n−1, n−2, …).
fn mirror(i: i64, n: usize) -> usize {
    if n <= 1 {
        return 0;
    }
    let period = 2 * (n as i64 - 1);
    let m = i.rem_euclid(period);
    (if m >= n as i64 { period - m } else { m }) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize, f: impl Fn(usize, usize) -> u8) -> GrayImage {
        GrayImage {
            width: w,
            height: h,
            data: (0..h)
                .flat_map(|y| (0..w).map(move |x| (y, x)))
                .map(|(y, x)| f(x, y))
                .collect(),
        }
    }

    #[test]
    fn a_frame_grabs_black_margins_are_cropped() {
        // Scanned columns 20..=119, rows 5..=94 of 140×100, with a black hole inside.
        let f = |x: usize, y: usize| {
            let inside = (20..120).contains(&x) && (5..95).contains(&y);
            let hole = (50..60).contains(&x) && (40..45).contains(&y);
            if inside && !hole {
                40 + (x % 7) as u8
            } else {
                0
            }
        };
        let bg = TissueBackground::from_frames("t".into(), vec![frame(140, 100, f)]).unwrap();
        assert_eq!((bg.frames[0].width, bg.frames[0].height), (100, 90));
        let at = TissuePlace {
            frame: 0,
            left: 0,
            top: 0,
        };
        // Column 20 is the crop's first: 40 + 20 % 7.
        assert_eq!(bg.grey(&at, 0, 0), 46);
        assert_eq!(bg.grey(&at, 1, 0), 40);
        // Mirrored beyond the edges.
        assert_eq!(bg.grey(&at, -1, 0), 40);
        assert_eq!(bg.grey(&at, 100, 0), bg.grey(&at, 98, 0));
        // Placed: centred on column 300, its top at row 50.5.
        let moved = bg.place(1, 0.0, 300.0, 50.5);
        assert_eq!((moved.left, moved.top), (250, 51));
        assert_eq!(bg.grey(&moved, 250, 51), 46);
        assert!((40.0..=46.0).contains(&bg.median_grey));
        // Unit amplitude at the unit grey; 255 greys span the dynamic range.
        let a = TissueBackground::amplitudes(50.0, 120.0);
        assert!((a[120] - 1.0).abs() < 1e-6);
        let span = 20.0 * (a[255] / a[0]).log10();
        assert!((span - 50.0).abs() < 1e-3, "{span} dB");
    }

    #[test]
    fn frames_without_tissue_are_refused() {
        let black = frame(100, 100, |_, _| 0);
        let e = TissueBackground::from_frames("t".into(), vec![black]).unwrap_err();
        assert!(e.contains("black"), "{e}");
        let small = frame(100, 100, |x, y| if x < 30 && y < 30 { 90 } else { 0 });
        let e = TissueBackground::from_frames("t".into(), vec![small]).unwrap_err();
        assert!(e.contains("black") || e.contains("at least"), "{e}");
        assert!(TissueBackground::from_frames("t".into(), vec![]).is_err());
        let a = frame(100, 100, |_, _| 9);
        let b = frame(90, 100, |_, _| 9);
        let e = TissueBackground::from_frames("t".into(), vec![a, b]).unwrap_err();
        assert!(e.contains("frame 1"), "{e}");
    }

    #[test]
    fn each_frame_is_held_and_the_sequences_start_apart() {
        let f = frame(64, 64, |_, _| 50);
        let bg = TissueBackground::from_frames("t".into(), vec![f; 6]).unwrap();
        assert_eq!(bg.frame_for(1, 0.0), 0);
        assert_eq!(bg.frame_for(1, HOLD_S * 0.99), 0);
        assert_eq!(bg.frame_for(1, HOLD_S * 1.01), 1);
        assert_eq!(bg.frame_for(1, HOLD_S * 6.5), 0);
        assert_eq!(bg.frame_for(2, 0.0), 3);
        assert_eq!(bg.frame_for(1, f64::NAN), 0);
    }
}
