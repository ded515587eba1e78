//! Tests of the bag reader and writer: round trips, hand-made bags with
//! one defect each, and corruption anywhere.

use super::*;
use crate::bag::proto::{PoseInFrame, RawImage};
use crate::bag::{BagWriter, MONO8, WORLD_FRAME};
use crate::rig_file::CameraConfig;
use crate::track::image::ImageView;
use nalgebra::Vector3;
use prost::Message as _;
use std::sync::atomic::{AtomicUsize, Ordering};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A unique file in the temp dir, removed on drop.
struct TempBag(PathBuf);

impl TempBag {
    fn new(tag: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let name = format!("spherevo-bag-{}-{n}-{tag}.mcap", std::process::id());
        Self(std::env::temp_dir().join(name))
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempBag {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The built-in rig with small images, a different width per camera (so a
/// camera mix-up shows).
fn small_rig() -> RigConfig {
    let mut rig = RigConfig::builtin_uav();
    for (i, c) in rig.cameras.iter_mut().enumerate() {
        c.width = 32 + 8 * i as u32;
        c.height = 24;
        c.fx = 30.0;
        c.fy = 30.0;
        c.cx = c.width as f64 / 2.0;
        c.cy = 12.0;
    }
    rig
}

fn test_image(cam: &CameraConfig, cam_i: usize, set: usize) -> GrayImage {
    GrayImage::from_fn(cam.width as usize, cam.height as usize, |x, y| {
        (x * 7 + y * 13 + cam_i * 50 + set * 3) as u8
    })
}

fn test_pose(set: usize) -> Isometry3<f64> {
    let s = set as f64;
    Isometry3::new(
        Vector3::new(0.1 * s, -0.2 * s, 0.05 * s),
        Vector3::new(0.01 * s, 0.02, -0.03 * s),
    )
}

const T0: u64 = 1_700_000_000_123_456_789;
const DT: u64 = 33_333_333;

fn write_bag(path: &Path, rig: &RigConfig, sets: usize, ground_truth: bool) {
    let mut w = BagWriter::create(path, rig).unwrap();
    for s in 0..sets {
        let imgs: Vec<GrayImage> = rig
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| test_image(c, i, s))
            .collect();
        let views: Vec<ImageView> = imgs.iter().map(|i| i.view()).collect();
        let gt = ground_truth.then(|| test_pose(s));
        w.write_frame_set(T0 + s as u64 * DT, &views, gt.as_ref())
            .unwrap();
    }
    assert_eq!(w.finish().unwrap(), sets as u64);
}

fn read_all(path: &Path) -> Vec<Result<FrameSetRecord, BagError>> {
    let reader = BagReader::open(path).unwrap_or_else(|e| panic!("{e}"));
    // take(): a hang would show as a failed count, not a stuck test.
    reader.frame_sets().unwrap().take(1000).collect()
}

fn open_err(path: &Path) -> BagError {
    match BagReader::open(path) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => {
            assert!(e.to_string().contains(&*path.to_string_lossy()), "{e}");
            e
        }
    }
}

#[test]
fn round_trip_with_ground_truth() {
    let bag = TempBag::new("roundtrip");
    let rig = small_rig();
    write_bag(bag.path(), &rig, 5, true);
    let reader = BagReader::open(bag.path()).unwrap();
    assert_eq!(reader.rig(), &rig);
    assert_eq!(reader.camera_count(), 3);
    assert_eq!(reader.frame_set_count(), 5);
    assert!(reader.has_ground_truth());
    assert_eq!(reader.time_range_ns(), Some((T0, T0 + 4 * DT)));
    let sets: Vec<FrameSetRecord> = reader.frame_sets().unwrap().map(Result::unwrap).collect();
    assert_eq!(sets.len(), 5);
    for (s, set) in sets.iter().enumerate() {
        assert_eq!(set.timestamp_ns, T0 + s as u64 * DT);
        assert_eq!(set.images.len(), 3);
        for (i, img) in set.images.iter().enumerate() {
            assert_eq!(
                img,
                &test_image(&rig.cameras[i], i, s),
                "set {s} camera {i}"
            );
        }
        let gt = set.ground_truth.unwrap();
        let want = test_pose(s);
        assert!((gt.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!(gt.rotation.angle_to(&want.rotation) < 1e-12);
    }
    // A second pass reads the same.
    let again: Vec<FrameSetRecord> = reader.frame_sets().unwrap().map(Result::unwrap).collect();
    assert_eq!(again, sets);
}

#[test]
fn recorded_bag_without_ground_truth_and_strided_input() {
    let bag = TempBag::new("recorded");
    let rig = small_rig();
    let mut w = BagWriter::create(bag.path(), &rig).unwrap();
    // Camera buffers with padded rows (stride > width), as V4L2 gives.
    let padded: Vec<GrayImage> = rig
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let (wd, h) = (c.width as usize, c.height as usize);
            let stride = wd + 5;
            let base = test_image(c, i, 0);
            let mut data = vec![0xEEu8; stride * h];
            for y in 0..h {
                data[y * stride..y * stride + wd].copy_from_slice(base.row(y));
            }
            GrayImage::from_vec(wd, h, stride, data).unwrap()
        })
        .collect();
    let views: Vec<ImageView> = padded.iter().map(|i| i.view()).collect();
    w.write_frame_set(T0, &views, None).unwrap();
    assert_eq!(w.frame_sets_written(), 1);
    w.finish().unwrap();
    let reader = BagReader::open(bag.path()).unwrap();
    assert!(!reader.has_ground_truth());
    let sets: Vec<_> = reader.frame_sets().unwrap().map(Result::unwrap).collect();
    assert_eq!(sets.len(), 1);
    assert_eq!(sets[0].ground_truth, None);
    for (i, img) in sets[0].images.iter().enumerate() {
        assert_eq!(img.stride(), img.width(), "rows are packed");
        assert_eq!(img, &test_image(&rig.cameras[i], i, 0));
    }
}

#[test]
fn empty_bag_opens_and_yields_nothing() {
    let bag = TempBag::new("empty");
    write_bag(bag.path(), &small_rig(), 0, false);
    let reader = BagReader::open(bag.path()).unwrap();
    assert_eq!(reader.frame_set_count(), 0);
    assert_eq!(reader.time_range_ns(), None);
    assert_eq!(reader.frame_sets().unwrap().count(), 0);
}

#[test]
fn writer_rejects_bad_sets_and_the_bag_stays_valid() {
    let bag = TempBag::new("writer-rejects");
    let rig = small_rig();
    let mut w = BagWriter::create(bag.path(), &rig).unwrap();
    let imgs: Vec<GrayImage> = rig
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| test_image(c, i, 0))
        .collect();
    let views: Vec<ImageView> = imgs.iter().map(|i| i.view()).collect();
    w.write_frame_set(T0, &views, None).unwrap();
    let is_invalid = |r: Result<(), BagError>| matches!(r, Err(BagError::InvalidInput { .. }));
    // Too few images.
    assert!(is_invalid(w.write_frame_set(T0 + DT, &views[..2], None)));
    // Same or earlier timestamp.
    assert!(is_invalid(w.write_frame_set(T0, &views, None)));
    assert!(is_invalid(w.write_frame_set(T0 - 1, &views, None)));
    // Wrong size (camera 0's image given for camera 1).
    let swapped = [views[0], views[0], views[2]];
    let e = w.write_frame_set(T0 + DT, &swapped, None).unwrap_err();
    assert!(e.to_string().contains(&rig.cameras[1].name), "{e}");
    // Non-finite pose.
    let mut nan = test_pose(1);
    nan.translation.vector.x = f64::NAN;
    assert!(is_invalid(w.write_frame_set(T0 + DT, &views, Some(&nan))));
    w.write_frame_set(T0 + DT, &views, Some(&test_pose(1)))
        .unwrap();
    assert_eq!(w.finish().unwrap(), 2);
    let sets = read_all(bag.path());
    assert_eq!(sets.len(), 2);
    assert!(sets.iter().all(Result::is_ok));
    // An invalid rig is refused before the file is created.
    let mut bad_rig = small_rig();
    bad_rig.cameras[1].name = bad_rig.cameras[0].name.clone();
    let other = TempBag::new("writer-bad-rig");
    assert!(matches!(
        BagWriter::create(other.path(), &bad_rig),
        Err(BagError::InvalidRig { .. })
    ));
    assert!(!other.path().exists());
}

#[test]
fn truncated_bags_are_reported() {
    let bag = TempBag::new("full");
    write_bag(bag.path(), &small_rig(), 3, true);
    let bytes = std::fs::read(bag.path()).unwrap();
    let len = bytes.len();
    let cut = TempBag::new("truncated");
    for keep in [
        0,
        3,
        8,
        20,
        100,
        len / 3,
        len / 2,
        len - 40,
        len - 37,
        len - 8,
        len - 1,
    ] {
        std::fs::write(cut.path(), &bytes[..keep]).unwrap();
        let e = open_err(cut.path());
        assert!(matches!(e, BagError::Truncated { .. }), "keep {keep}: {e}");
    }
}

/// xorshift64: deterministic garbage.
fn garbage(n: usize, mut seed: u64) -> Vec<u8> {
    (0..n)
        .map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed as u8
        })
        .collect()
}

#[test]
fn garbage_files_are_reported() {
    let f = TempBag::new("garbage");
    std::fs::write(f.path(), garbage(10_000, 1)).unwrap();
    assert!(matches!(open_err(f.path()), BagError::NotMcap { .. }));
    std::fs::write(f.path(), "[[cameras]]\nname = \"front\"\n").unwrap();
    assert!(matches!(open_err(f.path()), BagError::NotMcap { .. }));
    // Magic, garbage, then a footer whose summary offset is garbage.
    let mut bytes = MAGIC.to_vec();
    bytes.extend(garbage(5_000, 2));
    bytes.push(op::FOOTER);
    bytes.extend(20u64.to_le_bytes());
    bytes.extend(u64::MAX.to_le_bytes());
    bytes.extend(0u64.to_le_bytes());
    bytes.extend(0u32.to_le_bytes());
    bytes.extend(MAGIC);
    std::fs::write(f.path(), &bytes).unwrap();
    assert!(matches!(open_err(f.path()), BagError::Corrupt { .. }));
    // Same, pointing at the garbage (no CRC): records that do not fit.
    let n = bytes.len();
    bytes[n - 8 - 4 - 8 - 8..n - 8 - 4 - 8].copy_from_slice(&100u64.to_le_bytes());
    std::fs::write(f.path(), &bytes).unwrap();
    assert!(matches!(open_err(f.path()), BagError::Corrupt { .. }));
    // A missing file.
    let missing = TempBag::new("missing");
    assert!(matches!(open_err(missing.path()), BagError::Io { .. }));
}

#[test]
fn corrupted_summary_and_chunk_are_reported() {
    let bag = TempBag::new("good");
    write_bag(bag.path(), &small_rig(), 3, true);
    let bytes = std::fs::read(bag.path()).unwrap();
    let n = bytes.len();
    let summary_start = u64_at(&bytes, n - 37 + 9) as usize;
    let bad = TempBag::new("bad");

    let mut b = bytes.clone();
    b[summary_start + 20] ^= 0x40;
    std::fs::write(bad.path(), &b).unwrap();
    let e = open_err(bad.path());
    assert!(
        matches!(e, BagError::Corrupt { .. }) && e.to_string().contains("CRC"),
        "{e}"
    );

    // Garbage in the middle of the first chunk's compressed records: the
    // bag opens (its summary is intact), reading reports the chunk.
    let chunk = BagReader::open(bag.path()).unwrap().chunks[0].clone();
    let mid = (chunk.index.chunk_start_offset + chunk.index.chunk_length / 2) as usize;
    let mut b = bytes.clone();
    b[mid..mid + 16].copy_from_slice(&garbage(16, 3));
    std::fs::write(bad.path(), &b).unwrap();
    let items = read_all(bad.path());
    let last = items.last().unwrap();
    match last {
        Err(BagError::Corrupt { detail, .. }) => {
            assert!(
                detail.contains(&format!("chunk at byte {}", chunk.index.chunk_start_offset)),
                "{detail}"
            )
        }
        other => panic!("{other:?}"),
    }
    assert!(items[..items.len() - 1].iter().all(Result::is_ok));
}

/// Overwrites 8 bytes at many places: every result is an error (at open
/// or while reading), or exactly the original frame sets (the bytes hit
/// were unused: header strings, message indexes, ...). Never a panic, a
/// hang or silently different data.
#[test]
fn corruption_anywhere_is_an_error_or_harmless() {
    use std::io::Write;
    let bag = TempBag::new("sweep");
    write_bag(bag.path(), &small_rig(), 3, true);
    let bytes = std::fs::read(bag.path()).unwrap();
    let original: Vec<FrameSetRecord> = read_all(bag.path())
        .into_iter()
        .map(Result::unwrap)
        .collect();
    // Patch in place (rewriting the whole file is slow on some file systems).
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(bag.path())
        .unwrap();
    let mut patch = |at: usize, data: &[u8]| {
        file.seek(SeekFrom::Start(at as u64)).unwrap();
        file.write_all(data).unwrap();
    };
    let (mut errors, mut harmless) = (0, 0);
    for at in (0..bytes.len() - 8).step_by(bytes.len() / 300 + 1) {
        let bad: Vec<u8> = (0..8).map(|k| bytes[at + k] ^ 0xA5 ^ k as u8).collect();
        patch(at, &bad);
        let items: Vec<_> = match BagReader::open(bag.path()).and_then(|r| r.frame_sets()) {
            Ok(iter) => iter.take(100).collect(),
            Err(e) => vec![Err(e)],
        };
        patch(at, &bytes[at..at + 8]);
        if items.iter().any(Result::is_err) {
            errors += 1;
        } else {
            let sets: Vec<FrameSetRecord> = items.into_iter().map(Result::unwrap).collect();
            assert_eq!(
                sets, original,
                "corruption at byte {at} changed the data silently"
            );
            harmless += 1;
        }
    }
    assert!(errors > 100, "{errors} errors, {harmless} harmless");
    assert_eq!(std::fs::read(bag.path()).unwrap(), bytes);
}

/// A hand-made channel for [`raw_bag`].
struct RawChannel {
    topic: String,
    schema: &'static str,
    schema_data: Vec<u8>,
    message_encoding: &'static str,
}

fn image_channel(i: usize) -> RawChannel {
    RawChannel {
        topic: image_topic(i),
        schema: proto::RAW_IMAGE_SCHEMA,
        schema_data: proto::raw_image_descriptor_set(),
        message_encoding: PROTOBUF,
    }
}

fn ground_truth_channel() -> RawChannel {
    RawChannel {
        topic: GROUND_TRUTH_TOPIC.into(),
        schema: proto::POSE_IN_FRAME_SCHEMA,
        schema_data: proto::pose_in_frame_descriptor_set(),
        message_encoding: PROTOBUF,
    }
}

/// Writes a bag by hand with the `mcap` writer: an optional rig.toml,
/// `channels`, and `messages` as (channel index, log time, bytes) in
/// file order.
fn raw_bag(
    path: &Path,
    rig_toml: Option<&str>,
    channels: &[RawChannel],
    messages: &[(usize, u64, Vec<u8>)],
    options: mcap::WriteOptions,
) {
    let file = std::io::BufWriter::new(File::create(path).unwrap());
    let mut w = options.create(file).unwrap();
    if let Some(text) = rig_toml {
        w.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: RIG_ATTACHMENT.into(),
            media_type: "application/toml".into(),
            data: text.as_bytes().into(),
        })
        .unwrap();
    }
    let ids: Vec<u16> = channels
        .iter()
        .map(|c| {
            let schema = w.add_schema(c.schema, PROTOBUF, &c.schema_data).unwrap();
            w.add_channel(schema, &c.topic, c.message_encoding, &Default::default())
                .unwrap()
        })
        .collect();
    for (seq, (ch, t, data)) in messages.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: ids[*ch],
            sequence: seq as u32,
            log_time: *t,
            publish_time: *t,
        };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
}

/// A correct image message of camera `i` at `t`, changed by `edit`.
fn image_msg(rig: &RigConfig, i: usize, t: u64, edit: impl FnOnce(&mut RawImage)) -> Vec<u8> {
    let c = &rig.cameras[i];
    let img = test_image(c, i, 0);
    let mut msg = RawImage {
        timestamp: Some(proto::timestamp_from_ns(t)),
        frame_id: c.name.clone(),
        width: c.width,
        height: c.height,
        encoding: MONO8.into(),
        step: c.width,
        data: img.data().to_vec(),
    };
    edit(&mut msg);
    msg.encode_to_vec()
}

fn pose_msg(t: u64, frame_id: &str) -> Vec<u8> {
    PoseInFrame {
        timestamp: Some(proto::timestamp_from_ns(t)),
        frame_id: frame_id.into(),
        pose: Some(proto::Pose {
            position: Some(proto::Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            }),
            orientation: Some(proto::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
    }
    .encode_to_vec()
}

/// Three complete sets at T0, T0+DT, T0+2DT (camera-major order per set).
fn good_messages(rig: &RigConfig) -> Vec<(usize, u64, Vec<u8>)> {
    let mut m = Vec::new();
    for s in 0..3u64 {
        for i in 0..3 {
            let t = T0 + s * DT;
            m.push((i, t, image_msg(rig, i, t, |_| {})));
        }
    }
    m
}

fn three_cameras() -> Vec<RawChannel> {
    (0..3).map(image_channel).collect()
}

#[test]
fn hand_made_good_bag_reads() {
    let rig = small_rig();
    let bag = TempBag::new("handmade");
    let toml = rig.to_toml_string();
    raw_bag(
        bag.path(),
        Some(&toml),
        &three_cameras(),
        &good_messages(&rig),
        Default::default(),
    );
    let items = read_all(bag.path());
    assert_eq!(items.len(), 3);
    assert!(items.iter().all(Result::is_ok));
}

#[test]
fn missing_or_extra_channel_is_named() {
    let rig = small_rig();
    let toml = rig.to_toml_string();
    let bag = TempBag::new("missing-channel");
    let msgs: Vec<_> = good_messages(&rig)
        .into_iter()
        .filter(|m| m.0 < 2)
        .collect();
    raw_bag(
        bag.path(),
        Some(&toml),
        &three_cameras()[..2],
        &msgs,
        Default::default(),
    );
    match open_err(bag.path()) {
        BagError::MissingChannel { topic, .. } => assert_eq!(topic, "/cam2/image"),
        e => panic!("{e}"),
    }
    let mut channels = three_cameras();
    channels.push(image_channel(3));
    raw_bag(
        bag.path(),
        Some(&toml),
        &channels,
        &good_messages(&rig),
        Default::default(),
    );
    match open_err(bag.path()) {
        BagError::BadChannel { topic, .. } => assert_eq!(topic, "/cam3/image"),
        e => panic!("{e}"),
    }
}

#[test]
fn wrong_schema_or_message_encoding_is_named() {
    let rig = small_rig();
    let toml = rig.to_toml_string();
    let bag = TempBag::new("bad-schema");
    type Edit = fn(&mut RawChannel);
    let cases: [(&str, Edit); 4] = [
        ("schema name", |c| c.schema = "foxglove.CompressedImage"),
        ("message encoding", |c| c.message_encoding = "json"),
        ("schema data", |c| {
            c.schema_data = b"not a descriptor".to_vec()
        }),
        ("pose schema for images", |c| {
            c.schema_data = proto::pose_in_frame_descriptor_set()
        }),
    ];
    for (what, edit) in cases {
        let mut channels = three_cameras();
        edit(&mut channels[1]);
        raw_bag(
            bag.path(),
            Some(&toml),
            &channels,
            &good_messages(&rig),
            Default::default(),
        );
        match open_err(bag.path()) {
            BagError::BadChannel { topic, .. } => assert_eq!(topic, "/cam1/image", "{what}"),
            e => panic!("{what}: {e}"),
        }
    }
    // A ground-truth channel with the image schema.
    let mut channels = three_cameras();
    let mut gt = ground_truth_channel();
    gt.schema = proto::RAW_IMAGE_SCHEMA;
    channels.push(gt);
    raw_bag(
        bag.path(),
        Some(&toml),
        &channels,
        &good_messages(&rig),
        Default::default(),
    );
    assert!(
        matches!(open_err(bag.path()), BagError::BadChannel { topic, .. } if topic == GROUND_TRUTH_TOPIC)
    );
}

#[test]
fn missing_or_invalid_rig_is_named() {
    let rig = small_rig();
    let bag = TempBag::new("rig");
    raw_bag(
        bag.path(),
        None,
        &three_cameras(),
        &good_messages(&rig),
        Default::default(),
    );
    assert!(matches!(open_err(bag.path()), BagError::MissingRig { .. }));

    raw_bag(
        bag.path(),
        Some("[[cameras]\nname ="),
        &three_cameras(),
        &[],
        Default::default(),
    );
    let e = open_err(bag.path());
    assert!(matches!(e, BagError::InvalidRig { .. }), "{e}");
    assert!(e.to_string().contains("#rig.toml"), "{e}");

    let mut broken = rig.clone();
    broken.cameras[0].rotation_rig_cam[0][0] = 2.0;
    let bad_rotation = broken.to_toml_string();
    raw_bag(
        bag.path(),
        Some(&bad_rotation),
        &three_cameras(),
        &[],
        Default::default(),
    );
    match open_err(bag.path()) {
        BagError::InvalidRig { source, .. } => {
            assert_eq!(source.key, "cameras[0].rotation_rig_cam", "{source}")
        }
        e => panic!("{e}"),
    }

    raw_bag(
        bag.path(),
        Some("\u{0}\u{ff}"),
        &three_cameras(),
        &[],
        Default::default(),
    );
    let mut b = std::fs::read(bag.path()).unwrap();
    // Make the attachment invalid UTF-8 (and zero its CRC, which then goes unchecked).
    let p = b.windows(3).position(|w| w == [0u8, 0xC3, 0xBF]).unwrap();
    b[p + 1] = 0xFF;
    b[p + 2] = 0xFE;
    b[p + 3..p + 7].copy_from_slice(&[0; 4]);
    std::fs::write(bag.path(), &b).unwrap();
    let e = open_err(bag.path());
    assert!(e.to_string().contains("UTF-8"), "{e}");
}

/// Reads a hand-made bag whose set 1 (t = T0 + DT) message of camera 1 is
/// edited, and returns the error reported for it.
fn bad_message_error(edit: impl FnOnce(&mut RawImage)) -> BagError {
    let rig = small_rig();
    let bag = TempBag::new("bad-message");
    let mut msgs = good_messages(&rig);
    msgs[4] = (1, T0 + DT, image_msg(&rig, 1, T0 + DT, edit));
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    assert_eq!(items.len(), 2, "set 0, then the error, then nothing");
    assert!(items[0].is_ok());
    match items.into_iter().nth(1) {
        Some(Err(e)) => {
            let text = e.to_string();
            assert!(text.contains(&*bag.path().to_string_lossy()), "{text}");
            assert!(
                text.contains(&format!("/cam1/image message #1 (log time {} ns)", T0 + DT)),
                "{text}"
            );
            e
        }
        other => panic!("{other:?}"),
    }
}

fn detail_of(e: BagError) -> String {
    match e {
        BagError::BadMessage { detail, .. } => detail,
        e => panic!("{e}"),
    }
}

#[test]
fn bad_messages_are_named() {
    let d = detail_of(bad_message_error(|m| m.encoding = "rgb8".into()));
    assert!(d.contains("rgb8") && d.contains("mono8"), "{d}");
    let d = detail_of(bad_message_error(|m| {
        m.data.pop();
    }));
    assert!(d.contains("bytes"), "{d}");
    let d = detail_of(bad_message_error(|m| m.step += 2));
    assert!(d.contains("step * height"), "{d}");
    let d = detail_of(bad_message_error(|m| m.step -= 1));
    assert!(d.contains("smaller than the width"), "{d}");
    let d = detail_of(bad_message_error(|m| {
        m.width = 8;
        m.step = 8;
        m.data.truncate(8 * 24);
    }));
    assert!(d.contains("rig.toml says"), "{d}");
    let d = detail_of(bad_message_error(|m| m.frame_id = "left".into()));
    assert!(d.contains("frame_id"), "{d}");
    let d = detail_of(bad_message_error(|m| {
        m.timestamp = Some(proto::timestamp_from_ns(T0))
    }));
    assert!(d.contains("differs from its log time"), "{d}");
    let d = detail_of(bad_message_error(|m| m.timestamp = None));
    assert!(d.contains("timestamp"), "{d}");
}

#[test]
fn padded_rows_are_kept_and_garbage_messages_named() {
    let rig = small_rig();
    let bag = TempBag::new("padded");
    let mut msgs = good_messages(&rig);
    let (w, h) = (
        rig.cameras[2].width as usize,
        rig.cameras[2].height as usize,
    );
    msgs[2] = (
        2,
        T0,
        image_msg(&rig, 2, T0, |m| {
            m.step = w as u32 + 3;
            let img = test_image(&rig.cameras[2], 2, 0);
            m.data = (0..h)
                .flat_map(|y| img.row(y).iter().copied().chain([0; 3]))
                .collect();
        }),
    );
    msgs[7] = (1, T0 + 2 * DT, vec![0xFF; 40]);
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    let first = items[0].as_ref().unwrap();
    assert_eq!(first.images[2].stride(), w + 3);
    assert_eq!(
        first.images[2].row(5),
        test_image(&rig.cameras[2], 2, 0).row(5)
    );
    assert!(items[1].is_ok());
    match &items[2] {
        Err(BagError::BadMessage {
            topic,
            index,
            detail,
            ..
        }) => {
            assert_eq!((topic.as_str(), *index), ("/cam1/image", 2));
            assert!(detail.contains("not a foxglove.RawImage"), "{detail}");
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(items.len(), 3);
}

#[test]
fn incomplete_set_is_reported_and_reading_goes_on() {
    let rig = small_rig();
    let bag = TempBag::new("incomplete");
    let msgs: Vec<_> = good_messages(&rig)
        .into_iter()
        .filter(|&(i, t, _)| !(i == 2 && t == T0 + DT))
        .collect();
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    assert_eq!(items.len(), 3);
    assert_eq!(items[0].as_ref().unwrap().timestamp_ns, T0);
    match &items[1] {
        Err(
            e @ BagError::IncompleteFrameSet {
                timestamp_ns,
                missing,
                ..
            },
        ) => {
            assert_eq!(*timestamp_ns, T0 + DT);
            assert_eq!(missing, &[rig.cameras[2].name.clone()]);
            assert!(e.is_recoverable());
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(items[2].as_ref().unwrap().timestamp_ns, T0 + 2 * DT);
    // A ground-truth pose with no images is a set missing every camera.
    let mut msgs = good_messages(&rig);
    msgs.insert(0, (3, T0 - DT, pose_msg(T0 - DT, WORLD_FRAME)));
    let mut channels = three_cameras();
    channels.push(ground_truth_channel());
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &channels,
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    assert!(
        matches!(&items[0], Err(BagError::IncompleteFrameSet { missing, .. }) if missing.len() == 3)
    );
    assert_eq!(items.len(), 4);
}

#[test]
fn messages_out_of_file_order_are_assembled_by_time() {
    let rig = small_rig();
    let bag = TempBag::new("shuffled");
    let mut msgs = good_messages(&rig);
    // Reverse the file order, one message per chunk: chunks overlap in
    // time and come in the wrong order.
    msgs.reverse();
    let options = mcap::WriteOptions::new().chunk_size(Some(1));
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        options,
    );
    let reader = BagReader::open(bag.path()).unwrap();
    assert!(reader.chunks.len() >= 9, "{} chunks", reader.chunks.len());
    let sets: Vec<_> = reader.frame_sets().unwrap().map(Result::unwrap).collect();
    let times: Vec<u64> = sets.iter().map(|s| s.timestamp_ns).collect();
    assert_eq!(times, [T0, T0 + DT, T0 + 2 * DT]);
    // All in one chunk, also reversed.
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    assert_eq!(items.len(), 3);
    assert!(items.iter().all(Result::is_ok));
}

#[test]
fn duplicate_image_and_bad_ground_truth_are_named() {
    let rig = small_rig();
    let bag = TempBag::new("duplicate");
    let mut msgs = good_messages(&rig);
    msgs.insert(1, (0, T0, image_msg(&rig, 0, T0, |_| {})));
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    assert_eq!(items.len(), 1);
    assert!(
        matches!(&items[0], Err(BagError::BadMessage { index: 1, detail, .. }) if detail.contains("second"))
    );

    let mut channels = three_cameras();
    channels.push(ground_truth_channel());
    let mut msgs = good_messages(&rig);
    msgs.push((3, T0, pose_msg(T0, "map")));
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &channels,
        &msgs,
        Default::default(),
    );
    let items = read_all(bag.path());
    match &items[0] {
        Err(BagError::BadMessage { topic, detail, .. }) => {
            assert_eq!(topic, GROUND_TRUTH_TOPIC);
            assert!(detail.contains("map"), "{detail}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn unchunked_bag_is_unsupported() {
    let rig = small_rig();
    let bag = TempBag::new("unchunked");
    let options = mcap::WriteOptions::new().use_chunks(false);
    raw_bag(
        bag.path(),
        Some(&rig.to_toml_string()),
        &three_cameras(),
        &good_messages(&rig),
        options,
    );
    assert!(matches!(open_err(bag.path()), BagError::Unsupported { .. }));
}

/// Writes example bags for `scripts/check_bag.py` into
/// `$SPHEREVO_BAG_EXAMPLES` (default: `<temp>/spherevo-bag-examples`):
/// `good.mcap` (built-in rig, 640x480, 30 sets with ground truth), and
/// `missing-camera.mcap`, `rgb8.mcap`, which the script must reject.
/// `cargo test --release --lib bag::reader::tests::write_example_bags -- --ignored`
#[test]
#[ignore = "writes files for scripts/check_bag.py"]
fn write_example_bags() {
    let dir = std::env::var_os("SPHEREVO_BAG_EXAMPLES")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("spherevo-bag-examples"));
    std::fs::create_dir_all(&dir).unwrap();
    let rig = RigConfig::builtin_uav();
    let good = dir.join("good.mcap");
    write_bag(&good, &rig, 30, true);
    let reader = BagReader::open(&good).unwrap();
    assert_eq!(
        reader.frame_sets().unwrap().filter(Result::is_ok).count(),
        30
    );

    let toml = rig.to_toml_string();
    let mut msgs = good_messages(&rig);
    msgs.remove(5); // camera 2 of set 1
    raw_bag(
        &dir.join("missing-camera.mcap"),
        Some(&toml),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    let mut msgs = good_messages(&rig);
    msgs[4] = (
        1,
        T0 + DT,
        image_msg(&rig, 1, T0 + DT, |m| m.encoding = "rgb8".into()),
    );
    raw_bag(
        &dir.join("rgb8.mcap"),
        Some(&toml),
        &three_cameras(),
        &msgs,
        Default::default(),
    );
    eprintln!("wrote example bags to {}", dir.display());
}
