//! The command line as users and scripts see it: exit codes, errors that
//! name the file and key, and the JSON last line of docs/contracts.md.

use std::process::Command;

fn spherevo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_spherevo"))
}

#[test]
fn experiment_prints_table_then_json() {
    let out = spherevo()
        .args([
            "experiment",
            "ratio",
            "--trials",
            "2",
            "--seed",
            "4",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let last = stdout.lines().last().unwrap();
    let j: serde_json::Value = serde_json::from_str(last).unwrap();
    assert_eq!(j["experiment"], "ratio");
    assert_eq!(j["x_name"], "dr_over_t");
    assert_eq!(j["unit"], "deg");
    assert_eq!(j["trials"], 2);
    for m in ["single", "sphere", "sphere_refined", "generalized"] {
        assert!(j["rows"][0][m]["mean"].is_number(), "{m}");
    }
    assert!(stdout.contains("sphere_refined"));
}

#[test]
fn bench_json_has_the_estimator_section() {
    let out = spherevo()
        .args(["bench", "--problems", "5", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let j: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let e = &j["estimator"];
    assert_eq!(e["correspondences"], 900);
    assert_eq!(e["outlier_ratio"], 0.2);
    assert!(e["ms_median"].as_f64().unwrap() > 0.0);
    assert!(e["rot_err_deg_median"].as_f64().unwrap() < 1.0);
}

#[test]
fn unknown_experiment_is_refused() {
    let out = spherevo().args(["experiment", "nope"]).output().unwrap();
    assert!(!out.status.success());
}

#[test]
fn bad_config_names_file_and_key() {
    let dir = std::env::temp_dir().join(format!("spherevo-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("bad.toml");
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/spherevo.toml"))
            .unwrap()
            .replace("ransac_confidence = 0.999", "ransac_confidence = \"high\"");
    std::fs::write(&file, text).unwrap();
    let out = spherevo()
        .args(["bench", "--problems", "1", "--config"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("estimator.ransac_confidence"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let out = spherevo()
        .args(["experiment", "rotation", "--rig", "/nonexistent/rig.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/rig.toml"));
    std::fs::remove_dir_all(&dir).ok();
}
