//! `spherevo sim` and `spherevo replay` as users run them: a rendered bag
//! replayed end to end (JSON, TUM files, plot), the PNG folder export, and
//! bad bags (truncated, garbage, wrong frame size) refused with an error
//! naming the bag, a non-zero exit and no panic (`--strict`; without it a
//! damaged bag is salvaged, see tests/bag_salvage.rs).

use std::path::Path;

mod common;
use common::{evo_ape_rmse, ok, refused, spherevo, temp_dir};

use prost::Message;
use spherevo::bag::proto::{self, RawImage};
use spherevo::bag::{image_topic, RIG_ATTACHMENT};
use spherevo::config::BUILTIN_UAV_RIG;

fn sim_bag(path: &Path, frames: u32, seed: u32) {
    ok(&spherevo()
        .args([
            "sim",
            "--frames",
            &frames.to_string(),
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(path)
        .output()
        .unwrap());
}

#[test]
fn sim_bag_replays_with_json_tum_and_plot() {
    let dir = temp_dir("replay-bag");
    let bag = dir.join("flight.mcap");
    sim_bag(&bag, 45, 3);
    let (est, gt, plot) = (dir.join("est.tum"), dir.join("gt.tum"), dir.join("t.svg"));
    let stdout = ok(&spherevo()
        .arg("replay")
        .arg(&bag)
        .arg("--json")
        .arg("--tum")
        .arg(&est)
        .arg("--tum-gt")
        .arg(&gt)
        .arg("--plot")
        .arg(&plot)
        .output()
        .unwrap());
    assert!(stdout.contains("ATE"), "{stdout}");
    let j: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    for k in [
        "frames",
        "frame_sets_per_s",
        "path_length_m",
        "ate_rmse_m",
        "ate_percent",
        "rpe_rot_deg_per_m",
        "resets",
        "dropped",
    ] {
        assert!(j.get(k).is_some(), "missing {k}: {j}");
    }
    assert_eq!(j["frames"], 45);
    assert_eq!(j["dropped"], 0);
    assert!(j["latency_ms"]["p99"].as_f64().unwrap() > 0.0);
    // 1.5 s of flight: a short path, but a bounded error.
    let ate = j["ate_percent"].as_f64().unwrap();
    assert!(ate < 5.0, "{j}");
    let n_est = std::fs::read_to_string(&est).unwrap().lines().count();
    let gt_text = std::fs::read_to_string(&gt).unwrap();
    assert_eq!(n_est, 45);
    assert_eq!(gt_text.lines().count(), 45);
    // TUM: 8 numbers per line, the first ground-truth pose is the identity.
    let first: Vec<f64> = gt_text
        .lines()
        .next()
        .unwrap()
        .split(' ')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(first.len(), 8);
    assert!(first[1..4].iter().all(|v| v.abs() < 1e-9), "{first:?}");
    assert!((first[7] - 1.0).abs() < 1e-9, "{first:?}");
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("ground truth"));

    // evo (PyPI, as installed by .ci/run) scores the same TUM files with the
    // same 7-DoF alignment: its RMSE agrees with ours.
    let evo_rmse = evo_ape_rmse(&gt, &est, "-as");
    let ours = j["ate_rmse_m"].as_f64().unwrap();
    assert!(
        (evo_rmse - ours).abs() <= 0.02 * ours,
        "evo {evo_rmse} vs spherevo {ours}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sim_folder_has_pngs_ground_truth_and_rig() {
    let dir = temp_dir("sim-folder");
    let out = dir.join("flight");
    ok(&spherevo()
        .args(["sim", "--frames", "3", "--noise-px", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap());
    for cam in 0..3 {
        for n in 0..3 {
            let p = out.join(format!("cam{cam}/{n:06}.png"));
            let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(&bytes[1..4], b"PNG");
        }
    }
    assert_eq!(
        std::fs::read_to_string(out.join("groundtruth.tum"))
            .unwrap()
            .lines()
            .count(),
        3
    );
    spherevo::config::RigConfig::load(&out.join("rig.toml")).unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sim_rejects_bad_arguments() {
    let dir = temp_dir("sim-bad");
    let out = spherevo()
        .args(["sim", "--frames", "2", "--trajectory", "zigzag", "--out"])
        .arg(dir.join("x.mcap"))
        .output()
        .unwrap();
    refused(&out, "zigzag");
    let out = spherevo()
        .args([
            "sim",
            "--frames",
            "2",
            "--texture",
            "/nonexistent/wall.png",
            "--out",
        ])
        .arg(dir.join("y.mcap"))
        .output()
        .unwrap();
    refused(&out, "/nonexistent/wall.png");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_bags_are_refused_with_their_name() {
    let dir = temp_dir("bad-bags");
    let good = dir.join("good.mcap");
    sim_bag(&good, 4, 1);
    let bytes = std::fs::read(&good).unwrap();

    let truncated = dir.join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = spherevo()
        .arg("replay")
        .arg(&truncated)
        .arg("--strict")
        .output()
        .unwrap();
    refused(&out, "truncated.mcap");

    let garbage = dir.join("garbage.mcap");
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let noise: Vec<u8> = (0..50_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    std::fs::write(&garbage, noise).unwrap();
    let out = spherevo().arg("replay").arg(&garbage).output().unwrap();
    refused(&out, "garbage.mcap");

    // The same bag with its middle bytes overwritten.
    let mut corrupt = bytes.clone();
    let mid = corrupt.len() / 2;
    for b in &mut corrupt[mid..mid + 4096] {
        *b ^= 0x5a;
    }
    let damaged = dir.join("damaged.mcap");
    std::fs::write(&damaged, corrupt).unwrap();
    let out = spherevo()
        .arg("replay")
        .arg(&damaged)
        .arg("--strict")
        .output()
        .unwrap();
    refused(&out, "damaged.mcap");

    let missing = dir.join("missing.mcap");
    let out = spherevo().arg("replay").arg(&missing).output().unwrap();
    refused(&out, "missing.mcap");
    std::fs::remove_dir_all(&dir).ok();
}

/// A bag whose rig says 640 x 480 but whose second image is 320 x 240.
fn write_wrong_size_bag(path: &Path) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().create(file).unwrap();
    w.attach(&mcap::Attachment {
        log_time: 0,
        create_time: 0,
        name: RIG_ATTACHMENT.into(),
        media_type: "application/toml".into(),
        data: BUILTIN_UAV_RIG.as_bytes().into(),
    })
    .unwrap();
    let schema = w
        .add_schema(
            proto::RAW_IMAGE_SCHEMA,
            "protobuf",
            &proto::raw_image_descriptor_set(),
        )
        .unwrap();
    let ids: Vec<u16> = (0..3)
        .map(|i| {
            w.add_channel(schema, &image_topic(i), "protobuf", &Default::default())
                .unwrap()
        })
        .collect();
    let mut seq = 0;
    for set in 0..3u64 {
        let t = 1_000_000 + set * 33_333_333;
        for (i, &id) in ids.iter().enumerate() {
            let (wd, ht) = if set == 1 && i == 2 {
                (320, 240)
            } else {
                (640, 480)
            };
            let msg = RawImage {
                timestamp: Some(proto::timestamp_from_ns(t)),
                frame_id: ["front", "side", "rear"][i].into(),
                width: wd,
                height: ht,
                encoding: "mono8".into(),
                step: wd,
                data: vec![128; (wd * ht) as usize],
            };
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: seq,
                log_time: t,
                publish_time: t,
            };
            seq += 1;
            w.write_to_known_channel(&header, &msg.encode_to_vec())
                .unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn wrong_frame_size_names_bag_and_record() {
    let dir = temp_dir("wrong-size");
    let bag = dir.join("wrong-size.mcap");
    write_wrong_size_bag(&bag);
    let out = spherevo()
        .arg("replay")
        .arg(&bag)
        .arg("--strict")
        .output()
        .unwrap();
    let stderr = refused(&out, "wrong-size.mcap");
    assert!(stderr.contains("/cam2/image"), "{stderr}");
    assert!(stderr.contains("320"), "{stderr}");
    // Salvaged: the bad image is skipped and its frame set dropped, named.
    let out = spherevo().arg("replay").arg(&bag).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("skipped /cam2/image message #1") && stderr.contains("320"),
        "{stderr}"
    );
    assert!(
        stderr.contains("lacks") || stderr.contains("no image"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
