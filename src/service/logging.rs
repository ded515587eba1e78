//! Where `tracing` events go: the systemd journal when the process runs
//! under systemd, stderr otherwise.
//!
//! systemd sets `INVOCATION_ID` for every unit it runs and `JOURNAL_STREAM`
//! (`device:inode`) when stdout/stderr are connected to the journal. Either
//! selects the native journal protocol (tracing-journald): structured
//! fields survive as journal fields, priorities map to levels. If the
//! journal socket is missing the subscriber falls back to stderr. A
//! `JOURNAL_STREAM` that does not describe our stderr (inherited by a child
//! whose stderr was redirected) does not count, as `systemd.exec(5)`
//! advises.
//!
//! The level filter is `RUST_LOG` (tracing-subscriber's `EnvFilter` syntax,
//! e.g. `spherevo=debug`), else the given default.

use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::EnvFilter;

/// Where the events went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogTarget {
    Journald,
    Stderr,
    /// A global subscriber was already installed (by an earlier call, or by
    /// the embedding program): it is left alone.
    Existing,
}

/// Whether the environment says we run under systemd: `INVOCATION_ID` set,
/// or `JOURNAL_STREAM` naming our stderr (`stderr_dev_ino`).
pub fn under_systemd(
    invocation_id: Option<&str>,
    journal_stream: Option<&str>,
    stderr_dev_ino: Option<(u64, u64)>,
) -> bool {
    if invocation_id.is_some_and(|s| !s.is_empty()) {
        return true;
    }
    let Some(js) = journal_stream else {
        return false;
    };
    let mut it = js.trim().splitn(2, ':');
    let dev = it.next().and_then(|d| d.parse::<u64>().ok());
    let ino = it.next().and_then(|i| i.parse::<u64>().ok());
    match (dev, ino, stderr_dev_ino) {
        (Some(d), Some(i), Some(s)) => (d, i) == s,
        _ => false,
    }
}

/// Device and inode of our stderr.
fn stderr_dev_ino() -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata("/proc/self/fd/2").ok()?;
    Some((m.dev(), m.ino()))
}

/// Installs the global subscriber (once; later calls return `Existing`).
pub fn init(default_filter: &str) -> LogTarget {
    let filter =
        || EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    let systemd = under_systemd(
        std::env::var("INVOCATION_ID").ok().as_deref(),
        std::env::var("JOURNAL_STREAM").ok().as_deref(),
        stderr_dev_ino(),
    );
    if systemd {
        if let Ok(layer) = tracing_journald::layer() {
            return match tracing_subscriber::registry()
                .with(filter())
                .with(layer)
                .try_init()
            {
                Ok(()) => LogTarget::Journald,
                Err(_) => LogTarget::Existing,
            };
        }
    }
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    match tracing_subscriber::fmt()
        .with_env_filter(filter())
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .with_target(true)
        .try_init()
    {
        Ok(()) => LogTarget::Stderr,
        Err(_) => LogTarget::Existing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn systemd_is_recognised_from_its_variables() {
        assert!(under_systemd(Some("0123abcd"), None, None));
        assert!(!under_systemd(Some(""), None, None));
        assert!(!under_systemd(None, None, Some((1, 2))));
        assert!(under_systemd(None, Some("24:1234"), Some((24, 1234))));
        // Inherited from a parent whose stderr was the journal: not ours.
        assert!(!under_systemd(None, Some("24:1234"), Some((24, 99))));
        assert!(!under_systemd(None, Some("garbage"), Some((24, 1234))));
    }
}
