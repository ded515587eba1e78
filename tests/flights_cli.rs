//! `spherevo sim --trajectory FILE.tum | aggressive` as users run it: a
//! recorded flight (written by the test) resampled, mapped from z up into
//! the hallway, mounted and scaled; malformed files and flights that leave
//! the hallway's clearance refused with the line or the time and position;
//! and the aggressive flight replayed end to end with the metric error
//! figures of `replay --json`, the rigid ATE checked against evo's.

use std::path::{Path, PathBuf};

mod common;
use common::{evo_ape_rmse, ok, refused, spherevo, temp_dir};

use nalgebra::{UnitQuaternion, Vector3};

/// A TUM file of `(t, position, R_zup_body)` samples.
fn write_tum(path: &Path, samples: &[(f64, Vector3<f64>, UnitQuaternion<f64>)]) {
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (t, p, q) in samples {
        text.push_str(&format!(
            "{t:.6} {} {} {} {} {} {} {} 0.5\n",
            p.x, p.y, p.z, q.i, q.j, q.k, q.w
        ));
    }
    std::fs::write(path, text).unwrap();
}

/// `groundtruth.tum` of a rendered folder: `(t, position, rotation)`.
fn read_gt(dir: &Path) -> Vec<(f64, Vector3<f64>, UnitQuaternion<f64>)> {
    std::fs::read_to_string(dir.join("groundtruth.tum"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            (
                v[0],
                Vector3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[7], v[4], v[5], v[6])),
            )
        })
        .collect()
}

fn sim(args: &[&str], trajectory: &Path, out: &Path) -> std::process::Output {
    spherevo()
        .arg("sim")
        .arg("--trajectory")
        .arg(trajectory)
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// A 1.4-s climb of 0.7 m (+z, up) with a slow yaw, sampled at 10 Hz at
/// times starting at 100 s.
fn climb() -> Vec<(f64, Vector3<f64>, UnitQuaternion<f64>)> {
    (0..=14)
        .map(|i| {
            let t = i as f64 / 10.0;
            (
                100.0 + t,
                Vector3::new(0.3, -0.2, 0.5 * t),
                UnitQuaternion::from_scaled_axis(Vector3::z() * 0.4 * t),
            )
        })
        .collect()
}

fn r_hall_zup() -> UnitQuaternion<f64> {
    // (x, y, z)_zup -> (x, -z, y): +90 deg about x.
    UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::FRAC_PI_2)
}

#[test]
fn recorded_flight_is_resampled_mapped_mounted_and_scaled() {
    let dir = temp_dir("flights-recorded");
    let tum = dir.join("climb.tum");
    write_tum(&tum, &climb());
    // Whole flight at 10 fps: 1.4 s -> 15 frame sets (samples every 0.1 s).
    let plain = dir.join("plain");
    ok(&sim(&["--fps", "10"], &tum, &plain));
    let gt = read_gt(&plain);
    assert_eq!(gt.len(), 15);
    assert!(plain.join("cam2").join("000014.png").exists());
    for (n, (t, p, q)) in gt.iter().enumerate() {
        let tr = n as f64 / 10.0;
        assert!((t - tr).abs() < 1e-9, "{t}");
        // Centred: x, z (from the recorded x, y) at the hallway's centre,
        // the climb of 0.7 m goes -y from +0.35 to -0.35.
        assert!(p.x.abs() < 1e-9 && p.z.abs() < 1e-9, "{p}");
        assert!((p.y - (0.35 - 0.5 * tr)).abs() < 1e-9, "{p}");
        let expect = r_hall_zup() * UnitQuaternion::from_scaled_axis(Vector3::z() * 0.4 * tr);
        assert!(q.angle_to(&expect) < 1e-6, "frame {n}");
    }

    // Resampled at 25 fps: linear and slerp between the 10-Hz samples.
    let fine = dir.join("fine");
    ok(&sim(&["--fps", "25"], &tum, &fine));
    let gt = read_gt(&fine);
    assert_eq!(gt.len(), 36);
    for (n, (_, p, q)) in gt.iter().enumerate() {
        let tr = n as f64 / 25.0;
        assert!((p.y - (0.35 - 0.5 * tr)).abs() < 1e-9, "frame {n}: {p}");
        let expect = r_hall_zup() * UnitQuaternion::from_scaled_axis(Vector3::z() * 0.4 * tr);
        assert!(q.angle_to(&expect) < 1e-6, "frame {n}");
    }

    // Mount and scale: R_hall_zup R_zup_body R_body_rig; positions x 2.
    let mount = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, -0.5, 0.3));
    let m = mount.coords;
    let mounted = dir.join("mounted");
    ok(&sim(
        &[
            "--fps",
            "10",
            "--frames",
            "5",
            "--trajectory-scale",
            "2",
            "--mount",
            &format!("{},{},{},{}", m.w, m.x, m.y, m.z),
        ],
        &tum,
        &mounted,
    ));
    let gt = read_gt(&mounted);
    assert_eq!(gt.len(), 5);
    for (n, (_, p, q)) in gt.iter().enumerate() {
        let tr = n as f64 / 10.0;
        assert!((p.y - (0.7 - tr)).abs() < 1e-9, "frame {n}: {p}");
        let expect =
            r_hall_zup() * UnitQuaternion::from_scaled_axis(Vector3::z() * 0.4 * tr) * mount;
        assert!(q.angle_to(&expect) < 1e-6, "frame {n}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_files_and_options_are_refused_with_the_line() {
    let dir = temp_dir("flights-bad");
    let out = dir.join("out");
    let cases: [(&str, &str, &str); 4] = [
        (
            "short.tum",
            "0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n",
            "short.tum line 2",
        ),
        (
            "word.tum",
            "# x\n0 0 0 0 0 0 0 1\n0.1 0 zero 0 0 0 0 1\n",
            "word.tum line 3",
        ),
        (
            "time.tum",
            "0.5 0 0 0 0 0 0 1\n0.4 0 0 0 0 0 0 1\n",
            "time.tum line 2",
        ),
        ("one.tum", "0 0 0 0 0 0 0 1\n", "at least 2"),
    ];
    for (name, text, what) in cases {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        refused(&sim(&[], &p, &out), what);
    }
    refused(&sim(&[], &dir.join("missing.tum"), &out), "missing.tum");
    let tum = dir.join("climb.tum");
    write_tum(&tum, &climb());
    refused(&sim(&["--mount", "1,0,0"], &tum, &out), "--mount");
    refused(
        &sim(&["--trajectory-scale", "0"], &tum, &out),
        "--trajectory-scale",
    );
    refused(
        &sim(&["--fps", "10", "--frames", "16"], &tum, &out),
        "lasts 1.400 s",
    );
    refused(
        &sim(&["--mount", "1,0,0,0"], &PathBuf::from("builtin"), &out),
        "recorded trajectory",
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_flight_leaving_the_clearance_is_refused_with_time_and_position() {
    let dir = temp_dir("flights-clearance");
    let tum = dir.join("wide.tum");
    // 9 m along x in a 10 m wide hallway: 0.5 m from the walls at both ends.
    let samples: Vec<_> = (0..=20)
        .map(|i| {
            let t = i as f64 * 0.5;
            let x = 4.5 * (1.0 - (std::f64::consts::PI * t / 10.0).cos());
            (
                50.0 + t,
                Vector3::new(x, 1.0, 1.5),
                UnitQuaternion::identity(),
            )
        })
        .collect();
    write_tum(&tum, &samples);
    let err = refused(&sim(&["--fps", "10"], &tum, &dir.join("out")), "wide.tum");
    // The rig starts 0.5 m from the -x wall: refused at the first sample.
    assert!(err.contains("t = 50.000 s"), "{err}");
    assert!(err.contains("(-4.500, "), "{err}");
    assert!(
        err.contains("recorded position (0.000, 1.000, 1.500)"),
        "{err}"
    );
    // Scaled to fit, the same flight renders.
    ok(&sim(
        &["--fps", "2", "--frames", "3", "--trajectory-scale", "0.5"],
        &tum,
        &dir.join("fits"),
    ));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn aggressive_flight_replays_with_the_metric_error_figures() {
    let dir = temp_dir("flights-aggressive");
    let bag = dir.join("aggressive.mcap");
    ok(&spherevo()
        .args([
            "sim",
            "--trajectory",
            "aggressive",
            "--frames",
            "150",
            "--seed",
            "2",
        ])
        .arg("--out")
        .arg(&bag)
        .output()
        .unwrap());
    let (est, gt) = (dir.join("est.tum"), dir.join("gt.tum"));
    let stdout = ok(&spherevo()
        .arg("replay")
        .arg(&bag)
        .arg("--json")
        .arg("--tum")
        .arg(&est)
        .arg("--tum-gt")
        .arg(&gt)
        .output()
        .unwrap());
    assert!(stdout.contains("metric accuracy"), "{stdout}");
    assert!(stdout.contains("flagged frame sets"), "{stdout}");
    let j: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(j["frames"], 150);
    for k in ["ate_percent", "ate_se3_percent", "scale_error_percent"] {
        let v = j[k].as_f64().unwrap_or_else(|| panic!("{k}: {j}"));
        assert!(v.is_finite() && v >= 0.0, "{k}: {j}");
    }
    let flagged = j["flagged_frames"].as_u64().unwrap();
    assert!(flagged <= 150, "{j}");
    // The rigid alignment cannot fit better than the similarity.
    assert!(
        j["ate_se3_percent"].as_f64().unwrap() >= j["ate_percent"].as_f64().unwrap() - 1e-9,
        "{j}"
    );

    // evo's SE(3) alignment (-a, no -s) scores the same files alike.
    let evo_rmse = evo_ape_rmse(&gt, &est, "-a");
    let len = j["path_length_m"].as_f64().unwrap();
    let evo_percent = 100.0 * evo_rmse / len;
    let ours = j["ate_se3_percent"].as_f64().unwrap();
    assert!(
        (evo_percent - ours).abs() <= 0.02 * ours,
        "evo {evo_percent} % vs spherevo {ours} %"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn without_ground_truth_the_metric_figures_are_null() {
    // The report of a source without ground truth: every figure that needs
    // it is null, flagged_frames still counts.
    let r = spherevo::pipeline::ReplayReport {
        frames: 3,
        flagged_frames: 2,
        ..Default::default()
    };
    let j = r.to_json();
    for k in ["ate_percent", "ate_se3_percent", "scale_error_percent"] {
        assert!(j[k].is_null(), "{k}: {j}");
    }
    assert_eq!(j["flagged_frames"], 2);
}
