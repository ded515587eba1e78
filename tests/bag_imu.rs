//! The `/imu` channel of a bag end to end: samples written with
//! `BagWriter::write_imu` come back split over the frame sets as
//! `(previous set, this set]`, a bag without `/imu` gives empty vectors, a
//! corrupt IMU message is an error naming the bag, topic and log time (and
//! is skipped in salvage), a cut-off bag keeps its IMU, random damage never
//! panics, a `sim` bag carries the IMU and its `[imu]` block, and the
//! reference Python reader (`scripts/check_bag.py`, `mcap-ros2-support`)
//! decodes the same values.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;
use std::process::Command;

mod common;
use common::tiny_rig;
use common::{ok, spherevo, temp_dir};

use nalgebra::{Isometry3, Vector3};
use prost::Message as _;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spherevo::bag::ros2_imu::{encode_imu, IMU_SCHEMA_TEXT};
use spherevo::bag::{
    image_topic, proto, BagChannels, BagError, BagReader, BagWriter, ImuCovariance, Recovery,
    IMU_TOPIC,
};
use spherevo::stream::ImuSample;
use spherevo::track::GrayImage;

const DT_FRAME: u64 = 33_333_333;
const DT_IMU: u64 = 5_000_000;

fn sample(t: u64) -> ImuSample {
    let x = t as f64 * 1e-9;
    ImuSample {
        timestamp_ns: t,
        gyro_rad_s: Vector3::new(x.sin(), 0.5 * x, -x.cos()),
        accel_m_s2: Vector3::new(0.1 * x, -9.80665, x),
    }
}

/// `sets` frame sets at `1 ms + n * DT_FRAME`, IMU samples every 5 ms from
/// 0 to past the last set, written as `sim` writes them.
fn write_bag(path: &Path, sets: u64) -> Vec<ImuSample> {
    let rig = tiny_rig();
    let channels = BagChannels {
        ground_truth: true,
        imu: Some(ImuCovariance {
            gyro_var: 1e-6,
            accel_var: 1e-4,
        }),
    };
    let mut w = BagWriter::create_with_channels(path, &rig, &channels).unwrap();
    let img = GrayImage::from_fn(32, 24, |x, y| (x * 7 + y * 3) as u8);
    let last = 1_000_000 + (sets - 1) * DT_FRAME;
    let samples: Vec<ImuSample> = (0..=(last / DT_IMU + 3))
        .map(|k| sample(k * DT_IMU))
        .collect();
    let mut next = 0;
    for n in 0..sets {
        let t = 1_000_000 + n * DT_FRAME;
        while next < samples.len() && samples[next].timestamp_ns <= t {
            w.write_imu(&samples[next]).unwrap();
            next += 1;
        }
        let views = [img.view(), img.view(), img.view()];
        w.write_frame_set(t, &views, Some(&Isometry3::identity()))
            .unwrap();
    }
    // Samples after the last set (a recorder stopping): not in any set.
    while next < samples.len() {
        w.write_imu(&samples[next]).unwrap();
        next += 1;
    }
    w.finish().unwrap();
    samples
}

/// The frame sets' IMU vectors (only complete sets).
fn imu_of(reader: &BagReader) -> Vec<(u64, Vec<ImuSample>)> {
    reader
        .frame_sets()
        .unwrap()
        .filter_map(Result::ok)
        .map(|s| (s.timestamp_ns, s.imu))
        .collect()
}

#[test]
fn samples_come_back_split_between_frame_sets() {
    let dir = temp_dir("bag-imu-split");
    let path = dir.join("imu.mcap");
    let samples = write_bag(&path, 6);
    let reader = BagReader::open(&path).unwrap();
    assert!(reader.has_imu());
    assert_eq!(reader.imu_sample_count(), samples.len() as u64);
    let sets = imu_of(&reader);
    assert_eq!(sets.len(), 6);
    let mut prev: Option<u64> = None;
    let mut delivered = 0;
    for (t, imu) in &sets {
        let expected: Vec<ImuSample> = samples
            .iter()
            .filter(|s| prev.is_none_or(|p| s.timestamp_ns > p) && s.timestamp_ns <= *t)
            .copied()
            .collect();
        assert!(!expected.is_empty());
        assert_eq!(imu, &expected, "set at {t} ns");
        delivered += imu.len();
        prev = Some(*t);
    }
    // The first set: 0 and... up to 1 ms (one sample); then 6 or 7 per set.
    assert_eq!(sets[0].1.len(), 1);
    assert!(
        delivered < samples.len(),
        "samples after the last set are not delivered"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bag_without_imu_gives_empty_vectors() {
    let dir = temp_dir("bag-imu-none");
    let path = dir.join("plain.mcap");
    let mut w = BagWriter::create(&path, &tiny_rig()).unwrap();
    let img = GrayImage::new(32, 24);
    for n in 0..3 {
        w.write_frame_set(n * DT_FRAME, &[img.view(), img.view(), img.view()], None)
            .unwrap();
    }
    // Writing IMU into a bag created without the channel is refused.
    let e = w.write_imu(&sample(1)).unwrap_err().to_string();
    assert!(e.contains("/imu") && e.contains("plain.mcap"), "{e}");
    w.finish().unwrap();
    let reader = BagReader::open(&path).unwrap();
    assert!(!reader.has_imu());
    let sets = imu_of(&reader);
    assert_eq!(sets.len(), 3);
    assert!(sets.iter().all(|(_, imu)| imu.is_empty()));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_writer_refuses_bad_samples() {
    let dir = temp_dir("bag-imu-refuse");
    let path = dir.join("r.mcap");
    let channels = BagChannels {
        ground_truth: false,
        imu: Some(ImuCovariance::default()),
    };
    let mut w = BagWriter::create_with_channels(&path, &tiny_rig(), &channels).unwrap();
    w.write_imu(&sample(10)).unwrap();
    let e = w.write_imu(&sample(10)).unwrap_err().to_string();
    assert!(e.contains("must increase"), "{e}");
    let mut nan = sample(20);
    nan.gyro_rad_s.x = f64::NAN;
    let e = w.write_imu(&nan).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    w.finish().unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

/// A bag written message by message with the `mcap` crate (uncompressed),
/// so that one IMU message can be made bad.
fn raw_bag(path: &Path, bad_imu_at: Option<u64>, imu_schema: (&str, &str)) {
    let rig = tiny_rig();
    let file = std::fs::File::create(path).unwrap();
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(BufWriter::new(file))
        .unwrap();
    w.attach(&mcap::Attachment {
        log_time: 0,
        create_time: 0,
        name: "rig.toml".into(),
        media_type: "application/toml".into(),
        data: Cow::Owned(rig.to_toml_string().into_bytes()),
    })
    .unwrap();
    let image_schema = w
        .add_schema(
            proto::RAW_IMAGE_SCHEMA,
            "protobuf",
            &proto::raw_image_descriptor_set(),
        )
        .unwrap();
    let cams: Vec<u16> = (0..3)
        .map(|i| {
            w.add_channel(image_schema, &image_topic(i), "protobuf", &BTreeMap::new())
                .unwrap()
        })
        .collect();
    let imu_schema_id = w
        .add_schema(imu_schema.0, imu_schema.1, IMU_SCHEMA_TEXT.as_bytes())
        .unwrap();
    let imu = w
        .add_channel(imu_schema_id, IMU_TOPIC, "cdr", &BTreeMap::new())
        .unwrap();
    let mut buf = Vec::new();
    for n in 0..4u64 {
        let t = 1_000_000 + n * DT_FRAME;
        for k in 0..6u64 {
            let ts = t - (5 - k) * DT_IMU;
            if n == 0 && k < 5 {
                continue;
            }
            encode_imu(&sample(ts), &ImuCovariance::default(), &mut buf);
            if bad_imu_at == Some(ts) {
                buf.truncate(100);
            }
            let header = mcap::records::MessageHeader {
                channel_id: imu,
                sequence: 0,
                log_time: ts,
                publish_time: ts,
            };
            w.write_to_known_channel(&header, &buf).unwrap();
        }
        for (i, &c) in cams.iter().enumerate() {
            let msg = proto::RawImage {
                timestamp: Some(proto::timestamp_from_ns(t)),
                frame_id: rig.cameras[i].name.clone(),
                width: 32,
                height: 24,
                encoding: "mono8".into(),
                step: 32,
                data: vec![7; 32 * 24],
            };
            let header = mcap::records::MessageHeader {
                channel_id: c,
                sequence: n as u32,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, &msg.encode_to_vec())
                .unwrap();
        }
        w.flush().unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_corrupt_imu_message_names_the_bag_topic_and_time() {
    let dir = temp_dir("bag-imu-corrupt");
    let path = dir.join("bad-imu.mcap");
    // Set 2 is at 67.67 ms; its IMU samples at 42.67..67.67 ms; break 52.67 ms.
    let t_bad = 1_000_000 + 2 * DT_FRAME - 3 * DT_IMU;
    raw_bag(&path, Some(t_bad), ("sensor_msgs/msg/Imu", "ros2msg"));

    let reader = BagReader::open(&path).unwrap();
    let items: Vec<_> = reader.frame_sets().unwrap().collect();
    let err = items
        .iter()
        .find_map(|r| r.as_ref().err())
        .expect("an error");
    match err {
        BagError::BadMessage {
            topic, log_time_ns, ..
        } => {
            assert_eq!(topic, IMU_TOPIC);
            assert_eq!(*log_time_ns, t_bad);
        }
        other => panic!("{other}"),
    }
    let text = err.to_string();
    assert!(
        text.contains("bad-imu.mcap") && text.contains("/imu"),
        "{text}"
    );
    assert!(!err.is_recoverable());

    // Salvage: the message is skipped, the four sets come out, set 2 with
    // five samples instead of six.
    let reader = BagReader::open_with(&path, Recovery::Salvage).unwrap();
    let items: Vec<_> = reader.frame_sets().unwrap().collect();
    let skipped: Vec<_> = items.iter().filter_map(|r| r.as_ref().err()).collect();
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    assert!(skipped[0].is_recoverable());
    assert!(skipped[0].to_string().contains(&t_bad.to_string()));
    let sets: Vec<_> = items.into_iter().filter_map(Result::ok).collect();
    assert_eq!(sets.len(), 4);
    assert_eq!(
        sets.iter().map(|s| s.imu.len()).collect::<Vec<_>>(),
        vec![1, 6, 5, 6]
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_imu_channel_with_another_schema_is_refused() {
    let dir = temp_dir("bag-imu-schema");
    let path = dir.join("schema.mcap");
    raw_bag(&path, None, ("sensor_msgs/msg/Imu", "ros2idl"));
    let e = BagReader::open(&path).unwrap_err();
    assert!(matches!(e, BagError::BadChannel { .. }), "{e}");
    assert!(e.to_string().contains("ros2msg"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_cut_off_bag_keeps_its_imu_and_damage_never_panics() {
    let dir = temp_dir("bag-imu-cut");
    let path = dir.join("full.mcap");
    let samples = write_bag(&path, 8);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let reader = BagReader::open_with(&cut, Recovery::Salvage).unwrap();
    assert!(reader.has_imu());
    let sets = imu_of(&reader);
    assert!(sets.len() >= 3, "{} sets", sets.len());
    for (t, imu) in &sets[1..] {
        assert!(!imu.is_empty(), "set at {t} ns");
        for s in imu {
            assert_eq!(*s, samples[(s.timestamp_ns / DT_IMU) as usize]);
        }
    }

    // Random byte damage, strict and salvage: errors, never a panic or hang.
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let damaged = dir.join("damaged.mcap");
    for _ in 0..150 {
        let mut b = bytes.clone();
        for _ in 0..rng.gen_range(1..4) {
            let at = rng.gen_range(0..b.len());
            b[at] ^= 1 << rng.gen_range(0..8);
        }
        std::fs::write(&damaged, &b).unwrap();
        for mode in [Recovery::Strict, Recovery::Salvage] {
            if let Ok(r) = BagReader::open_with(&damaged, mode) {
                if let Ok(sets) = r.frame_sets() {
                    for set in sets.take(100).flatten() {
                        assert!(set.imu.iter().all(ImuSample::is_finite));
                    }
                }
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn rig_of(bag: &Path) -> spherevo::config::RigConfig {
    BagReader::open(bag).unwrap().rig().clone()
}

/// `sim` writes the IMU (default on) and the `[imu]` block; `--no-imu` none;
/// the reference Python reader decodes the values the Rust reader reads.
#[test]
fn sim_bags_carry_the_imu_and_python_decodes_it() {
    let dir = temp_dir("bag-imu-sim");
    let bag = dir.join("sim.mcap");
    ok(&spherevo()
        .args(["sim", "--frames", "6", "--imu-offset-ms", "5", "--out"])
        .arg(&bag)
        .args(["--imu-rotation", "0.9238795,0,0.3826834,0"])
        .output()
        .unwrap());
    let rig = rig_of(&bag);
    let mount = rig.imu.expect("an [imu] block");
    assert_eq!(mount.time_offset_ms, 0.0);
    // 45 deg about y.
    assert!((mount.rotation_rig_imu[0][2] - 45f64.to_radians().sin()).abs() < 1e-6);
    let reader = BagReader::open(&bag).unwrap();
    let sets: Vec<_> = reader.frame_sets().unwrap().map(Result::unwrap).collect();
    // 6 sets over 0..166.7 ms at 200 Hz: stamps 0..165 ms, 34 samples.
    let total: usize = sets.iter().map(|s| s.imu.len()).sum();
    assert_eq!(total, 34);
    let first = sets[0].imu[0];
    // Specific force near 1 g (the built-in flight is gentle).
    assert!((first.accel_m_s2.norm() - 9.8).abs() < 2.0, "{first:?}");

    let out = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/check_bag.py"))
        .arg(&bag)
        .args(["--print-imu", "3"])
        .output()
        .expect("python3 runs (scripts/test installs mcap-ros2-support)");
    let stdout = ok(&out);
    assert!(stdout.contains("OK"), "{stdout}");
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with("imu ")).collect();
    assert_eq!(lines.len(), 3, "{stdout}");
    let all: Vec<ImuSample> = sets.iter().flat_map(|s| s.imu.clone()).collect();
    for (line, s) in lines.iter().zip(&all) {
        let v: Vec<f64> = line
            .split_whitespace()
            .skip(1)
            .map(|x| x.parse().unwrap())
            .collect();
        assert_eq!(v[0] as u64, s.timestamp_ns);
        let expect = [
            s.gyro_rad_s.x,
            s.gyro_rad_s.y,
            s.gyro_rad_s.z,
            s.accel_m_s2.x,
            s.accel_m_s2.y,
            s.accel_m_s2.z,
        ];
        assert_eq!(&v[1..], &expect, "{line}");
    }

    let plain = dir.join("plain.mcap");
    ok(&spherevo()
        .args(["sim", "--frames", "2", "--no-imu", "--out"])
        .arg(&plain)
        .output()
        .unwrap());
    assert!(!BagReader::open(&plain).unwrap().has_imu());
    assert!(rig_of(&plain).imu.is_none());
    std::fs::remove_dir_all(&dir).ok();
}
