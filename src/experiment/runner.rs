//! Runs trials of an experiment on both cores, deterministically.
//!
//! Every trial draws from its own generator, seeded from the experiment seed,
//! the sweep index and the trial index, so a result does not depend on how
//! trials are split across threads.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The generator of one trial.
pub fn trial_rng(seed: u64, x_index: usize, trial: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(((x_index as u64) << 32) | trial as u64);
    rng
}

/// Runs `f(trial, rng)` for every trial on `threads` threads and returns the
/// results in trial order.
pub fn run_trials<T, F>(trials: usize, seed: u64, x_index: usize, threads: usize, f: F) -> Vec<T>
where
    T: Send,
    F: Fn(usize, &mut ChaCha8Rng) -> T + Sync,
{
    let threads = threads.clamp(1, 64).min(trials.max(1));
    let mut out: Vec<Option<T>> = (0..trials).map(|_| None).collect();
    std::thread::scope(|s| {
        let chunks: Vec<&mut [Option<T>]> = {
            let per = trials.div_ceil(threads).max(1);
            out.chunks_mut(per).collect()
        };
        let per = trials.div_ceil(threads).max(1);
        for (c, chunk) in chunks.into_iter().enumerate() {
            let f = &f;
            s.spawn(move || {
                for (j, slot) in chunk.iter_mut().enumerate() {
                    let trial = c * per + j;
                    let mut rng = trial_rng(seed, x_index, trial);
                    *slot = Some(f(trial, &mut rng));
                }
            });
        }
    });
    out.into_iter().flatten().collect()
}

/// Threads to use: the machine's parallelism.
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn results_do_not_depend_on_threads() {
        let f = |t: usize, rng: &mut ChaCha8Rng| (t, rng.gen::<u64>());
        let a = run_trials(37, 5, 2, 1, f);
        let b = run_trials(37, 5, 2, 3, f);
        assert_eq!(a, b);
        assert_eq!(a.len(), 37);
        assert!(a.iter().enumerate().all(|(i, (t, _))| i == *t));
    }
}
