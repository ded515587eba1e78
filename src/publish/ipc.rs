//! iceoryx2 publisher of [`RigPose`] on the publish-subscribe service
//! `spherevo/pose` (name configurable in `[publish.ipc]`).
//!
//! # Zero copy
//! Every pose is written straight into a loaned shared-memory sample:
//! `loan_uninit` -> zero the chunk and fill the fields in place ->
//! `assume_init` -> `send`. The payload never exists anywhere else, so a
//! subscriber reads the very bytes the publisher wrote. Nothing is allocated
//! per pose.
//!
//! # Robustness
//! The iceoryx2 publisher never makes the pose service fail: whatever the
//! other processes on the vehicle do, MAVLink and the other sinks go on.
//! - A crashed earlier run leaves its node's shared memory behind; at start
//!   (and before every reconnection attempt) every node iceoryx2 reports dead
//!   is cleaned ([`remove_stale_nodes`]) before the service is opened.
//! - **A service created by someone else with other settings.** iceoryx2
//!   treats the builder's history, buffer and port counts as minimum
//!   requirements when it opens an existing service, so a subscriber that
//!   came first with iceoryx2's defaults (`open_or_create()` with nothing
//!   set, as iceoryx2's own examples do: subscriber buffer 2) used to make the
//!   open fail with `DoesNotSupportRequestedMinBufferSize`. When the service
//!   exists with settings other than `[publish.ipc]`'s, it is opened with
//!   whatever it offers (only the payload type, `RigPose`, is required) and
//!   a warning names the settings taken (history, subscriber buffer, max
//!   subscribers and publishers, overflow). The publisher discards a sample
//!   for a full subscriber if the service has no safe overflow
//!   ([`BackpressureStrategy::DiscardData`]), so it never blocks either way.
//! - **A service that cannot be opened at all** (another payload type under
//!   the name, all publisher slots taken, shared memory unavailable): the
//!   sink is *degraded*, not an error. It logs why, drops poses, and retries
//!   every [`RETRY_INTERVAL`] from the publishing path (a clock check per
//!   pose while degraded, an open attempt when one is due; nothing
//!   allocated per pose) until it succeeds, then logs that it is publishing.
//!   [`IpcSink::status`] shares the state (`ok`, `degraded`, `off`) with the
//!   1 Hz health line (`ipc` field).
//! - **Send errors at runtime** (a subscriber killed mid-run, a corrupted
//!   connection): counted ([`IpcSink::send_errors`]) and logged (the first
//!   of each run of errors), never returned to the pipeline; iceoryx2 still
//!   delivers to the other subscribers. After [`RECONNECT_AFTER_ERRORS`]
//!   errors in a row the port is dropped and reopened as above.
//! - `enable_safe_overflow` (the default, set explicitly): a subscriber that
//!   does not keep up loses its oldest samples, the publisher never blocks.
//!   Subscribers may come and go at any time; each new one receives the last
//!   `history` poses on connect. A subscriber killed by SIGKILL leaves its
//!   port behind until its node is cleaned; the publisher goes on sending to
//!   the others.
//! - The node runs with iceoryx2's signal handling disabled, so SIGINT and
//!   SIGTERM belong to the application (flush and exit 0).
//!
//! The service uses the thread-safe IPC flavour (`ipc_threadsafe`), whose
//! ports may move to the pipeline's publishing thread; it shares the same
//! shared-memory layout as plain `ipc`, so subscribers of either flavour (and
//! the Python bindings) connect to it.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{LoanError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::rig_pose::RigPose;
use super::{IpcConfig, PublishError};
use crate::stream::{PoseEstimate, PoseSink, SinkError};

/// The iceoryx2 service flavour of the publisher (ports are `Send`).
pub type IpcService = ipc_threadsafe::Service;

/// Time between two attempts to open the service while degraded.
pub const RETRY_INTERVAL: Duration = Duration::from_secs(1);

/// Send errors in a row after which the port is dropped and reopened.
pub const RECONNECT_AFTER_ERRORS: u32 = 10;

/// iceoryx2 logs warnings (such as "no config file, defaults used") to
/// stderr; keep only errors unless `IOX2_LOG_LEVEL` says otherwise.
fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// Removes the resources of every node whose process died, returning how
/// many were cleaned. Failures are logged and skipped (another process may
/// be cleaning the same node).
pub fn remove_stale_nodes() -> Result<usize, PublishError> {
    let mut cleaned = 0usize;
    Node::<IpcService>::list(Config::global_config(), |state| {
        if let NodeState::<IpcService>::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                Err(e) => tracing::warn!("iceoryx2: cannot clean a dead node: {e:?}"),
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| PublishError::Ipc(format!("listing iceoryx2 nodes: {e:?}")))?;
    Ok(cleaned)
}

/// State of the iceoryx2 publisher, as the health line reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IpcState {
    /// No iceoryx2 publisher configured.
    #[default]
    Off,
    /// Publishing.
    Ok,
    /// Configured, but the service could not be opened (or the port was
    /// lost): poses are dropped and the sink retries.
    Degraded,
}

impl IpcState {
    /// `"off"`, `"ok"` or `"degraded"` (the health line's `ipc` field).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::Ok => "ok",
            Self::Degraded => "degraded",
        }
    }

    fn from_u8(v: u8) -> Self {
        match v {
            1 => Self::Ok,
            2 => Self::Degraded,
            _ => Self::Off,
        }
    }
}

/// The state of one [`IpcSink`], shared with whoever reports it (the
/// service's health line). Cloning shares the same state.
#[derive(Debug, Clone, Default)]
pub struct IpcStatus(Arc<AtomicU8>);

impl IpcStatus {
    /// A status that says `off` until a sink sets it.
    pub fn new() -> Self {
        Self::default()
    }

    pub fn state(&self) -> IpcState {
        IpcState::from_u8(self.0.load(Ordering::Relaxed))
    }

    fn set(&self, s: IpcState) {
        self.0.store(s as u8, Ordering::Relaxed);
    }
}

/// The settings of the service the publisher is connected to (its own,
/// or those of whoever created it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSettings {
    pub history: usize,
    pub subscriber_buffer: usize,
    pub max_subscribers: usize,
    pub max_publishers: usize,
    pub safe_overflow: bool,
}

impl ServiceSettings {
    fn of(svc: &PubSubFactory<IpcService, RigPose, ()>) -> Self {
        let c = svc.static_config();
        Self {
            history: c.history_size(),
            subscriber_buffer: c.subscriber_max_buffer_size(),
            max_subscribers: c.max_subscribers(),
            max_publishers: c.max_publishers(),
            safe_overflow: c.has_safe_overflow(),
        }
    }
}

/// Errors of an open that mean "the service exists, with other settings".
fn settings_mismatch(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenError as E;
    matches!(
        e,
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            E::DoesNotSupportRequestedMinBufferSize
                | E::DoesNotSupportRequestedMinHistorySize
                | E::DoesNotSupportRequestedMinSubscriberBorrowedSamples
                | E::DoesNotSupportRequestedAmountOfPublishers
                | E::DoesNotSupportRequestedAmountOfSubscribers
                | E::DoesNotSupportRequestedAmountOfNodes
                | E::IncompatibleOverflowBehavior
        )
    )
}

/// Opens `cfg.service` with `cfg`'s settings, creating it if it does not
/// exist; if it exists with other settings, opens it with whatever it
/// offers (payload type `RigPose` still required). Returns the port
/// factory and whether the settings are someone else's.
fn open_service(
    node: &Node<IpcService>,
    cfg: &IpcConfig,
) -> Result<(PubSubFactory<IpcService, RigPose, ()>, bool), PublishError> {
    let ctx = |what: &str, e: &dyn std::fmt::Debug| {
        PublishError::Ipc(format!("service `{}`: {what}: {e:?}", cfg.service))
    };
    let name: ServiceName = cfg
        .service
        .as_str()
        .try_into()
        .map_err(|e| ctx("invalid service name", &e))?;
    let strict = node
        .service_builder(&name)
        .publish_subscribe::<RigPose>()
        .enable_safe_overflow(true)
        .history_size(cfg.history)
        .subscriber_max_buffer_size(cfg.subscriber_buffer)
        .max_subscribers(cfg.max_subscribers)
        .max_publishers(cfg.max_publishers)
        .open_or_create();
    match strict {
        Ok(s) => Ok((s, false)),
        Err(e) if settings_mismatch(&e) => node
            .service_builder(&name)
            .publish_subscribe::<RigPose>()
            .open()
            .map(|s| (s, true))
            .map_err(|e2| ctx("opening with the existing settings", &e2)),
        Err(e) => Err(ctx("opening", &e)),
    }
}

/// A connected publisher and its service.
struct Port {
    // Field order: the publisher drops before its service.
    publisher: Publisher<IpcService, RigPose, ()>,
    _service: PubSubFactory<IpcService, RigPose, ()>,
}

/// Why one pose did not go out (no allocation: the errors are `Copy`).
#[derive(Debug, Clone, Copy)]
enum SendFailure {
    Degraded,
    Loan(LoanError),
    Send(SendError),
}

/// Publishes every pose as one [`RigPose`] sample; degraded (not failed)
/// while the service cannot be opened, see the module doc.
pub struct IpcSink {
    // Field order: the port must drop before the node that owns it.
    port: Option<Port>,
    node: Option<Node<IpcService>>,
    cfg: IpcConfig,
    status: IpcStatus,
    settings: Option<ServiceSettings>,
    next_attempt: Instant,
    attempts: u64,
    last_error: Option<String>,
    published: u64,
    dropped: u64,
    send_errors: u64,
    errors_in_a_row: u32,
    stale_nodes_cleaned: usize,
}

impl std::fmt::Debug for IpcSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcSink")
            .field("service", &self.cfg.service)
            .field("state", &self.status.state())
            .field("settings", &self.settings)
            .field("published", &self.published)
            .field("dropped", &self.dropped)
            .field("send_errors", &self.send_errors)
            .finish()
    }
}

impl IpcSink {
    /// Cleans stale nodes, then opens (or creates) the service and a
    /// publisher; an error (naming the service) if that fails now. The
    /// publisher path uses [`IpcSink::open_or_degraded`].
    pub fn open(cfg: &IpcConfig) -> Result<Self, PublishError> {
        let mut sink = Self::new(cfg);
        sink.connect()?;
        Ok(sink)
    }

    /// As [`IpcSink::open`], but a service that cannot be opened now gives
    /// a degraded sink (warning logged) that retries every
    /// [`RETRY_INTERVAL`] while publishing. Only an invalid service name is
    /// an error: retrying cannot fix it.
    pub fn open_or_degraded(cfg: &IpcConfig) -> Result<Self, PublishError> {
        ServiceName::new(&cfg.service).map_err(|e| {
            PublishError::Ipc(format!(
                "service `{}`: invalid service name: {e:?}",
                cfg.service
            ))
        })?;
        let mut sink = Self::new(cfg);
        if let Err(e) = sink.connect() {
            tracing::warn!(
                service = %cfg.service,
                retry_s = RETRY_INTERVAL.as_secs_f64(),
                "iceoryx2 publisher degraded (poses are not published on it, other sinks go on; \
                 retrying): {e}"
            );
            sink.last_error = Some(e.to_string());
        }
        Ok(sink)
    }

    fn new(cfg: &IpcConfig) -> Self {
        quiet_logs();
        let status = IpcStatus::new();
        status.set(IpcState::Degraded);
        Self {
            port: None,
            node: None,
            cfg: cfg.clone(),
            status,
            settings: None,
            next_attempt: Instant::now(),
            attempts: 0,
            last_error: None,
            published: 0,
            dropped: 0,
            send_errors: 0,
            errors_in_a_row: 0,
            stale_nodes_cleaned: 0,
        }
    }

    /// One attempt: clean dead nodes, create the node (once), open the
    /// service, create the publisher. Sets the state either way.
    fn connect(&mut self) -> Result<(), PublishError> {
        self.attempts += 1;
        self.next_attempt = Instant::now() + RETRY_INTERVAL;
        self.port = None;
        self.status.set(IpcState::Degraded);
        match remove_stale_nodes() {
            Ok(n) => self.stale_nodes_cleaned += n,
            Err(e) => tracing::warn!("{e}"),
        }
        let ctx = |what: &str, e: &dyn std::fmt::Debug| {
            PublishError::Ipc(format!("service `{}`: {what}: {e:?}", self.cfg.service))
        };
        let node = match self.node.take() {
            Some(n) => n,
            None => {
                let node_name: NodeName =
                    "spherevo".try_into().map_err(|e| ctx("node name", &e))?;
                NodeBuilder::new()
                    .name(&node_name)
                    .signal_handling_mode(SignalHandlingMode::Disabled)
                    .create::<IpcService>()
                    .map_err(|e| ctx("creating the node", &e))?
            }
        };
        let opened = open_service(&node, &self.cfg).and_then(|(service, foreign)| {
            let publisher = service
                .publisher_builder()
                .max_loaned_samples(2)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .map_err(|e| ctx("creating the publisher", &e))?;
            Ok((service, foreign, publisher))
        });
        self.node = Some(node);
        let (service, foreign, publisher) = opened?;
        let cfg = &self.cfg;
        let settings = ServiceSettings::of(&service);
        if foreign {
            tracing::warn!(
                service = %cfg.service,
                history = settings.history,
                subscriber_buffer = settings.subscriber_buffer,
                max_subscribers = settings.max_subscribers,
                max_publishers = settings.max_publishers,
                safe_overflow = settings.safe_overflow,
                "iceoryx2: the service exists with other settings than [publish.ipc] \
                 (history {}, subscriber_buffer {}, max_subscribers {}, max_publishers {}); \
                 opened with the existing ones: history {}, subscriber_buffer {}, \
                 max_subscribers {}, max_publishers {}, safe_overflow {}",
                cfg.history,
                cfg.subscriber_buffer,
                cfg.max_subscribers,
                cfg.max_publishers,
                settings.history,
                settings.subscriber_buffer,
                settings.max_subscribers,
                settings.max_publishers,
                settings.safe_overflow
            );
        }
        if self.attempts > 1 {
            tracing::info!(
                service = %cfg.service,
                attempts = self.attempts,
                dropped = self.dropped,
                "iceoryx2 publisher open again: publishing"
            );
        }
        self.port = Some(Port {
            publisher,
            _service: service,
        });
        self.settings = Some(settings);
        self.last_error = None;
        self.errors_in_a_row = 0;
        self.status.set(IpcState::Ok);
        Ok(())
    }

    /// While degraded, tries to open the service if an attempt is due.
    fn retry_if_due(&mut self) {
        if self.port.is_some() || Instant::now() < self.next_attempt {
            return;
        }
        if let Err(e) = self.connect() {
            // Log only a change of reason, not every second.
            let msg = e.to_string();
            if self.last_error.as_deref() != Some(msg.as_str()) {
                tracing::warn!(
                    service = %self.cfg.service,
                    attempts = self.attempts,
                    "iceoryx2 publisher still degraded: {msg}"
                );
                self.last_error = Some(msg);
            }
        }
    }

    /// The shared state (`ok` / `degraded`) for the health line.
    pub fn status(&self) -> IpcStatus {
        self.status.clone()
    }

    /// `ok` or `degraded` now.
    pub fn state(&self) -> IpcState {
        self.status.state()
    }

    /// The settings of the open service (`None` while degraded).
    pub fn settings(&self) -> Option<ServiceSettings> {
        self.port.as_ref().and(self.settings)
    }

    /// Poses published so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    /// Poses not published because the sink was degraded or a send failed.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Send errors so far (runtime errors of an open port).
    pub fn send_errors(&self) -> u64 {
        self.send_errors
    }

    /// Dead nodes removed so far (at start and before every retry).
    pub fn stale_nodes_cleaned(&self) -> usize {
        self.stale_nodes_cleaned
    }

    /// Writes `pose` into a loaned sample and sends it; the number of
    /// subscribers reached. No allocation.
    fn try_send(&mut self, pose: &PoseEstimate) -> Result<usize, SendFailure> {
        self.retry_if_due();
        let Some(port) = self.port.as_ref() else {
            self.dropped += 1;
            return Err(SendFailure::Degraded);
        };
        let result = match port.publisher.loan_uninit() {
            Ok(mut sample) => {
                let dst = sample.payload_mut().as_mut_ptr();
                // SAFETY: `dst` points to the loaned, properly aligned chunk
                // of one `RigPose`, exclusively ours until `send`. All-zero
                // bytes are a valid `RigPose` (integers and floats only, no
                // padding), so after `write_bytes` the reference is to an
                // initialised value, which `fill_from` then overwrites field
                // by field in place.
                unsafe {
                    dst.write_bytes(0, 1);
                    (*dst).fill_from(pose);
                }
                // SAFETY: every byte of the payload was initialised above.
                let sample = unsafe { sample.assume_init() };
                sample.send().map_err(SendFailure::Send)
            }
            Err(e) => Err(SendFailure::Loan(e)),
        };
        match result {
            Ok(reached) => {
                self.published += 1;
                self.errors_in_a_row = 0;
                Ok(reached)
            }
            Err(f) => {
                self.dropped += 1;
                self.send_errors += 1;
                self.errors_in_a_row += 1;
                if self.errors_in_a_row == 1 {
                    tracing::warn!(
                        service = %self.cfg.service,
                        send_errors = self.send_errors,
                        "iceoryx2 send failed ({f:?}); publishing goes on"
                    );
                }
                if self.errors_in_a_row >= RECONNECT_AFTER_ERRORS {
                    tracing::warn!(
                        service = %self.cfg.service,
                        errors_in_a_row = self.errors_in_a_row,
                        "iceoryx2 publisher degraded after repeated send errors; reopening"
                    );
                    self.port = None;
                    self.status.set(IpcState::Degraded);
                    self.next_attempt = Instant::now();
                    self.last_error = None;
                }
                Err(f)
            }
        }
    }

    /// Loans a sample, writes `pose` into it in place and sends it; returns
    /// the number of subscribers it reached. An error (naming the service)
    /// when degraded or when the send failed; [`PoseSink::publish`] never
    /// fails instead.
    pub fn send(&mut self, pose: &PoseEstimate) -> Result<usize, PublishError> {
        self.try_send(pose).map_err(|f| {
            PublishError::Ipc(match f {
                SendFailure::Degraded => format!(
                    "service `{}`: degraded: {}",
                    self.cfg.service,
                    self.last_error.as_deref().unwrap_or("not open")
                ),
                SendFailure::Loan(e) => format!("service `{}`: loan: {e:?}", self.cfg.service),
                SendFailure::Send(e) => format!("service `{}`: send: {e:?}", self.cfg.service),
            })
        })
    }
}

impl PoseSink for IpcSink {
    /// Never an error: a degraded sink or a failed send is counted and
    /// logged, and must not stop the other sinks (module doc).
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        let _ = self.try_send(pose);
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        if self.dropped > 0 || self.send_errors > 0 {
            tracing::warn!(
                service = %self.cfg.service,
                published = self.published,
                dropped = self.dropped,
                send_errors = self.send_errors,
                state = self.status.state().as_str(),
                "iceoryx2 publisher: not every pose was published"
            );
        }
        Ok(())
    }
}

/// A subscriber of the pose service (tests, the example, tools).
pub struct IpcSubscriber {
    subscriber: iceoryx2::port::subscriber::Subscriber<IpcService, RigPose, ()>,
    _service: PubSubFactory<IpcService, RigPose, ()>,
    node: Node<IpcService>,
}

impl IpcSubscriber {
    /// Opens `service` (or creates it with the `[publish.ipc]` defaults, so
    /// a publisher started later can open it) and subscribes with a buffer
    /// of `buffer` samples (at most the service's).
    pub fn open(service: &str, buffer: usize) -> Result<Self, PublishError> {
        let ctx = |what: &str, e: &dyn std::fmt::Debug| {
            PublishError::Ipc(format!("service `{service}`: {what}: {e:?}"))
        };
        quiet_logs();
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<IpcService>()
            .map_err(|e| ctx("creating the node", &e))?;
        let cfg = IpcConfig {
            service: service.to_string(),
            subscriber_buffer: IpcConfig::default().subscriber_buffer.max(buffer),
            ..IpcConfig::default()
        };
        // As the publisher: a service someone else made is taken as it is.
        let (svc, _) = open_service(&node, &cfg)?;
        // A subscriber may not ask for more than the service was made with.
        let buffer = buffer.clamp(1, svc.static_config().subscriber_max_buffer_size().max(1));
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| ctx("creating the subscriber", &e))?;
        Ok(Self {
            subscriber,
            _service: svc,
            node,
        })
    }

    /// The next received pose, if any (non-blocking).
    pub fn try_receive(&self) -> Result<Option<RigPose>, PublishError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample)),
            Ok(None) => Ok(None),
            Err(e) => Err(PublishError::Ipc(format!("receive: {e:?}"))),
        }
    }

    /// Waits up to `timeout` for the next pose, polling every millisecond.
    pub fn receive_timeout(&self, timeout: Duration) -> Result<Option<RigPose>, PublishError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(p) = self.try_receive()? {
                return Ok(Some(p));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            if self.node.wait(Duration::from_millis(1)).is_err() {
                return Ok(None);
            }
        }
    }
}
