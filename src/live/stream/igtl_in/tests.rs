//! The bridge fed crafted and mutated streams (the bad inputs, each a test): what is
//! dropped is counted with its reason, nothing bad is published, the stream stays in step
//! where it can and the connection is given up where it cannot; nothing panics.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;
use proptest::prelude::*;
use sonocal_igtl::{
    encode_message, timestamp_from_nanos, Envelope, Image, Name, ScalarType, Transform,
};
use sonocal_ipc::FrameHeader;

const W: u16 = 64;
const H: u16 = 48;

fn meta() -> DatasetMeta {
    let mut m = DatasetMeta::paper_default();
    m.image.width = W as u32;
    m.image.height = H as u32;
    m
}

fn source() -> IgtlSource {
    IgtlSource::plus_server("")
}

/// What an image message is made of, to be spoiled one field at a time.
#[derive(Clone)]
struct Img {
    version: u16,
    device: &'static str,
    scalar: ScalarType,
    components: u8,
    size: [u16; 3],
    spacing: f32,
    t_ns: u64,
    frame: Option<u32>,
}

impl Default for Img {
    fn default() -> Self {
        Img {
            version: 2,
            device: "Image_Reference",
            scalar: ScalarType::U8,
            components: 1,
            size: [W, H, 1],
            spacing: 0.1148,
            t_ns: 1_000_000_000,
            frame: Some(0),
        }
    }
}

fn image(i: &Img) -> Vec<u8> {
    let n = i.size.iter().map(|&v| v as usize).product::<usize>()
        * i.components as usize
        * i.scalar.size();
    let pixels: Vec<u8> = (0..n).map(|k| (k % 253) as u8).collect();
    let msg = Image {
        components: i.components,
        scalar_type: i.scalar,
        size: i.size,
        subvolume_size: i.size,
        ..Image::grey8(W, H, [i.spacing; 2], [0.0; 3], &pixels)
    };
    let frame = i.frame.map(|f| f.to_string());
    let meta: Vec<Meta<'_>> = frame
        .iter()
        .map(|f| Meta {
            key: b"SonocalFrame",
            encoding: 3,
            value: f.as_bytes(),
        })
        .collect();
    let env = Envelope {
        version: i.version,
        type_name: Name::new("IMAGE").unwrap(),
        device_name: Name::new(i.device).unwrap(),
        timestamp: timestamp_from_nanos(i.t_ns),
        msg_id: 0,
        metadata: (i.version >= 2).then_some(&meta[..]),
    };
    let mut out = Vec::new();
    encode_message(&mut out, &env, |o| msg.encode(o)).unwrap();
    out
}

fn transform(t_ns: u64, m: [f32; 12]) -> Vec<u8> {
    let env = Envelope {
        version: 1,
        type_name: Name::new("TRANSFORM").unwrap(),
        device_name: Name::new("ProbeToTracker").unwrap(),
        timestamp: timestamp_from_nanos(t_ns),
        msg_id: 0,
        metadata: None,
    };
    let mut out = Vec::new();
    encode_message(&mut out, &env, |o| Transform(m).encode(o)).unwrap();
    out
}

const IDENTITY: [f32; 12] = [
    1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 10.0, 20.0, 30.0,
];

/// Runs the bridge over `stream` as one connection; returns how it ended, the counts and
/// the frames and poses a subscriber received.
fn run_with(
    src: &IgtlSource,
    stream: &[u8],
) -> (
    std::result::Result<(), String>,
    BridgeCounts,
    Vec<FrameHeader>,
    usize,
    Vec<String>,
) {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let k = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let names = Names::new(&format!("sonocal-test-{}/bridge-{k}", std::process::id()));
    let node = ipc::node("sonocal-bridge-test").unwrap();
    let meta = meta();
    let frames = ipc::frames_service(&node, &names).unwrap();
    let poses = ipc::poses_service(&node, &names).unwrap();
    let fsub = frames.subscriber_builder().create().unwrap();
    let psub = poses.subscriber_builder().create().unwrap();
    let mut bridge = Bridge::open(&meta, src, &node, &names).unwrap();
    let mut said = Vec::new();
    let mut reader = Reader::new(stream, BODY_LIMIT);
    let end = match bridge.run(&mut reader, &mut |e| {
        if let BridgeEvent::Dropped { kind, why, .. } = e {
            said.push(format!("{kind}: {why}"));
        }
    }) {
        End::Stop => Err("stopped".to_string()),
        End::Lost(why) if why == "the server closed the connection" => Ok(()),
        End::Lost(why) => Err(why),
    };
    let mut got = Vec::new();
    while let Some(s) = fsub.receive().unwrap() {
        assert_eq!(s.payload().len(), W as usize * H as usize);
        got.push(*s.user_header());
    }
    let mut n_poses = 0;
    while psub.receive().unwrap().is_some() {
        n_poses += 1;
    }
    (end, bridge.counts, got, n_poses, said)
}

fn run(
    stream: &[u8],
) -> (
    std::result::Result<(), String>,
    BridgeCounts,
    Vec<FrameHeader>,
    usize,
    Vec<String>,
) {
    run_with(&source(), stream)
}

#[test]
fn good_messages_are_published_with_their_frame_and_time() {
    let mut s = transform(900_000_000, IDENTITY);
    s.extend(image(&Img::default()));
    s.extend(image(&Img {
        frame: Some(1),
        t_ns: 1_033_333_333,
        ..Img::default()
    }));
    let (end, c, frames, poses, _) = run(&s);
    assert_eq!(end, Ok(()));
    assert_eq!((c.frames, c.poses, poses), (2, 1, 1));
    assert_eq!(frames[1].frame, 1);
    assert_eq!(frames[1].timestamp_ns, 1_033_333_333);
    assert_eq!((frames[0].width, frames[0].height), (W as u32, H as u32));
}

#[test]
fn a_wrong_crc_drops_the_message_and_counts_it() {
    let mut bad = image(&Img::default());
    let k = bad.len() - 100;
    bad[k] ^= 0x5A;
    let mut s = bad;
    s.extend(image(&Img {
        frame: Some(1),
        ..Img::default()
    }));
    let (end, c, frames, _, said) = run(&s);
    assert_eq!(end, Ok(()), "the stream stays in step");
    assert_eq!(c.crc_failures, 1);
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].frame, 1);
    assert!(said[0].contains("CRC"), "{said:?}");
}

#[test]
fn a_body_above_the_limit_is_refused_before_reading_and_the_connection_reset() {
    let mut s = image(&Img::default());
    s[42..50].copy_from_slice(&(BODY_LIMIT + 1).to_be_bytes());
    let (end, c, frames, _, _) = run(&s);
    let why = end.unwrap_err();
    assert!(why.contains("cannot be followed"), "{why}");
    assert_eq!((c.malformed, frames.len()), (1, 0));
}

#[test]
fn a_body_beyond_the_data_ends_the_connection_cleanly() {
    // A message cut short, then the end of the stream: given up (and reconnected by the
    // caller), nothing published.
    let mut s = image(&Img::default());
    s.truncate(s.len() / 2);
    let (end, c, frames, _, _) = run(&s);
    assert!(end.unwrap_err().contains("ended inside"));
    assert_eq!((c.frames, frames.len()), (0, 0));
    // A header cut short too.
    let (end, ..) = run(&image(&Img::default())[..30]);
    assert!(end.unwrap_err().contains("ended inside"));
}

#[test]
fn images_that_are_not_the_datasets_frames_are_refused_with_the_reason() {
    let cases: [(Img, &str); 5] = [
        (
            Img {
                scalar: ScalarType::U16,
                ..Img::default()
            },
            "scalar type",
        ),
        (
            Img {
                components: 3,
                ..Img::default()
            },
            "3 components",
        ),
        (
            Img {
                size: [W, H + 1, 1],
                ..Img::default()
            },
            "dataset.json's frames are 64×48",
        ),
        (
            Img {
                size: [W, H, 2],
                ..Img::default()
            },
            "64×48×2",
        ),
        (
            Img {
                spacing: 0.2,
                ..Img::default()
            },
            "spacing",
        ),
    ];
    for (img, reason) in cases {
        let (end, c, frames, _, said) = run(&image(&img));
        assert_eq!(end, Ok(()));
        assert_eq!((c.refused_images, frames.len()), (1, 0), "{reason}");
        assert!(said[0].contains(reason), "{said:?} lacks {reason:?}");
    }
    // The spacing is not checked when told to trust dataset.json.
    let src = IgtlSource {
        check_spacing: false,
        ..source()
    };
    let (_, c, frames, ..) = run_with(
        &src,
        &image(&Img {
            spacing: 1.0,
            ..Img::default()
        }),
    );
    assert_eq!((c.refused_images, frames.len()), (0, 1));
}

#[test]
fn device_names_are_read_up_to_their_nul_or_all_twenty_bytes() {
    // Bytes after the NUL are not part of the name.
    let mut s = image(&Img::default());
    s[14 + "Image_Reference".len() + 1] = b'x';
    // A name of exactly 20 characters has no NUL at all.
    let twenty = "ABCDEFGHIJKLMNOPQRST";
    s.extend(image(&Img {
        device: twenty,
        frame: Some(1),
        ..Img::default()
    }));
    let (end, c, frames, ..) = run(&s);
    assert_eq!(end, Ok(()));
    assert_eq!(
        (frames.len(), c.ignored),
        (1, 1),
        "the second is another device's"
    );
    let src = IgtlSource {
        image_device: twenty.into(),
        ..source()
    };
    let (_, c, frames, ..) = run_with(&src, &s);
    assert_eq!((frames.len(), c.ignored), (1, 1));
    assert_eq!(frames[0].frame, 1);
}

#[test]
fn timestamps_going_backwards_are_counted_and_the_sample_rejected() {
    // Two in order (the first of a stream is believed once the second follows it), then
    // one before them.
    let mut s = transform(1_950_000_000, IDENTITY);
    s.extend(transform(2_000_000_000, IDENTITY));
    s.extend(transform(1_000_000_000, IDENTITY));
    s.extend(image(&Img {
        t_ns: 2_966_666_667,
        ..Img::default()
    }));
    s.extend(image(&Img {
        t_ns: 3_000_000_000,
        frame: Some(1),
        ..Img::default()
    }));
    s.extend(image(&Img {
        t_ns: 2_500_000_000,
        frame: Some(2),
        ..Img::default()
    }));
    let (end, c, frames, poses, said) = run(&s);
    assert_eq!(end, Ok(()));
    assert_eq!((c.backwards, c.poses, poses, frames.len()), (2, 2, 2, 2));
    assert!(
        said.iter().all(|w| w.contains("before the previous")),
        "{said:?}"
    );
}

/// One message stamped 4294967295.5 s, or numbered frame 2³²−1, costs that message only:
/// it is published (the engine holds and drops it too) but not believed, and the valid
/// messages after it are not taken for going back (all 60 of them were dropped, across
/// reconnects, until restarted).
#[test]
fn one_wild_timestamp_or_frame_index_costs_that_message_only() {
    let mut s = Vec::new();
    for k in 0..10u64 {
        if k == 4 {
            s.extend(transform(4_294_967_295_500_000_000, IDENTITY));
        }
        s.extend(transform(1_000_000_000 + k * 16_666_667, IDENTITY));
    }
    for k in 0..6u32 {
        let t_ns = 1_000_000_000 + k as u64 * 33_333_333;
        if k == 3 {
            s.extend(image(&Img {
                frame: Some(u32::MAX),
                t_ns,
                ..Img::default()
            }));
        }
        s.extend(image(&Img {
            frame: Some(k),
            t_ns,
            ..Img::default()
        }));
    }
    let (end, c, frames, poses, said) = run(&s);
    assert_eq!(end, Ok(()));
    assert_eq!((c.backwards, c.wild), (0, 2), "{said:?}");
    assert_eq!((c.poses, poses), (11, 11));
    assert_eq!(frames.len(), 7);
    assert_eq!(c.frames_missing, 0, "a wild index is no gap");
    assert!(frames.last().is_some_and(|f| f.frame == 5 && f.sample == 6));
}

#[test]
fn unknown_types_and_bad_transforms_are_skipped_and_counted() {
    let env = Envelope {
        version: 1,
        type_name: Name::new("NOT_A_TYPE").unwrap(),
        device_name: Name::new("x").unwrap(),
        timestamp: 0,
        msg_id: 0,
        metadata: None,
    };
    let mut s = Vec::new();
    encode_message(&mut s, &env, |o| o.extend_from_slice(&[7u8; 33])).unwrap();
    let mut sheared = IDENTITY;
    sheared[1] = 0.3;
    s.extend(transform(1, sheared));
    s.extend(transform(2, [f32::NAN; 12]));
    s.extend(transform(3, IDENTITY));
    let (end, c, _, poses, _) = run(&s);
    assert_eq!(end, Ok(()));
    assert_eq!((c.unknown_types, c.refused_poses, poses), (1, 2, 1));
}

#[test]
fn frames_without_an_index_are_numbered_by_their_timestamps() {
    let period = 1e9 / 30.0;
    let mut s = Vec::new();
    for k in [0u64, 1, 2, 5] {
        s.extend(image(&Img {
            version: 1,
            frame: None,
            t_ns: 1_000_000_000 + (k as f64 * period) as u64 + 700,
            ..Img::default()
        }));
    }
    let (_, c, frames, ..) = run(&s);
    let got: Vec<u32> = frames.iter().map(|f| f.frame).collect();
    assert_eq!(got, [0, 1, 2, 5]);
    assert_eq!(c.frames_missing, 2);
    // The sample numbers skip the missing frames: `serve` counts them as lost.
    assert_eq!(frames[3].sample, 5);
}

/// A good stream of every kind of message, to be mutated.
fn good_stream() -> Vec<u8> {
    let mut s = transform(900_000_000, IDENTITY);
    for k in 0..3u32 {
        s.extend(image(&Img {
            version: if k == 1 { 1 } else { 2 },
            frame: Some(k),
            t_ns: 1_000_000_000 + k as u64 * 33_333_333,
            ..Img::default()
        }));
        s.extend(transform(1_010_000_000 + k as u64 * 33_333_333, IDENTITY));
    }
    s
}

fn cases() -> u32 {
    std::env::var("SONOCAL_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64)
}

proptest! {
    // Few cases in the suite; `SONOCAL_FUZZ_CASES=10000` for a soak.
    #![proptest_config(ProptestConfig::with_cases(cases()))]

    /// Random bytes changed, cut out or inserted anywhere (headers included): the bridge
    /// never panics, publishes only frames of the dataset's size, and never more frames
    /// or poses than the stream held.
    #[test]
    fn mutated_streams_never_panic_or_publish_garbage(
        edits in proptest::collection::vec((any::<u32>(), any::<u8>(), 0u8..3), 1..8),
    ) {
        let mut s = good_stream();
        for (at, byte, how) in edits {
            if s.is_empty() {
                break;
            }
            let at = at as usize % s.len();
            match how {
                0 => s[at] ^= byte | 1,
                1 => { s.remove(at); }
                _ => s.insert(at, byte),
            }
        }
        let (_, c, frames, poses, _) = run(&s);
        prop_assert!(frames.len() <= 3 && poses <= 4);
        prop_assert_eq!(c.frames as usize, frames.len());
        prop_assert_eq!(c.poses as usize, poses);
    }
}
