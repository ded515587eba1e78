//! CPU pinning and real-time priority of the pipeline's threads, from the
//! `[threads]` table.
//!
//! # What is applied, where
//! Each pipeline thread calls [`ThreadPlan::apply`] first thing (through
//! [`PipelineBuilder::on_thread_start`](crate::pipeline::PipelineBuilder::on_thread_start));
//! the capture/source thread is the caller of `Pipeline::run`, so the service
//! applies its settings around the run and restores the caller's state after
//! ([`SavedThreadState`]). Per thread:
//! - **affinity**: `sched_setaffinity(0, {cpu})` pins the calling thread (pid
//!   0 = the calling thread on Linux) to one CPU. Tracking worker `k` takes
//!   `cpus_tracking[k % len]`.
//! - **priority**: `pthread_setschedparam(self, SCHED_FIFO, prio)` when
//!   `rt_priority_* > 0`. SCHED_FIFO needs `CAP_SYS_NICE` or a `RLIMIT_RTPRIO`
//!   at least `prio` (the systemd unit grants both). Refused (`EPERM`), the
//!   thread keeps normal scheduling and one warning names it: a VO that runs
//!   unprivileged is slower under load, not broken.
//! - **name**: `prctl(PR_SET_NAME)` (`sv-track0`, `sv-estim`, ...), so `top -H`
//!   and `ps -L` show which stage is which.
//!
//! Nothing here panics: every failure is returned as a [`ThreadError`]
//! naming the thread and logged by [`ThreadPlan::apply_logged`].

use std::io;

use crate::pipeline::options::MAX_CPU;
use crate::pipeline::{Stage, ThreadsConfig};

/// A pipeline thread, including the capture/source (driver) thread the
/// pipeline itself does not spawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Source,
    Stage(Stage),
}

impl Role {
    /// The thread's name in logs (`tracking-1`, `estimation`, ...).
    pub fn name(self) -> String {
        match self {
            Role::Source => "source".into(),
            Role::Stage(Stage::Tracking(k)) => format!("tracking-{k}"),
            Role::Stage(Stage::Estimation) => "estimation".into(),
            Role::Stage(Stage::Publish) => "publish".into(),
            Role::Stage(Stage::BundleAdjustment) => "bundle-adjustment".into(),
        }
    }

    /// The kernel's thread name (at most 15 bytes).
    fn comm(self) -> String {
        match self {
            Role::Source => "sv-source".into(),
            Role::Stage(Stage::Tracking(k)) => format!("sv-track{k}"),
            Role::Stage(Stage::Estimation) => "sv-estim".into(),
            Role::Stage(Stage::Publish) => "sv-publish".into(),
            Role::Stage(Stage::BundleAdjustment) => "sv-ba".into(),
        }
    }
}

/// What one thread gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ThreadSettings {
    /// Pin to this CPU (None: any CPU).
    pub cpu: Option<u32>,
    /// SCHED_FIFO priority, 1..=99; 0: normal scheduling.
    pub rt_priority: u32,
}

/// Why a setting could not be applied (the thread runs on regardless).
#[derive(Debug, thiserror::Error)]
pub enum ThreadError {
    #[error("thread {thread}: cannot pin to CPU {cpu}: {source}")]
    Affinity {
        thread: String,
        cpu: u32,
        #[source]
        source: io::Error,
    },
    #[error(
        "thread {thread}: SCHED_FIFO priority {priority} refused ({source}); \
         running with normal scheduling (needs CAP_SYS_NICE or LimitRTPRIO)"
    )]
    Priority {
        thread: String,
        priority: u32,
        #[source]
        source: io::Error,
    },
}

/// The settings of every thread, from `[threads]`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ThreadPlan {
    cpus_tracking: Vec<u32>,
    source: ThreadSettings,
    tracking_priority: u32,
    estimation: ThreadSettings,
    publish: ThreadSettings,
    bundle_adjustment: ThreadSettings,
}

impl ThreadPlan {
    pub fn from_config(t: &ThreadsConfig) -> Self {
        Self {
            cpus_tracking: t.cpus_tracking.clone(),
            source: ThreadSettings {
                cpu: t.cpu_source,
                rt_priority: t.rt_priority_source,
            },
            tracking_priority: t.rt_priority_tracking,
            estimation: ThreadSettings {
                cpu: t.cpu_estimation,
                rt_priority: t.rt_priority_estimation,
            },
            publish: ThreadSettings {
                cpu: t.cpu_publish,
                rt_priority: t.rt_priority_publish,
            },
            bundle_adjustment: ThreadSettings {
                cpu: t.cpu_bundle_adjustment,
                rt_priority: t.rt_priority_bundle_adjustment,
            },
        }
    }

    /// The settings of a thread.
    pub fn settings(&self, role: Role) -> ThreadSettings {
        match role {
            Role::Source => self.source,
            Role::Stage(Stage::Tracking(k)) => ThreadSettings {
                cpu: (!self.cpus_tracking.is_empty())
                    .then(|| self.cpus_tracking[k % self.cpus_tracking.len()]),
                rt_priority: self.tracking_priority,
            },
            Role::Stage(Stage::Estimation) => self.estimation,
            Role::Stage(Stage::Publish) => self.publish,
            Role::Stage(Stage::BundleAdjustment) => self.bundle_adjustment,
        }
    }

    /// Names the calling thread after `role`, then pins it and sets its
    /// priority; what failed is returned (the thread runs on regardless).
    pub fn apply(&self, role: Role) -> Vec<ThreadError> {
        set_current_name(&role.comm());
        apply_current(&role.name(), self.settings(role))
    }

    /// [`apply`](Self::apply), logging each failure as a warning and each
    /// applied setting at debug level.
    pub fn apply_logged(&self, role: Role) {
        let s = self.settings(role);
        let errors = self.apply(role);
        for e in &errors {
            tracing::warn!(thread = %role.name(), "{e}");
        }
        if errors.is_empty() && (s.cpu.is_some() || s.rt_priority > 0) {
            tracing::debug!(thread = %role.name(), cpu = ?s.cpu, rt_priority = s.rt_priority,
                "thread settings applied");
        }
    }

    /// The hook for `PipelineBuilder::on_thread_start`.
    pub fn hook(self) -> impl Fn(Stage) + Send + Sync + 'static {
        move |stage| self.apply_logged(Role::Stage(stage))
    }
}

/// Pins the calling thread and sets its scheduling; returns the failures.
pub fn apply_current(thread: &str, s: ThreadSettings) -> Vec<ThreadError> {
    let mut errors = Vec::new();
    if let Some(cpu) = s.cpu {
        if let Err(source) = set_current_affinity(&[cpu]) {
            errors.push(ThreadError::Affinity {
                thread: thread.to_string(),
                cpu,
                source,
            });
        }
    }
    if s.rt_priority > 0 {
        if let Err(source) = set_current_fifo(s.rt_priority) {
            errors.push(ThreadError::Priority {
                thread: thread.to_string(),
                priority: s.rt_priority,
                source,
            });
        }
    }
    errors
}

/// The CPUs the calling thread may run on (`sched_getaffinity`).
pub fn current_affinity() -> io::Result<Vec<u32>> {
    // SAFETY: cpu_set_t is a plain bit array; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 is the calling thread; the size is that of `set`, which
    // the kernel fills.
    let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if r != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok((0..=MAX_CPU)
        // SAFETY: every index is below CPU_SETSIZE (1024 = MAX_CPU + 1).
        .filter(|&c| unsafe { libc::CPU_ISSET(c as usize, &set) })
        .collect())
}

/// Restricts the calling thread to `cpus` (`sched_setaffinity`).
pub fn set_current_affinity(cpus: &[u32]) -> io::Result<()> {
    // SAFETY: as in `current_affinity`.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        if c > MAX_CPU {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("CPU {c} beyond {MAX_CPU}"),
            ));
        }
        // SAFETY: c < CPU_SETSIZE, checked above.
        unsafe { libc::CPU_SET(c as usize, &mut set) };
    }
    // SAFETY: pid 0 is the calling thread; `set` is initialised and sized.
    let r = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if r != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// The calling thread's scheduling policy and priority
/// (`libc::SCHED_OTHER`/`SCHED_FIFO`/..., priority).
pub fn current_scheduling() -> io::Result<(i32, i32)> {
    let mut policy = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pthread_self() is the live calling thread; both outputs are
    // valid, writable locals.
    let r = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
    if r != 0 {
        return Err(io::Error::from_raw_os_error(r));
    }
    Ok((policy, param.sched_priority))
}

/// Sets the calling thread's policy and priority.
fn set_current_scheduling(policy: i32, priority: i32) -> io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pthread_self() is the live calling thread; `param` is valid.
    let r = unsafe { libc::pthread_setschedparam(libc::pthread_self(), policy, &param) };
    if r != 0 {
        return Err(io::Error::from_raw_os_error(r));
    }
    Ok(())
}

/// SCHED_FIFO at `priority` (1..=99) for the calling thread.
pub fn set_current_fifo(priority: u32) -> io::Result<()> {
    if !(1..=99).contains(&priority) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("SCHED_FIFO priority {priority} outside 1..=99"),
        ));
    }
    set_current_scheduling(libc::SCHED_FIFO, priority as i32)
}

/// Names the calling thread (best effort, truncated to 15 bytes).
fn set_current_name(name: &str) {
    let mut buf = [0u8; 16];
    let n = name.len().min(15);
    buf[..n].copy_from_slice(&name.as_bytes()[..n]);
    // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes
    // from a valid pointer; `buf` is 16 bytes with a NUL at or before [15].
    unsafe {
        libc::prctl(libc::PR_SET_NAME, buf.as_ptr() as libc::c_ulong, 0, 0, 0);
    }
}

/// Locks all current and future pages of the process in memory.
pub fn lock_memory() -> io::Result<()> {
    // SAFETY: mlockall takes flags only.
    let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if r != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// The calling thread's affinity and scheduling, restored on drop (the
/// source settings apply to the caller of `Pipeline::run`).
pub struct SavedThreadState {
    cpus: Option<Vec<u32>>,
    scheduling: Option<(i32, i32)>,
}

impl SavedThreadState {
    pub fn capture() -> Self {
        Self {
            cpus: current_affinity().ok(),
            scheduling: current_scheduling().ok(),
        }
    }
}

impl Drop for SavedThreadState {
    fn drop(&mut self) {
        if let Some(c) = &self.cpus {
            if let Err(e) = set_current_affinity(c) {
                tracing::debug!("cannot restore the caller's CPU affinity: {e}");
            }
        }
        if let Some((policy, prio)) = self.scheduling {
            if let Err(e) = set_current_scheduling(policy, prio) {
                tracing::debug!("cannot restore the caller's scheduling: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_assigns_tracking_cpus_cyclically() {
        let t = ThreadsConfig {
            cpus_tracking: vec![0, 1],
            cpu_estimation: Some(1),
            rt_priority_tracking: 7,
            ..ThreadsConfig::default()
        };
        let p = ThreadPlan::from_config(&t);
        let tr = |k| p.settings(Role::Stage(Stage::Tracking(k)));
        assert_eq!(
            (tr(0).cpu, tr(1).cpu, tr(2).cpu),
            (Some(0), Some(1), Some(0))
        );
        assert_eq!(tr(2).rt_priority, 7);
        assert_eq!(p.settings(Role::Stage(Stage::Estimation)).cpu, Some(1));
        assert_eq!(
            p.settings(Role::Stage(Stage::Publish)),
            ThreadSettings::default()
        );
        assert_eq!(Role::Stage(Stage::Tracking(2)).name(), "tracking-2");
        // The defaults change nothing.
        let d = ThreadPlan::from_config(&ThreadsConfig::default());
        assert_eq!(d.settings(Role::Source), ThreadSettings::default());
    }

    #[test]
    fn pinning_is_applied_and_restored() {
        std::thread::spawn(|| {
            let before = current_affinity().unwrap();
            assert!(!before.is_empty());
            {
                let _saved = SavedThreadState::capture();
                let errs = apply_current(
                    "test",
                    ThreadSettings {
                        cpu: Some(before[0]),
                        rt_priority: 0,
                    },
                );
                assert!(errs.is_empty(), "{errs:?}");
                assert_eq!(current_affinity().unwrap(), [before[0]]);
            }
            assert_eq!(current_affinity().unwrap(), before);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn impossible_settings_are_errors_naming_the_thread() {
        std::thread::spawn(|| {
            // CPU 1023 exists on no machine this runs on: EINVAL, not a panic.
            let errs = apply_current(
                "tracking-1",
                ThreadSettings {
                    cpu: Some(MAX_CPU),
                    rt_priority: 0,
                },
            );
            assert_eq!(errs.len(), 1);
            let m = errs[0].to_string();
            assert!(m.contains("tracking-1") && m.contains("CPU 1023"), "{m}");
            assert!(set_current_fifo(100).is_err());
            assert!(set_current_affinity(&[MAX_CPU + 1]).is_err());
        })
        .join()
        .unwrap();
    }
}
