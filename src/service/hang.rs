//! A test hook that hangs the pipeline on demand, so that a test can watch
//! systemd's watchdog fire (`WatchdogSec`) and restart the daemon
//! (`hil-tests/run-systemd`).
//!
//! Only honoured when the environment variable `SPHEREVO_TEST_HANG_FILE`
//! names a file (e.g. `Environment=SPHEREVO_TEST_HANG_FILE=/tmp/spherevo-hang`
//! in a unit drop-in); unset, the hook costs one branch per pose. While set,
//! the publish path looks for that file at most every [`CHECK_PERIOD`]; once
//! it exists, the file is removed (so the restarted daemon runs normally) and
//! the publish thread blocks for good: no pose is published and `WATCHDOG=1`
//! is no longer sent, as when a stage is stuck. A file the daemon may not
//! remove (another user's, in sticky `/tmp`) disables the hook instead: create
//! it as the service's user.

use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The environment variable naming the trigger file.
pub const ENV: &str = "SPHEREVO_TEST_HANG_FILE";
/// How often the publish path looks for the file.
pub const CHECK_PERIOD: Duration = Duration::from_millis(100);

/// The hook's state (one per service).
#[derive(Debug, Default)]
pub struct HangHook {
    path: Option<PathBuf>,
    next_check: Option<Instant>,
}

impl HangHook {
    /// From [`ENV`]; disabled when unset or empty.
    pub fn from_env() -> Self {
        Self::new(
            std::env::var_os(ENV)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from),
        )
    }

    pub fn new(path: Option<PathBuf>) -> Self {
        Self {
            path,
            next_check: None,
        }
    }

    pub fn enabled(&self) -> bool {
        self.path.is_some()
    }

    /// Whether the pipeline must hang now: the file exists (it is removed).
    pub fn triggered(&mut self, now: Instant) -> bool {
        let Some(path) = &self.path else {
            return false;
        };
        if self.next_check.is_some_and(|t| now < t) {
            return false;
        }
        self.next_check = Some(now + CHECK_PERIOD);
        if !path.exists() {
            return false;
        }
        // Consumed, or not honoured: a file the daemon cannot remove would
        // hang every restarted daemon too.
        match std::fs::remove_file(path) {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!(
                    "{ENV}: cannot remove {} ({e}): the hook is not triggered",
                    path.display()
                );
                self.path = None;
                false
            }
        }
    }

    /// Blocks the calling thread for good (the test hook's hang).
    pub fn hang(&self) -> ! {
        tracing::warn!(
            "{ENV}: test hook triggered, the publish thread hangs (no pose, no watchdog ping)"
        );
        loop {
            std::thread::sleep(Duration::from_secs(3600));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unset_never_triggers() {
        let mut h = HangHook::new(None);
        assert!(!h.enabled());
        assert!(!h.triggered(Instant::now()));
    }

    #[test]
    fn triggers_once_when_the_file_appears_and_removes_it() {
        let path = std::env::temp_dir().join(format!("spherevo-hang-test-{}", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let mut h = HangHook::new(Some(path.clone()));
        let t0 = Instant::now();
        assert!(h.enabled());
        assert!(!h.triggered(t0));
        std::fs::write(&path, b"").unwrap();
        // Within the check period the file is not looked at.
        assert!(!h.triggered(t0 + CHECK_PERIOD / 2));
        assert!(h.triggered(t0 + CHECK_PERIOD));
        assert!(!path.exists(), "the trigger file is consumed");
        assert!(!h.triggered(t0 + CHECK_PERIOD * 3));
    }

    #[test]
    fn a_file_it_cannot_remove_disables_the_hook() {
        // A directory: it exists, and remove_file refuses it.
        let dir = std::env::temp_dir().join(format!("spherevo-hang-dir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut h = HangHook::new(Some(dir.clone()));
        assert!(!h.triggered(Instant::now()));
        assert!(!h.enabled(), "disabled after the failed removal");
        std::fs::remove_dir(&dir).unwrap();
    }
}
