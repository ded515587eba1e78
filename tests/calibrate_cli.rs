//! `spherevo calibrate BAG` as users run it: a rendered bag calibrated from
//! motion alone (JSON contract, rig TOML written and loadable, errors within
//! the measured bound), the same frames behind a rig.toml whose rotations
//! are wrong by several degrees (the estimate still finds the truth), and a
//! bad bag refused with an error naming it.
//!
//! One bag is rendered per test binary and shared (rendering dominates).

use std::path::{Path, PathBuf};

mod common;
use common::{ok, spherevo, temp_dir};
use std::sync::OnceLock;

use nalgebra::{Matrix3, Rotation3, Vector3};
use spherevo::bag::{BagReader, BagWriter};
use spherevo::config::{rows_of, RigConfig};
use spherevo::geometry::rotation_angle_between_deg;

/// Frame sets of the shared bag (about 3 s of the built-in flight, seed 2).
const FRAMES: u32 = 100;
/// Bound on the rotation error, degrees: measured 0.72 (side), 0.80 (rear) on this bag
/// (the flight's rotation axes stay within ~25 deg of the vertical over 3 s,
/// so the rotation about it is the weakest; the paper's Fig. 3 needs < 2).
const MAX_ERROR_DEG: f64 = 1.5;

/// The shared simulated bag.
fn sim_bag() -> &'static Path {
    static BAG: OnceLock<PathBuf> = OnceLock::new();
    BAG.get_or_init(|| {
        let path = temp_dir("calib-sim").join("flight.mcap");
        ok(&spherevo()
            .args([
                "sim",
                "--frames",
                &FRAMES.to_string(),
                "--seed",
                "2",
                "--out",
            ])
            .arg(&path)
            .output()
            .unwrap());
        path
    })
}

fn last_json(stdout: &str) -> serde_json::Value {
    let line = stdout.lines().last().expect("no output");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

fn rotation(rows: &[[f64; 3]; 3]) -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::from_fn(|r, c| rows[r][c]))
}

#[test]
fn calibrates_a_simulated_bag_and_writes_a_loadable_rig() {
    let bag = sim_bag();
    let dir = bag.parent().unwrap().to_path_buf();
    let rig_out = dir.join("rig-calibrated.toml");
    let stdout = ok(&spherevo()
        .arg("calibrate")
        .arg(bag)
        .args(["--json", "--out"])
        .arg(&rig_out)
        .output()
        .unwrap());
    let j = last_json(&stdout);
    let cams = j["cameras"].as_array().unwrap();
    assert_eq!(cams.len(), 3, "{j}");
    assert_eq!(cams[0]["name"], "front");
    for c in &cams[1..] {
        let err = c["rotation_error_deg"].as_f64().unwrap();
        assert!(err < MAX_ERROR_DEG, "{j}");
        assert!(c["measurements"].as_u64().unwrap() >= 15, "{j}");
    }
    let residual = j["residual_deg"].as_f64().unwrap();
    assert!(residual.is_finite() && residual < 1.0, "{j}");

    let truth = RigConfig::builtin_uav();
    let written = RigConfig::load(&rig_out).unwrap();
    assert_eq!(written.cameras.len(), 3);
    for (w, t) in written.cameras.iter().zip(&truth.cameras) {
        assert_eq!(w.name, t.name);
        assert_eq!(w.fx, t.fx);
        let e = rotation_angle_between_deg(
            &rotation(&w.rotation_rig_cam),
            &rotation(&t.rotation_rig_cam),
        );
        assert!(e < MAX_ERROR_DEG, "{}: {e} deg", w.name);
    }
}

#[test]
fn recovers_the_truth_behind_a_wrong_rig_toml() {
    let bag = sim_bag();
    let dir = temp_dir("calib-perturbed");
    // The same frames, with the side and rear rotations wrong by 5 and 7 deg.
    let truth = RigConfig::builtin_uav();
    let mut wrong = truth.clone();
    let perturb = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(0.03, -0.07, 0.05).normalize() * 5f64.to_radians(),
        Vector3::new(-0.06, 0.02, 0.04).normalize() * 7f64.to_radians(),
    ];
    for (c, p) in wrong.cameras.iter_mut().zip(&perturb) {
        c.rotation_rig_cam = rows_of(&(rotation(&c.rotation_rig_cam) * Rotation3::new(*p)));
    }
    let path = dir.join("wrong-rig.mcap");
    let reader = BagReader::open(bag).unwrap();
    let mut writer = BagWriter::create(&path, &wrong).unwrap();
    for rec in reader.frame_sets().unwrap() {
        let rec = rec.unwrap();
        let views: Vec<_> = rec.images.iter().map(|i| i.view()).collect();
        writer
            .write_frame_set(rec.timestamp_ns, &views, rec.ground_truth.as_ref())
            .unwrap();
    }
    writer.finish().unwrap();

    let rig_out = dir.join("fixed.toml");
    let stdout = ok(&spherevo()
        .arg("calibrate")
        .arg(&path)
        .args(["--json", "--out"])
        .arg(&rig_out)
        .output()
        .unwrap());
    // The bag's rig.toml is its reference: the error against it is the
    // perturbation, give or take the calibration error.
    let j = last_json(&stdout);
    let cams = j["cameras"].as_array().unwrap();
    for (c, want) in cams[1..].iter().zip([5.0, 7.0]) {
        let e = c["rotation_error_deg"].as_f64().unwrap();
        assert!((e - want).abs() < MAX_ERROR_DEG, "{j}");
    }
    // Against the true rig, the written rotations are within the bound.
    let written = RigConfig::load(&rig_out).unwrap();
    for (w, t) in written.cameras.iter().zip(&truth.cameras) {
        let e = rotation_angle_between_deg(
            &rotation(&w.rotation_rig_cam),
            &rotation(&t.rotation_rig_cam),
        );
        assert!(e < MAX_ERROR_DEG, "{}: {e} deg", w.name);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn refuses_a_bad_bag_naming_it() {
    let dir = temp_dir("calib-bad");
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
    let missing = dir.join("missing.mcap");
    for bag in [&garbage, &missing] {
        let out = spherevo().arg("calibrate").arg(bag).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        let name = bag.file_name().unwrap().to_str().unwrap();
        assert!(stderr.contains(name), "expected {name} in: {stderr}");
    }
    // A bag too short to calibrate: an error naming the bag and the camera.
    let short = dir.join("short.mcap");
    ok(&spherevo()
        .args(["sim", "--frames", "3", "--seed", "1", "--out"])
        .arg(&short)
        .output()
        .unwrap());
    let out = spherevo().arg("calibrate").arg(&short).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("short.mcap") && stderr.contains("side"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
