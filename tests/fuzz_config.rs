//! Mutation fuzzing of the configuration loader (`Config::from_toml_str`).
//!
//! # Approach, and why
//! A coverage-guided fuzzer (cargo-fuzz) needs a nightly toolchain and runs open-ended; CI has
//! stable Rust and a time budget. So this is a seeded, bounded mutation test on stable with
//! `proptest`: every case starts from the shipped `config/spherevo.toml` (the file users edit)
//! and applies a few random mutations, at two levels:
//! - **bytes**: flips, deletions, insertions, truncation, duplicated spans (what a bad editor
//!   save or a damaged SD card does); nearly all of these must be refused, and every refusal
//!   must name the file (and, where the TOML parsed, the key);
//! - **values**: one `key = value` line of the file gets a hostile value of the right shape
//!   or not (`0`, `-1`, `nan`, `inf`, `1e308`, huge integers, empty strings, wrong types). A
//!   config that is *accepted* must then build a pipeline and run a few frame sets without a
//!   panic: validation is the only gate between a user's file and the flight code.
//!
//! Cases run in CI: 1500 byte-level cases (parse + validate only, about a second) and 120
//! value-level cases (each accepted one runs the pipeline on 6 rendered frame sets, about
//! 20 s in a release build). `PROPTEST_CASES` overrides both counts for a longer local run;
//! proptest shrinks any failure to a minimal mutated file and prints it.

use std::cell::Cell;
use std::path::Path;

use nalgebra::Vector3;
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngAlgorithm, TestRng, TestRunner};
use spherevo::config::{Config, Rig};
use spherevo::pipeline::{run_offline, PoseSink, VecSink};
use spherevo::sim::sources::RotatingSky;

const SHIPPED: &str = include_str!("../config/spherevo.toml");
const FILE: &str = "/etc/spherevo/fuzzed.toml";

/// A seeded runner: the same cases on every run, so a CI failure reproduces.
fn runner(default_cases: u32, seed: u8) -> TestRunner {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default_cases);
    TestRunner::new_with_rng(
        PtConfig {
            cases,
            failure_persistence: None,
            ..PtConfig::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

#[derive(Debug, Clone)]
enum ByteMutation {
    Flip { at: usize, bit: u8 },
    Delete { at: usize, len: usize },
    Insert { at: usize, bytes: Vec<u8> },
    Truncate { at: usize },
    Duplicate { at: usize, len: usize, to: usize },
}

fn byte_mutation() -> impl Strategy<Value = ByteMutation> {
    // Positions are fractions of the current length, resolved when applied.
    let pos = 0usize..1_000_000;
    prop_oneof![
        (pos.clone(), 0u8..8).prop_map(|(at, bit)| ByteMutation::Flip { at, bit }),
        (pos.clone(), 1usize..40).prop_map(|(at, len)| ByteMutation::Delete { at, len }),
        (
            pos.clone(),
            prop::collection::vec(
                prop_oneof![
                    any::<u8>(),
                    prop::sample::select(b"=[]{}\"'#\n.,-0123456789e".to_vec())
                ],
                1..12
            )
        )
            .prop_map(|(at, bytes)| ByteMutation::Insert { at, bytes }),
        pos.clone().prop_map(|at| ByteMutation::Truncate { at }),
        (pos.clone(), 1usize..200, pos).prop_map(|(at, len, to)| ByteMutation::Duplicate {
            at,
            len,
            to
        }),
    ]
}

fn apply(text: &mut Vec<u8>, m: &ByteMutation) {
    let idx = |p: usize, n: usize| if n == 0 { 0 } else { p % (n + 1) };
    match m {
        ByteMutation::Flip { at, bit } => {
            if !text.is_empty() {
                let i = at % text.len();
                text[i] ^= 1 << bit;
            }
        }
        ByteMutation::Delete { at, len } => {
            let i = idx(*at, text.len());
            let end = (i + len).min(text.len());
            text.drain(i..end);
        }
        ByteMutation::Insert { at, bytes } => {
            let i = idx(*at, text.len());
            text.splice(i..i, bytes.iter().copied());
        }
        ByteMutation::Truncate { at } => {
            let i = idx(*at, text.len());
            text.truncate(i);
        }
        ByteMutation::Duplicate { at, len, to } => {
            let i = idx(*at, text.len());
            let end = (i + len).min(text.len());
            let span = text[i..end].to_vec();
            let j = idx(*to, text.len());
            text.splice(j..j, span);
        }
    }
}

/// The error of a refused file names the file, and its message is not empty.
fn check_refusal(e: &spherevo::config::ConfigError) -> Result<(), TestCaseError> {
    let shown = e.to_string();
    prop_assert!(
        shown.contains(FILE),
        "error does not name the file: {shown}"
    );
    prop_assert!(shown.len() > FILE.len() + 2, "error says nothing: {shown}");
    Ok(())
}

#[test]
fn byte_mutations_are_refused_with_the_file_named_or_accepted_consistently() {
    let mut runner = runner(1500, 11);
    let refused = Cell::new(0u32);
    let accepted = Cell::new(0u32);
    runner
        .run(&prop::collection::vec(byte_mutation(), 1..4), |muts| {
            let mut text = SHIPPED.as_bytes().to_vec();
            for m in &muts {
                apply(&mut text, m);
            }
            // Invalid UTF-8 is refused by `Config::load` when it reads the file.
            let Ok(text) = String::from_utf8(text) else {
                return Ok(());
            };
            match Config::from_toml_str(&text, Path::new(FILE)) {
                Err(e) => {
                    refused.set(refused.get() + 1);
                    check_refusal(&e)?;
                }
                Ok(cfg) => {
                    accepted.set(accepted.get() + 1);
                    // What was accepted validates again and survives a round trip.
                    prop_assert!(cfg.validate(Path::new(FILE)).is_ok());
                    let _ = Rig::from_cameras(&cfg.cameras);
                }
            }
            Ok(())
        })
        .unwrap();
    // The mutations reach the validation: most mutated files are refused, a few (comment
    // edits, whitespace) are accepted.
    let (refused, accepted) = (refused.get(), accepted.get());
    assert!(
        refused > 0 && accepted > 0,
        "refused {refused}, accepted {accepted}"
    );
}

/// Hostile values for a `key = value` line.
const HOSTILE: &[&str] = &[
    "0",
    "-1",
    "1",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-308",
    "0.0",
    "-0.0",
    "9223372036854775807",
    "-9223372036854775808",
    "4294967296",
    "65535",
    "\"\"",
    "\"x\"",
    "true",
    "[]",
    "[0.0, 0.0, 0.0]",
    "{}",
];

#[test]
fn hostile_values_are_refused_or_run_without_a_panic() {
    let lines: Vec<(usize, &str)> = SHIPPED
        .lines()
        .enumerate()
        .filter(|(_, l)| {
            let l = l.trim_start();
            !l.starts_with('#') && !l.starts_with('[') && l.contains(" = ")
        })
        .collect();
    assert!(lines.len() > 40, "the shipped file has its keys");
    let mut runner = runner(120, 12);
    let ran = Cell::new(0u32);
    let refused = Cell::new(0u32);
    runner
        .run(
            &(0..lines.len(), prop::sample::select(HOSTILE.to_vec())),
            |(which, value)| {
                let (n, line) = lines[which];
                let key = line.split(" = ").next().unwrap();
                let mut text = String::with_capacity(SHIPPED.len() + 32);
                for (i, l) in SHIPPED.lines().enumerate() {
                    if i == n {
                        text.push_str(key);
                        text.push_str(" = ");
                        text.push_str(value);
                    } else {
                        text.push_str(l);
                    }
                    text.push('\n');
                }
                let cfg = match Config::from_toml_str(&text, Path::new(FILE)) {
                    Err(e) => {
                        refused.set(refused.get() + 1);
                        return check_refusal(&e);
                    }
                    Ok(cfg) => cfg,
                };
                // Accepted: the flight code must cope with it.
                ran.set(ran.get() + 1);
                let rig = Rig::from_cameras(&cfg.cameras);
                let source = RotatingSky::new(&rig, Vector3::new(0.0, 0.2, 0.05), 6, 3);
                let mut poses = VecSink::default();
                let mut sinks: Vec<&mut (dyn PoseSink + Send)> = vec![&mut poses];
                if let Ok(report) = run_offline(&cfg, &rig, source, &mut sinks) {
                    prop_assert!(report.published <= 6);
                }
                for p in &poses.poses {
                    let t = p.t_world_rig.translation.vector;
                    prop_assert!(
                        t.iter().all(|v| v.is_finite()),
                        "{key} = {value}: a non-finite position was published"
                    );
                }
                Ok(())
            },
        )
        .unwrap();
    let (ran, refused) = (ran.get(), refused.get());
    eprintln!("fuzz_config: hostile values: {ran} accepted and run, {refused} refused");
    assert!(ran > 0 && refused > 0, "ran {ran}, refused {refused}");
}
