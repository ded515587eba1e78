//! Mutation fuzzing of the bag reader: a small valid bag (three 32 x 24
//! cameras, 8 frame sets with ground truth, one chunk per set) is damaged in
//! `CASES` seeded ways (bit flips, truncations, splices of one part of the
//! file over or into another, zeroed runs, random bytes, and combinations),
//! then opened and iterated in both modes. Each case must end (an iteration
//! bound, and a watchdog that aborts the process if a case takes over 10 s),
//! never panic, yield at most the bag's frame sets, and, in salvage mode,
//! yield only recoverable errors or one final error. At the end, the
//! process's peak memory must stay far below what lengths taken from the
//! file could make it allocate (the reader bounds every length by the
//! file's size or a fixed cap).
//!
//! Approach: a seeded hand-rolled mutator (xorshift), not proptest, because
//! the interesting inputs are structured edits of one real file, which a
//! 40-line mutator expresses directly and deterministically (a failing case
//! prints its seed and is re-run by `SPHEREVO_FUZZ_SEED`), with no
//! shrinking machinery to slow the CI run. `CASES` = 1000 run in CI (about
//! 5 s in release); `SPHEREVO_FUZZ_CASES` raises it for a longer session.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use spherevo::bag::{BagReader, BagWriter, Recovery};
use spherevo::config::RigConfig;
use spherevo::track::GrayImage;

const CASES: u64 = 1000;
const FRAME_SETS: usize = 8;

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One structured edit of `b`; returns what it did and the first byte it
/// changed.
fn mutate(b: &mut Vec<u8>, rng: &mut Rng) -> (String, usize) {
    let n = b.len();
    match rng.below(6) {
        0 => {
            let k = 1 + rng.below(4);
            let mut first = n;
            for _ in 0..k {
                let at = rng.below(n);
                b[at] ^= 1 << rng.below(8);
                first = first.min(at);
            }
            (format!("{k} bit flips"), first)
        }
        1 => {
            let at = rng.below(n);
            b.truncate(at);
            (format!("truncated at {at}"), at)
        }
        2 => {
            let (from, to, len) = (rng.below(n), rng.below(n), 1 + rng.below(4096));
            let len = len.min(n - from).min(n - to);
            let part = b[from..from + len].to_vec();
            b[to..to + len].copy_from_slice(&part);
            (format!("{len} bytes from {from} copied over {to}"), to)
        }
        3 => {
            let (from, to, len) = (rng.below(n), rng.below(n), 1 + rng.below(4096));
            let len = len.min(n - from);
            let part = b[from..from + len].to_vec();
            b.splice(to..to, part);
            (format!("{len} bytes from {from} inserted at {to}"), to)
        }
        4 => {
            let (at, len) = (rng.below(n), 1 + rng.below(512));
            let len = len.min(n - at);
            b[at..at + len].fill(0);
            (format!("{len} bytes zeroed at {at}"), at)
        }
        _ => {
            // Random bytes, often over a length field (record headers are
            // 9 bytes: opcode + u64 length).
            let (at, len) = (rng.below(n), 1 + rng.below(16));
            let len = len.min(n - at);
            for v in &mut b[at..at + len] {
                *v = rng.next() as u8;
            }
            (format!("{len} random bytes at {at}"), at)
        }
    }
}

/// End of the chunk of the first frame set: the bag's head (header,
/// `rig.toml`, the schemas and channels chunk) and one frame set.
fn end_of_first_set(bytes: &[u8]) -> usize {
    let (mut pos, mut chunks) = (8, 0);
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let opcode = bytes[pos];
        pos += 9 + len;
        if opcode == 0x06 {
            chunks += 1;
            if chunks == 2 {
                return pos;
            }
        }
    }
    panic!("the bag has fewer than two chunks");
}

fn write_bag(path: &Path) {
    let mut rig = RigConfig::builtin_uav();
    for c in &mut rig.cameras {
        c.width = 32;
        c.height = 24;
        c.cx = 16.0;
        c.cy = 12.0;
    }
    let mut w = BagWriter::create(path, &rig).unwrap();
    for n in 0..FRAME_SETS {
        let img = GrayImage::from_fn(32, 24, |x, y| ((x * 7 + y * 3) ^ n) as u8);
        let views = [img.view(), img.view(), img.view()];
        let gt = Isometry3::translation(n as f64 * 0.1, 0.0, 0.0);
        w.write_frame_set(1_000 + n as u64 * 33_333_333, &views, Some(&gt))
            .unwrap();
    }
    w.finish().unwrap();
}

/// Opens and iterates; returns frame sets read. Panics on a broken rule.
fn read(path: &Path, recovery: Recovery, what: &str) -> usize {
    let Ok(reader) = BagReader::open_with(path, recovery) else {
        return 0;
    };
    let Ok(sets) = reader.frame_sets() else {
        return 0;
    };
    let (mut ok, mut items, mut fatal) = (0, 0, false);
    for item in sets {
        items += 1;
        assert!(items < 10_000, "{what}: the iterator does not end");
        assert!(!fatal, "{what}: an item after a fatal error");
        match item {
            Ok(set) => {
                assert_eq!(set.images.len(), 3, "{what}");
                ok += 1;
            }
            Err(e) if e.is_recoverable() => {}
            Err(_) => fatal = true,
        }
    }
    assert!(
        ok <= FRAME_SETS,
        "{what}: {ok} frame sets from a bag of {FRAME_SETS}"
    );
    ok
}

fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[test]
fn mutated_bags_never_panic_hang_or_overallocate() {
    let dir = std::env::temp_dir().join(format!("spherevo-bag-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("good.mcap");
    write_bag(&good);
    let bytes = std::fs::read(&good).unwrap();
    assert_eq!(read(&good, Recovery::Strict, "the valid bag"), FRAME_SETS);
    assert_eq!(read(&good, Recovery::Salvage, "the valid bag"), FRAME_SETS);

    let cases = std::env::var("SPHEREVO_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(CASES);
    let first_seed = std::env::var("SPHEREVO_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok());
    // Watchdog: a case running for more than 10 s is a hang.
    let current = Arc::new(AtomicU64::new(u64::MAX));
    let started = Arc::new(AtomicU64::new(0));
    let t0 = Instant::now();
    {
        let (current, started) = (current.clone(), started.clone());
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_millis(500));
            let seed = current.load(Ordering::Relaxed);
            let since = t0.elapsed().as_millis() as u64 - started.load(Ordering::Relaxed);
            if seed != u64::MAX && since > 10_000 {
                eprintln!("bag fuzz: case with seed {seed} hangs (> 10 s); aborting");
                std::process::abort();
            }
        });
    }
    let path = dir.join("mutated.mcap");
    let intact_head = end_of_first_set(&bytes);
    let (mut salvaged_any, mut salvaged_sets, mut after_head) = (0, 0, 0);
    for case in 0..cases {
        let seed = first_seed.map_or(0x5EED_0000 + case, |s: u64| s + case);
        let mut rng = Rng(seed | 1);
        let mut b = bytes.clone();
        let mut what = Vec::new();
        let mut first = usize::MAX;
        for _ in 0..1 + rng.below(3) {
            if b.is_empty() {
                break;
            }
            let (did, at) = mutate(&mut b, &mut rng);
            what.push(did);
            first = first.min(at);
        }
        let what = format!("seed {seed}: {}", what.join(", "));
        std::fs::write(&path, &b).unwrap();
        started.store(t0.elapsed().as_millis() as u64, Ordering::Relaxed);
        current.store(seed, Ordering::Relaxed);
        let strict = read(&path, Recovery::Strict, &what);
        let salvage = read(&path, Recovery::Salvage, &what);
        current.store(u64::MAX, Ordering::Relaxed);
        // Salvage reads at least what strict mode reads before its error
        // (minus a set left incomplete by a skipped message).
        assert!(
            salvage + 1 >= strict,
            "{what}: strict {strict}, salvage {salvage}"
        );
        // Damage only after the first frame set: salvage reads at least it.
        if first >= intact_head {
            after_head += 1;
            assert!(salvage >= 1, "{what}: nothing salvaged");
        }
        salvaged_any += (salvage > 0) as u64;
        salvaged_sets += salvage;
    }
    eprintln!(
        "bag fuzz: {cases} cases in {:.1} s ({after_head} damaged only after the first set); \
         {salvaged_any} salvaged something, {salvaged_sets} frame sets in all; peak RSS {:?} KiB",
        t0.elapsed().as_secs_f64(),
        peak_rss_kib()
    );
    assert!(
        after_head * 4 >= cases,
        "{after_head} of {cases}: the edits miss the data"
    );
    if let Some(kib) = peak_rss_kib() {
        assert!(kib < 256 << 10, "peak RSS {kib} KiB");
    }
    std::fs::remove_dir_all(&dir).ok();
}
