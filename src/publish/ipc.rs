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
//! - A crashed earlier run leaves its node's shared memory behind; at start
//!   every node iceoryx2 reports dead is cleaned
//!   ([`remove_stale_nodes`]) before the service is opened.
//! - `enable_safe_overflow` (the default, set explicitly): a subscriber that
//!   does not keep up loses its oldest samples, the publisher never blocks.
//!   Subscribers may come and go at any time; each new one receives the last
//!   `history` poses on connect.
//! - The node runs with iceoryx2's signal handling disabled, so SIGINT and
//!   SIGTERM belong to the application (flush and exit 0).
//!
//! The service uses the thread-safe IPC flavour (`ipc_threadsafe`), whose
//! ports may move to the pipeline's publishing thread; it shares the same
//! shared-memory layout as plain `ipc`, so subscribers of either flavour (and
//! the Python bindings) connect to it.

use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;

use super::rig_pose::RigPose;
use super::{IpcConfig, PublishError};
use crate::pipeline::{PoseEstimate, PoseSink, SinkError};

/// The iceoryx2 service flavour of the publisher (ports are `Send`).
pub type IpcService = ipc_threadsafe::Service;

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
                Err(e) => eprintln!("spherevo: iceoryx2: cannot clean a dead node: {e:?}"),
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| PublishError::Ipc(format!("listing iceoryx2 nodes: {e:?}")))?;
    Ok(cleaned)
}

/// Publishes every pose as one [`RigPose`] sample.
pub struct IpcSink {
    // Field order: the publisher must drop before the node that owns it.
    publisher: Publisher<IpcService, RigPose, ()>,
    _service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<IpcService, RigPose, ()>,
    _node: Node<IpcService>,
    service_name: String,
    published: u64,
    stale_nodes_cleaned: usize,
}

impl std::fmt::Debug for IpcSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcSink")
            .field("service", &self.service_name)
            .field("published", &self.published)
            .finish()
    }
}

impl IpcSink {
    /// Cleans stale nodes, then opens (or creates) the service and a
    /// publisher. Errors name the service.
    pub fn open(cfg: &IpcConfig) -> Result<Self, PublishError> {
        let ctx = |what: &str, e: &dyn std::fmt::Debug| {
            PublishError::Ipc(format!("service `{}`: {what}: {e:?}", cfg.service))
        };
        quiet_logs();
        let stale_nodes_cleaned = remove_stale_nodes()?;
        let node_name: NodeName = "spherevo".try_into().map_err(|e| ctx("node name", &e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<IpcService>()
            .map_err(|e| ctx("creating the node", &e))?;
        let name: ServiceName = cfg
            .service
            .as_str()
            .try_into()
            .map_err(|e| ctx("invalid service name", &e))?;
        let service = node
            .service_builder(&name)
            .publish_subscribe::<RigPose>()
            .enable_safe_overflow(true)
            .history_size(cfg.history)
            .subscriber_max_buffer_size(cfg.subscriber_buffer)
            .max_subscribers(cfg.max_subscribers)
            .max_publishers(cfg.max_publishers)
            .open_or_create()
            .map_err(|e| ctx("opening", &e))?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| ctx("creating the publisher", &e))?;
        Ok(Self {
            publisher,
            _service: service,
            _node: node,
            service_name: cfg.service.clone(),
            published: 0,
            stale_nodes_cleaned,
        })
    }

    /// Poses published so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    /// Dead nodes removed at start.
    pub fn stale_nodes_cleaned(&self) -> usize {
        self.stale_nodes_cleaned
    }

    /// Loans a sample, writes `pose` into it in place and sends it; returns
    /// the number of subscribers it reached.
    pub fn send(&mut self, pose: &PoseEstimate) -> Result<usize, PublishError> {
        let mut sample = self.publisher.loan_uninit().map_err(|e| {
            PublishError::Ipc(format!("service `{}`: loan: {e:?}", self.service_name))
        })?;
        let dst = sample.payload_mut().as_mut_ptr();
        // SAFETY: `dst` points to the loaned, properly aligned chunk of one
        // `RigPose`, exclusively ours until `send`. All-zero bytes are a valid
        // `RigPose` (integers and floats only, no padding), so after
        // `write_bytes` the reference is to an initialised value, which
        // `fill_from` then overwrites field by field in place.
        unsafe {
            dst.write_bytes(0, 1);
            (*dst).fill_from(pose);
        }
        // SAFETY: every byte of the payload was initialised just above.
        let sample = unsafe { sample.assume_init() };
        let reached = sample.send().map_err(|e| {
            PublishError::Ipc(format!("service `{}`: send: {e:?}", self.service_name))
        })?;
        self.published += 1;
        Ok(reached)
    }
}

impl PoseSink for IpcSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        self.send(pose)
            .map(|_| ())
            .map_err(|e| SinkError::Other(e.to_string()))
    }
}

/// A subscriber of the pose service (tests, the example, tools).
pub struct IpcSubscriber {
    subscriber: iceoryx2::port::subscriber::Subscriber<IpcService, RigPose, ()>,
    _service:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<IpcService, RigPose, ()>,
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
        let name: ServiceName = service
            .try_into()
            .map_err(|e| ctx("invalid service name", &e))?;
        let d = IpcConfig::default();
        let svc = node
            .service_builder(&name)
            .publish_subscribe::<RigPose>()
            .enable_safe_overflow(true)
            .history_size(d.history)
            .subscriber_max_buffer_size(d.subscriber_buffer.max(buffer))
            .max_subscribers(d.max_subscribers)
            .max_publishers(d.max_publishers)
            .open_or_create()
            .map_err(|e| ctx("opening", &e))?;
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
