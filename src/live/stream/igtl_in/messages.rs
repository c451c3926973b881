//! The two messages the bridge uses, each checked and published: an IMAGE of the frames'
//! device (pixels read from the socket straight into a loaned sample) and a TRANSFORM of
//! the probe's. Methods of [`super::Bridge`], split from its connection loop.

use std::io::Read;

use sonocal_igtl::content::IMAGE_HEADER_SIZE;
use sonocal_igtl::{
    meta_value, parse_metadata, split_body, ExtHeader, Header, Image, Reader, ScalarType,
    Transform, EXT_HEADER_SIZE,
};
use sonocal_ipc::{self as ipc, FrameHeader, PoseMsg};

use super::{inside, pose_of, sequence_of, Bridge, BridgeEvent, SPACING_TOLERANCE};
use crate::live::order::{FrameStamp, Settled, Verdict};

impl Bridge<'_> {
    /// An IMAGE of the frames' device: checked against the dataset, pixels straight into a
    /// loaned sample, published once the CRC holds.
    pub(super) fn image<R: Read>(
        &mut self,
        reader: &mut Reader<R>,
        h: &Header,
        on: &mut dyn FnMut(BridgeEvent<'_>),
    ) -> sonocal_igtl::Result<()> {
        let ext_len = if h.version >= 2 { EXT_HEADER_SIZE } else { 0 };
        let head = reader.body_head(ext_len + IMAGE_HEADER_SIZE)?;
        let ext = if h.version >= 2 {
            let ext = ExtHeader::decode(head).map_err(inside)?;
            if ext.ext_header_size as usize != EXT_HEADER_SIZE {
                return Err(sonocal_igtl::Error::Malformed(format!(
                    "IMAGE extended header of {} bytes (this reader knows 12)",
                    ext.ext_header_size
                )));
            }
            Some(ext)
        } else {
            None
        };
        let img = Image::decode_header(&head[ext_len..]).map_err(inside)?;
        let pixels = img.pixel_bytes()?;
        let meta_len = ext.map_or(0, |e| e.meta_len());
        let want = (ext_len + IMAGE_HEADER_SIZE) as u64 + pixels as u64 + meta_len as u64;
        if want != h.body_size {
            return Err(sonocal_igtl::Error::Malformed(format!(
                "IMAGE body of {} bytes; its headers say {want}",
                h.body_size
            )));
        }
        if let Err(why) = self.image_fits(&img) {
            reader.skip_body()?;
            self.drop_msg("image refused", why, on);
            return Ok(());
        }
        let mut sample = self
            .frame_pub
            .loan_slice(pixels)
            .map_err(|e| sonocal_igtl::Error::Malformed(format!("loaning a frame: {e:?}")))?;
        // The pixels go from the socket into shared memory (the CRC checked there when
        // nothing follows them, else with the metadata); a bad CRC drops the sample unsent.
        reader.body_next_into(sample.payload_mut())?;
        let md = match ext {
            Some(ext) if meta_len > 0 => {
                parse_metadata(&ext, reader.body_rest()?).map_err(inside)?
            }
            _ => Vec::new(),
        };
        let seq = match sequence_of(&md, self.src.sequence) {
            Ok(s) => s,
            Err(why) => {
                self.drop_msg("image refused", why, on);
                return Ok(());
            }
        };
        let s = seq as usize - 1;
        let ns = h.timestamp_ns();
        let t = ns as f64 * 1e-9;
        let frame = match meta_value(&md, "SonocalFrame") {
            Some(v) => match v.trim().parse::<u32>() {
                Ok(f) => f,
                Err(_) => {
                    let why = format!(
                        "metadata SonocalFrame {:?}: not a frame index",
                        crate::error::cut(v, 20)
                    );
                    self.drop_msg("image refused", why, on);
                    return Ok(());
                }
            },
            // No frame index on the wire: the first image is frame 0, each later one as many
            // frame periods on as its timestamp says (at least one), so a gap keeps the phase.
            // From the frame before in time: the one held for confirmation when this comes
            // at or after it, else the last believed.
            None => self.frames[s]
                .held()
                .filter(|h| t >= h.t)
                .or(self.frames[s].last())
                .map_or(0, |l| {
                    let periods = ((t - l.t) * self.meta.fps).round();
                    l.index
                        .saturating_add(periods.clamp(1.0, u32::MAX as f64) as u32)
                }),
        };
        // In order, one wild value costing itself only (`crate::live::order`): a frame
        // that leaps ahead is published (the engine holds it too) but believed only once
        // the next follows it; what it skipped is counted then.
        let mut prev = self.frames[s].last();
        let checked = self.frames[s].check(FrameStamp { index: frame, t });
        match checked.settled {
            Some(Settled::Confirmed(h)) => {
                if let Some(p) = prev {
                    self.counts.frames_missing += (h.index - p.index - 1) as u64;
                }
                prev = Some(h);
            }
            Some(Settled::Wild(h)) => {
                let why = format!(
                    "sequence {seq} frame {} at {:.6} s leapt ahead and frame {frame} at {t:.6} s came before it",
                    h.index, h.t
                );
                self.drop_msg("wild", why, on);
            }
            None => {}
        }
        match checked.verdict {
            Verdict::Back { last } => {
                let why = if frame <= last.index {
                    format!(
                        "sequence {seq} frame {frame} does not follow frame {}",
                        last.index
                    )
                } else {
                    format!(
                        "sequence {seq} image at {t:.6} s is before the previous at {:.6} s",
                        last.t
                    )
                };
                self.drop_msg("backwards", why, on);
                return Ok(());
            }
            Verdict::Take => {
                if let Some(p) = prev {
                    let missing = (frame - p.index - 1) as u64;
                    self.counts.frames_missing += missing;
                    // A gap in the sample numbers is how `serve` counts lost frames.
                    self.frame_sample += missing;
                }
            }
            Verdict::Hold => {}
        }
        let g = &self.meta.image;
        *sample.user_header_mut() = FrameHeader {
            sequence: seq,
            frame,
            width: g.width,
            height: g.height,
            timestamp_ns: ns,
            sample: self.frame_sample,
            published_ns: ipc::wall_ns(),
        };
        self.frame_sample += 1;
        sample
            .send()
            .map_err(|e| sonocal_igtl::Error::Malformed(format!("sending a frame: {e:?}")))?;
        let _ = self.notifier.notify();
        self.counts.frames += 1;
        Ok(())
    }

    /// Whether an image header describes the dataset's frames.
    fn image_fits(&self, img: &Image<'_>) -> std::result::Result<(), String> {
        let g = &self.meta.image;
        if img.scalar_type != ScalarType::U8 {
            return Err(format!(
                "IMAGE of scalar type {:?}: the frames are 8-bit (uint8)",
                img.scalar_type
            ));
        }
        if img.components != 1 {
            return Err(format!(
                "IMAGE of {} components: the frames are grey (1)",
                img.components
            ));
        }
        let want = [g.width, g.height, 1];
        let size = img.size.map(u32::from);
        if size != want || img.subvolume_size.map(u32::from) != want {
            return Err(format!(
                "IMAGE of {}×{}×{} (subvolume {}×{}×{}): dataset.json's frames are {}×{}",
                size[0],
                size[1],
                size[2],
                img.subvolume_size[0],
                img.subvolume_size[1],
                img.subvolume_size[2],
                g.width,
                g.height
            ));
        }
        if self.src.check_spacing {
            let sp = img.spacing();
            for k in 0..2 {
                let (have, want) = (sp[k] as f64, g.mm_per_px[k]);
                let same = (have - want).abs() <= SPACING_TOLERANCE * want;
                if !same {
                    return Err(format!(
                        "IMAGE spacing {:.6} × {:.6} mm: dataset.json's mm_per_px is {} × {} (a server sending pixels as 1 mm: --trust-dataset-spacing)",
                        sp[0], sp[1], g.mm_per_px[0], g.mm_per_px[1]
                    ));
                }
            }
        }
        Ok(())
    }

    /// A TRANSFORM of the probe device: a tracker sample.
    pub(super) fn transform<R: Read>(
        &mut self,
        reader: &mut Reader<R>,
        h: &Header,
        on: &mut dyn FnMut(BridgeEvent<'_>),
    ) -> sonocal_igtl::Result<()> {
        let body = split_body(h, reader.body()?).map_err(inside)?;
        let m = Transform::decode(body.content).map_err(inside)?.to_rows();
        let seq = sequence_of(&body.metadata, self.src.sequence);
        let pose = seq.and_then(|seq| pose_of(&m).map(|p| (seq, p)));
        let (seq, (q, tr)) = match pose {
            Ok(p) => p,
            Err(why) => {
                self.drop_msg("pose refused", why, on);
                return Ok(());
            }
        };
        let s = seq as usize - 1;
        let ns = h.timestamp_ns();
        let t = ns as f64 * 1e-9;
        let checked = self.poses[s].check(t);
        if let Some(Settled::Wild(h)) = checked.settled {
            let why = format!(
                "sequence {seq} transform at {h:.6} s leapt ahead and the next at {t:.6} s came before it"
            );
            self.drop_msg("wild", why, on);
        }
        if let Verdict::Back { last } = checked.verdict {
            let why = format!(
                "sequence {seq} transform at {t:.6} s is before the previous at {last:.6} s"
            );
            self.drop_msg("backwards", why, on);
            return Ok(());
        }
        let msg = PoseMsg {
            sequence: seq,
            status: 0,
            timestamp_ns: ns,
            sample: self.pose_sample,
            published_ns: ipc::wall_ns(),
            quaternion: q,
            translation: tr,
        };
        self.pose_sample += 1;
        self.pose_pub
            .send_copy(msg)
            .map_err(|e| sonocal_igtl::Error::Malformed(format!("sending a pose: {e:?}")))?;
        let _ = self.notifier.notify();
        self.counts.poses += 1;
        Ok(())
    }
}
