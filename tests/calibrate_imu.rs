//! The camera-IMU calibration from motion as users run it: `spherevo sim`
//! renders 7 s of the aggressive flight (hover, then dashes, tilts and yaw
//! bursts) whose IMU is mounted at a non-trivial `R_rig_imu` and
//! stamped 5 ms early (`--imu-offset-ms 5`; the bag's rig.toml says 0), and
//! `spherevo calibrate --json --out` finds the offset within 1 ms and the
//! rotation within 0.5 deg (issue 14's must-shows 3 and 4), and writes them
//! into the `[imu]` block of the rig it writes. A bag without `/imu` gives
//! `"imu": null`.

mod common;
use common::{ok, spherevo, temp_dir};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use spherevo::config::RigConfig;
use spherevo::geometry::rotation_angle_between_deg;

/// Frame sets rendered (7 s of the aggressive flight at 30 fps; measured
/// there: offset 4.963 ms, rotation error 0.134 deg, 81 motions).
const FRAMES: &str = "210";
/// The simulated offset, ms.
const OFFSET_MS: f64 = 5.0;

fn last_json(stdout: &str) -> serde_json::Value {
    let line = stdout.lines().last().expect("no output");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

fn rotation(rows: &[[f64; 3]; 3]) -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::from_fn(|r, c| rows[r][c]))
}

#[test]
fn finds_the_imu_rotation_and_a_5_ms_offset_from_motion() {
    let dir = temp_dir("calib-imu");
    let bag = dir.join("imu.mcap");
    // R_rig_imu: 120 deg about a tilted axis (an autopilot mounted askew).
    let q = UnitQuaternion::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vector3::new(0.2449490, -0.8164966, 0.4082483)),
        120f64.to_radians(),
    );
    let truth = q.to_rotation_matrix();
    let q_arg = format!("{},{},{},{}", q.w, q.i, q.j, q.k);
    ok(&spherevo()
        .args([
            "sim",
            "--trajectory",
            "aggressive",
            "--seed",
            "2",
            "--frames",
            FRAMES,
        ])
        .args(["--imu-offset-ms", &OFFSET_MS.to_string()])
        .args(["--imu-rotation", &q_arg, "--out"])
        .arg(&bag)
        .output()
        .unwrap());
    let rig_out = dir.join("rig-calibrated.toml");
    let stdout = ok(&spherevo()
        .arg("calibrate")
        .arg(&bag)
        .args(["--json", "--out"])
        .arg(&rig_out)
        .output()
        .unwrap());
    let j = last_json(&stdout);
    let imu = &j["imu"];
    let offset = imu["time_offset_ms"].as_f64().unwrap_or(f64::NAN);
    let rot_err = imu["rotation_error_deg"].as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "offset {offset:.3} ms (truth {OFFSET_MS}), rotation error {rot_err:.3} deg, {} motions",
        imu["measurements"]
    );
    assert!((offset - OFFSET_MS).abs() < 1.0, "{j}");
    assert!(rot_err < 0.5, "{j}");
    assert!(imu["measurements"].as_u64().unwrap() >= 20, "{j}");
    assert!(imu["samples"].as_u64().unwrap() > 700, "{j}");

    let written = RigConfig::load(&rig_out).unwrap();
    let mount = written.imu.expect("the written rig has an [imu] block");
    assert!((mount.time_offset_ms - offset).abs() < 1e-9);
    let e = rotation_angle_between_deg(&rotation(&mount.rotation_rig_imu), &truth);
    assert!((e - rot_err).abs() < 1e-6, "{e} vs {rot_err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bag_without_imu_reports_no_imu() {
    let dir = temp_dir("calib-no-imu");
    let bag = dir.join("plain.mcap");
    ok(&spherevo()
        .args(["sim", "--seed", "2", "--frames", "60", "--no-imu", "--out"])
        .arg(&bag)
        .output()
        .unwrap());
    let stdout = ok(&spherevo()
        .arg("calibrate")
        .arg(&bag)
        .arg("--json")
        .output()
        .unwrap());
    let j = last_json(&stdout);
    assert!(j["imu"].is_null(), "{j}");
    assert_eq!(j["cameras"].as_array().unwrap().len(), 3);
    std::fs::remove_dir_all(&dir).ok();
}
