//! SIGTERM and SIGINT: a graceful stop.
//!
//! The first SIGTERM or SIGINT sets a flag (signal-hook: an atomic store,
//! async-signal-safe); the service watches it and raises the pipeline's stop
//! flag, the pipeline drains, every sink's `PoseSink::finish` runs (files
//! flushed, publishers closed) and the process exits 0. systemd's
//! `systemctl stop` sends SIGTERM once and SIGKILL only after
//! `TimeoutStopSec`. A second signal while the first is being handled exits
//! at once with status 128 + signal (a stop that hangs can still be
//! interrupted with a second Ctrl-C).
//!
//! The handlers are process-wide by nature (the only global state of the
//! service); [`SignalGuard`] unregisters them when dropped, so a library
//! user gets its previous signal behaviour back after `Service::run`.

use std::io;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::SigId;

/// Registered SIGTERM/SIGINT handlers, unregistered on drop.
pub struct SignalGuard {
    flag: Arc<AtomicBool>,
    which: Arc<AtomicUsize>,
    ids: Vec<SigId>,
}

impl SignalGuard {
    /// Registers the handlers.
    pub fn install() -> io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        let which = Arc::new(AtomicUsize::new(0));
        let mut guard = Self {
            flag: Arc::clone(&flag),
            which: Arc::clone(&which),
            ids: Vec::with_capacity(6),
        };
        for sig in [SIGTERM, SIGINT] {
            // Order matters: the exit runs first and fires only when the
            // flag was already set by an earlier signal.
            guard
                .ids
                .push(signal_hook::flag::register_conditional_shutdown(
                    sig,
                    128 + sig,
                    Arc::clone(&flag),
                )?);
            guard.ids.push(signal_hook::flag::register_usize(
                sig,
                Arc::clone(&which),
                sig as usize,
            )?);
            guard
                .ids
                .push(signal_hook::flag::register(sig, Arc::clone(&flag))?);
        }
        Ok(guard)
    }

    /// A stop was asked for.
    pub fn requested(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }

    /// Name of the signal that asked for the stop.
    pub fn signal_name(&self) -> Option<&'static str> {
        match self.which.load(Ordering::SeqCst) as i32 {
            0 => None,
            SIGTERM => Some("SIGTERM"),
            SIGINT => Some("SIGINT"),
            _ => Some("signal"),
        }
    }
}

impl Drop for SignalGuard {
    fn drop(&mut self) {
        for id in self.ids.drain(..) {
            signal_hook::low_level::unregister(id);
        }
    }
}
