//! Damaged bags as a crash or a bad card leaves them, replayed by the binary
//! and read by the library: a bag cut at 70 % (no footer) replays its
//! complete chunks, a flipped byte in one chunk's image data loses only that
//! chunk's frame set (`skipped_frames`), `--strict` refuses both, a writer
//! that never finished (dropped, or a `sim` process killed with SIGKILL)
//! leaves a bag whose synced chunks all replay.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

mod common;
use common::tiny_rig;
use common::{ok, refused, spherevo, temp_dir};

use spherevo::bag::{BagError, BagReader, BagWriter, Recovery};
use spherevo::track::GrayImage;

fn sim_bag(path: &Path, frames: u32) {
    ok(&spherevo()
        .args([
            "sim",
            "--frames",
            &frames.to_string(),
            "--seed",
            "5",
            "--out",
        ])
        .arg(path)
        .output()
        .unwrap());
}

/// `(offset, length)` of every top-level chunk record, walking the records
/// from the start magic (the test's own reading of the MCAP layout).
fn chunk_records(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut pos = 8;
    let mut chunks = Vec::new();
    while pos + 9 <= bytes.len() {
        let opcode = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if opcode == 0x0F || pos + 9 + len > bytes.len() {
            break; // data end, or cut
        }
        if opcode == 0x06 {
            chunks.push((pos, 9 + len));
        }
        pos += 9 + len;
    }
    chunks
}

fn replay_json(bag: &Path) -> (serde_json::Value, String, String) {
    let out = spherevo()
        .arg("replay")
        .arg(bag)
        .arg("--json")
        .output()
        .unwrap();
    let stdout = ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let j = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    (j, stdout, stderr)
}

#[test]
fn truncated_and_flipped_bags_replay_what_is_intact() {
    const FRAMES: u64 = 20;
    let dir = temp_dir("bag-salvage");
    let bag = dir.join("flight.mcap");
    sim_bag(&bag, FRAMES as u32);
    let bytes = std::fs::read(&bag).unwrap();
    let chunks = chunk_records(&bytes);
    // The schemas and channels chunk, then one chunk per frame set.
    assert_eq!(chunks.len() as u64, FRAMES + 1, "{chunks:?}");

    // Cut at 70 %: no footer, no summary.
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let (j, stdout, stderr) = replay_json(&cut);
    let frames = j["frames"].as_u64().unwrap();
    assert!((12..=14).contains(&frames), "{frames} of {FRAMES}: {j}");
    assert_eq!(j["skipped_frames"], 0, "{j}");
    assert!(j["ate_rmse_m"].as_f64().is_some(), "{j}");
    assert!(stdout.contains("ATE"), "{stdout}");
    assert!(
        stderr.contains("cut.mcap") && stderr.contains("salvaging") && stderr.contains("byte"),
        "{stderr}"
    );
    assert!(
        stderr.contains(&format!("recovered {frames} frame sets")),
        "{stderr}"
    );
    // feed preloads the same frame sets (then fails on the missing device).
    let devices = "/nonexistent/v0,/nonexistent/v1,/nonexistent/v2";
    let feed = spherevo()
        .arg("feed")
        .arg(&cut)
        .args(["--devices", devices])
        .output()
        .unwrap();
    let feed_err = refused(&feed, "/nonexistent/v0");
    assert!(feed_err.contains("salvaging"), "{feed_err}");
    let feed = spherevo()
        .arg("feed")
        .arg(&cut)
        .args(["--devices", devices, "--strict"])
        .output()
        .unwrap();
    refused(&feed, "truncated: no MCAP footer");
    let strict = spherevo()
        .arg("replay")
        .arg(&cut)
        .arg("--strict")
        .output()
        .unwrap();
    refused(&strict, "truncated: no MCAP footer");

    // One flipped byte in the middle of frame set 9's chunk (its image data).
    let (at, len) = chunks[10];
    let mut flipped = bytes.clone();
    flipped[at + len / 2] ^= 0x5A;
    let bad = dir.join("flipped.mcap");
    std::fs::write(&bad, &flipped).unwrap();
    let (j, stdout, stderr) = replay_json(&bad);
    assert!(
        stdout.contains("skipped frame sets (damaged bag): 1"),
        "{stdout}"
    );
    assert_eq!(j["frames"], FRAMES - 1, "{j}");
    assert_eq!(j["skipped_frames"], 1, "{j}");
    assert!(
        stderr.contains(&format!("skipped the chunk at byte {at} (1 frame sets)")),
        "{stderr}"
    );
    let strict = spherevo()
        .arg("replay")
        .arg(&bad)
        .arg("--strict")
        .output()
        .unwrap();
    refused(&strict, &format!("chunk at byte {at}"));

    // Both at once: cut and flipped, salvaged by the linear scan; the lost
    // chunk is counted from its message index records.
    let both = dir.join("both.mcap");
    std::fs::write(&both, &flipped[..bytes.len() * 7 / 10]).unwrap();
    let (j, _, _) = replay_json(&both);
    assert_eq!(j["skipped_frames"], 1, "{j}");
    assert_eq!(j["frames"].as_u64().unwrap(), frames - 1, "{j}");
    // The first frame set's chunk lost too: it declared the ground truth's
    // channel, which the scan then finds in the next intact chunk.
    let (at1, len1) = chunks[1];
    let mut flipped2 = flipped[..bytes.len() * 7 / 10].to_vec();
    flipped2[at1 + len1 / 2] ^= 0x5A;
    std::fs::write(&both, &flipped2).unwrap();
    let (j, _, _) = replay_json(&both);
    assert_eq!(j["skipped_frames"], 2, "{j}");
    assert_eq!(j["frames"].as_u64().unwrap(), frames - 2, "{j}");
    assert!(j["ate_rmse_m"].as_f64().is_some(), "{j}");

    // calibrate and feed take the flag too.
    let strict = spherevo()
        .arg("calibrate")
        .arg(&cut)
        .arg("--strict")
        .output()
        .unwrap();
    refused(&strict, "truncated");
    std::fs::remove_dir_all(&dir).ok();
}

fn salvaged_sets(path: &Path) -> (u64, u64) {
    let reader = BagReader::open_with(path, Recovery::Salvage).unwrap();
    let mut sets = reader.frame_sets().unwrap();
    let mut n = 0;
    for item in sets.by_ref() {
        match item {
            Ok(_) => n += 1,
            Err(e) => assert!(e.is_recoverable(), "{e}"),
        }
    }
    (n, sets.skipped_frame_sets())
}

#[test]
fn a_writer_that_never_finished_leaves_every_written_set_readable() {
    let dir = temp_dir("bag-unfinished");
    let path = dir.join("unfinished.mcap");
    let rig = tiny_rig();
    let mut w = BagWriter::create(&path, &rig).unwrap();
    let mut sizes = vec![std::fs::metadata(&path).unwrap().len()];
    for n in 0..6u64 {
        let img = GrayImage::from_fn(32, 24, |x, y| (x * 7 + y * 3 + n as usize) as u8);
        let views = [img.view(), img.view(), img.view()];
        w.write_frame_set(1_000 + n * 33_333_333, &views, None)
            .unwrap();
        // What write_frame_set acknowledged is in the file.
        sizes.push(std::fs::metadata(&path).unwrap().len());
    }
    // As a SIGKILL would: no finish, no Drop (no summary).
    std::mem::forget(w);
    match BagReader::open(&path) {
        Err(BagError::Truncated { .. }) => {}
        other => panic!("strict open of an unfinished bag: {other:?}"),
    }
    let reader = BagReader::open_with(&path, Recovery::Salvage).unwrap();
    let note = reader.salvage_note().expect("salvaged").clone();
    assert_eq!(note.end, note.file_len, "{note}");
    assert_eq!(reader.frame_set_count(), 6);
    assert_eq!(salvaged_sets(&path), (6, 0));
    // Cut anywhere: every set whose chunk is whole is read, none other
    // (its message index records, after the chunk, may be cut).
    let bytes = std::fs::read(&path).unwrap();
    let chunk_ends: Vec<usize> = chunk_records(&bytes)[1..]
        .iter()
        .map(|&(at, len)| at + len)
        .collect();
    assert_eq!(chunk_ends.len(), 6);
    for (k, &end) in chunk_ends.iter().enumerate() {
        assert!(end <= sizes[k + 1] as usize && end > sizes[k] as usize);
    }
    let cut = dir.join("cut.mcap");
    for end in (sizes[0] as usize..bytes.len()).step_by(41) {
        std::fs::write(&cut, &bytes[..end]).unwrap();
        let whole = chunk_ends.iter().filter(|&&e| e <= end).count() as u64;
        assert_eq!(
            salvaged_sets(&cut),
            (whole, 0),
            "cut at {end} of {}",
            bytes.len()
        );
    }
    // Cut inside the rig attachment or the channels: refused, naming why.
    std::fs::write(&cut, &bytes[..sizes[0] as usize - 5]).unwrap();
    let e = BagReader::open_with(&cut, Recovery::Salvage).unwrap_err();
    assert!(e.to_string().contains("cut.mcap"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_sim_killed_with_sigkill_leaves_a_bag_that_replays() {
    let dir = temp_dir("bag-sigkill");
    let bag = dir.join("killed.mcap");
    let mut child = spherevo()
        .args(["sim", "--frames", "300", "--seed", "2", "--out"])
        .arg(&bag)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until a few frame sets are on disk (each is ~1 MB of chunk).
    let t0 = Instant::now();
    while std::fs::metadata(&bag).map_or(0, |m| m.len()) < 6 << 20 {
        assert!(t0.elapsed() < Duration::from_secs(120), "sim wrote nothing");
        assert!(child.try_wait().unwrap().is_none(), "sim ended early");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let (j, _, stderr) = replay_json(&bag);
    let frames = j["frames"].as_u64().unwrap();
    assert!((4..300).contains(&frames), "{frames}: {j}");
    assert!(stderr.contains("salvaging"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_damaged_summary_falls_back_to_the_linear_scan() {
    let dir = temp_dir("bag-summary");
    let path = dir.join("summary.mcap");
    let rig = tiny_rig();
    let mut w = BagWriter::create(&path, &rig).unwrap();
    for n in 0..5u64 {
        let img = GrayImage::from_fn(32, 24, |x, y| (x + y * 5 + n as usize) as u8);
        let views = [img.view(), img.view(), img.view()];
        w.write_frame_set(1_000 + n * 33_333_333, &views, None)
            .unwrap();
    }
    w.finish().unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    // The summary section starts at the offset the footer gives (footer:
    // opcode, length, summary_start, ... then the 8-byte end magic).
    let footer = bytes.len() - 8 - 29;
    let summary_start =
        u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap()) as usize;
    bytes[summary_start + 20] ^= 0xFF;
    std::fs::write(&path, &bytes).unwrap();
    match BagReader::open(&path) {
        Err(BagError::Corrupt { detail, .. }) => assert!(detail.contains("CRC"), "{detail}"),
        other => panic!("strict open of a bag with a damaged summary: {other:?}"),
    }
    let reader = BagReader::open_with(&path, Recovery::Salvage).unwrap();
    let note = reader.salvage_note().expect("salvaged").clone();
    assert!(
        note.reason.contains("summary section CRC mismatch"),
        "{note}"
    );
    assert!(note.stop.contains("end of the data section"), "{note}");
    assert_eq!(reader.frame_set_count(), 5);
    assert_eq!(salvaged_sets(&path), (5, 0));
    std::fs::remove_dir_all(&dir).ok();
}
