//! The MAVLink transport: a serial port (serialport) or a UDP socket, owned
//! by one link thread, fed through a bounded queue.
//!
//! # URLs (as the `mavlink` crate spells them)
//! `serial:/dev/ttyS1:921600`, `serial:/dev/ttyS1` (921600 baud: at 57600 a
//! TIMESYNC round trip exceeds PX4's 10 ms limit), `udpout:HOST:PORT`
//! (send to the autopilot or a GCS), `udpin:ADDR:PORT` (bind, answer whoever
//! sent the last datagram).
//!
//! # Never blocking the pipeline
//! [`Link::send`] serialises a message into a fixed-size [`Frame`] (no
//! allocation) and pushes it into a bounded queue; when the queue is full the
//! oldest frame is dropped and counted (`dropped_queue_full`). The link
//! thread writes frames to the port and polls it for incoming bytes between
//! frames (at least every millisecond), so one thread owns the port and its
//! reopening.
//!
//! # A port that vanishes
//! A serial write or read error other than a timeout closes the port; the
//! link thread reopens it by name with exponential backoff
//! (`reconnect_min_s` doubling up to `reconnect_max_s`). Frames arriving
//! while it is closed are dropped and counted (`dropped_link_down`): stale
//! poses are worse than none. A missing device at start is an error naming
//! the device ([`Link::open`]); later it is only a reconnect.
//!
//! # Incoming bytes
//! [`Framer`] finds MAVLink 1 (0xFE) and 2 (0xFD) frames in the byte
//! stream, checks length and CRC (with the message's CRC_EXTRA), and hands
//! valid messages to the handler (TIMESYNC). Bytes outside any valid frame
//! are skipped and counted (`rx_garbage_bytes`), failed checksums too
//! (`rx_crc_errors`). Signed frames are accepted unverified (we do not sign).

use std::io::{self, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use mavlink::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};
use serde::Serialize;

use super::PublishError;

/// Default serial rate (baud).
pub const DEFAULT_BAUD: u32 = 921_600;

/// Largest MAVLink frame (v2, signed).
pub const MAX_FRAME: usize = 280;

/// A parsed MAVLink URL.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    Serial { device: String, baud: u32 },
    UdpOut { address: String },
    UdpIn { address: String },
}

impl LinkUrl {
    pub fn parse(url: &str) -> Result<Self, PublishError> {
        let bad = |m: &str| PublishError::Url {
            url: url.to_string(),
            message: m.to_string(),
        };
        let (scheme, rest) = url.split_once(':').ok_or_else(|| {
            bad("expected serial:DEVICE[:BAUD], udpout:HOST:PORT or udpin:ADDR:PORT")
        })?;
        match scheme {
            "serial" => {
                if rest.is_empty() {
                    return Err(bad("expected a device after `serial:`"));
                }
                let (device, baud) = match rest.rsplit_once(':') {
                    Some((d, b)) if !b.is_empty() && b.bytes().all(|c| c.is_ascii_digit()) => {
                        let baud: u32 = b.parse().map_err(|_| bad("baud rate out of range"))?;
                        if baud == 0 {
                            return Err(bad("expected a positive baud rate"));
                        }
                        (d.to_string(), baud)
                    }
                    _ => (rest.to_string(), DEFAULT_BAUD),
                };
                Ok(Self::Serial { device, baud })
            }
            "udpout" | "udpin" => {
                let (host, port) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| bad("expected HOST:PORT"))?;
                if host.is_empty() || port.parse::<u16>().is_err() {
                    return Err(bad("expected HOST:PORT with a port in 0..=65535"));
                }
                let address = rest.to_string();
                Ok(if scheme == "udpout" {
                    Self::UdpOut { address }
                } else {
                    Self::UdpIn { address }
                })
            }
            _ => Err(bad(
                "unsupported scheme: expected serial:, udpout: or udpin:",
            )),
        }
    }
}

/// One serialised MAVLink frame (fixed size: queued without allocation).
#[derive(Clone, Copy)]
pub struct Frame {
    len: u16,
    bytes: [u8; MAX_FRAME],
}

impl Frame {
    /// Serialises `msg` as MAVLink 2 with `header`.
    pub fn encode(header: MavHeader, msg: &MavMessage) -> Result<Self, PublishError> {
        let mut f = Frame {
            len: 0,
            bytes: [0; MAX_FRAME],
        };
        let mut w: &mut [u8] = &mut f.bytes;
        let n =
            mavlink::write_versioned_msg(&mut w, MavlinkVersion::V2, header, msg).map_err(|e| {
                PublishError::Thread(format!("serialising {}: {e}", msg.message_name()))
            })?;
        f.len = n as u16;
        Ok(f)
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len as usize]
    }
}

/// Counters of a link (shared with the link thread).
#[derive(Debug, Default)]
pub struct LinkStats {
    pub sent_frames: AtomicU64,
    pub sent_bytes: AtomicU64,
    pub dropped_queue_full: AtomicU64,
    pub dropped_link_down: AtomicU64,
    pub write_errors: AtomicU64,
    pub disconnects: AtomicU64,
    pub reconnects: AtomicU64,
    pub rx_frames: AtomicU64,
    pub rx_garbage_bytes: AtomicU64,
    pub rx_crc_errors: AtomicU64,
    pub rx_unknown: AtomicU64,
    pub connected: AtomicBool,
}

/// A plain copy of [`LinkStats`] (for reports and JSON).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct LinkStatsSnapshot {
    pub sent_frames: u64,
    pub sent_bytes: u64,
    pub dropped_queue_full: u64,
    pub dropped_link_down: u64,
    pub write_errors: u64,
    pub disconnects: u64,
    pub reconnects: u64,
    pub rx_frames: u64,
    pub rx_garbage_bytes: u64,
    pub rx_crc_errors: u64,
    pub rx_unknown: u64,
    pub connected: bool,
}

impl LinkStats {
    pub fn snapshot(&self) -> LinkStatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStatsSnapshot {
            sent_frames: g(&self.sent_frames),
            sent_bytes: g(&self.sent_bytes),
            dropped_queue_full: g(&self.dropped_queue_full),
            dropped_link_down: g(&self.dropped_link_down),
            write_errors: g(&self.write_errors),
            disconnects: g(&self.disconnects),
            reconnects: g(&self.reconnects),
            rx_frames: g(&self.rx_frames),
            rx_garbage_bytes: g(&self.rx_garbage_bytes),
            rx_crc_errors: g(&self.rx_crc_errors),
            rx_unknown: g(&self.rx_unknown),
            connected: self.connected.load(Ordering::Relaxed),
        }
    }
}

fn bump(a: &AtomicU64, n: u64) {
    a.fetch_add(n, Ordering::Relaxed);
}

/// Finds MAVLink frames in a byte stream (module doc).
pub struct Framer {
    buf: [u8; 2 * MAX_FRAME],
    len: usize,
}

impl Default for Framer {
    fn default() -> Self {
        Self {
            buf: [0; 2 * MAX_FRAME],
            len: 0,
        }
    }
}

impl Framer {
    /// Appends `data` and hands every complete valid message to `on_msg`.
    pub fn push(
        &mut self,
        mut data: &[u8],
        stats: &LinkStats,
        on_msg: &mut dyn FnMut(MavHeader, MavMessage),
    ) {
        while !data.is_empty() {
            let room = self.buf.len() - self.len;
            let n = room.min(data.len());
            self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
            self.len += n;
            data = &data[n..];
            self.parse(stats, on_msg);
            if self.len == self.buf.len() {
                // Cannot happen after parse (a frame fits in half the buffer),
                // but never loop forever on it.
                bump(&stats.rx_garbage_bytes, 1);
                self.consume(1);
            }
        }
    }

    fn consume(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    fn parse(&mut self, stats: &LinkStats, on_msg: &mut dyn FnMut(MavHeader, MavMessage)) {
        loop {
            let start = self.buf[..self.len]
                .iter()
                .position(|&b| b == mavlink::MAV_STX_V2 || b == mavlink::MAV_STX);
            match start {
                None => {
                    bump(&stats.rx_garbage_bytes, self.len as u64);
                    self.len = 0;
                    return;
                }
                Some(0) => {}
                Some(i) => {
                    bump(&stats.rx_garbage_bytes, i as u64);
                    self.consume(i);
                }
            }
            let b = &self.buf[..self.len];
            let v2 = b[0] == mavlink::MAV_STX_V2;
            let header_len = if v2 { 10 } else { 6 };
            if b.len() < header_len {
                return;
            }
            let payload_len = b[1] as usize;
            let signed = v2 && b[2] & 0x01 != 0;
            if v2 && b[2] & !0x01 != 0 {
                // Unknown incompatibility flags: not a frame we can read.
                bump(&stats.rx_garbage_bytes, 1);
                self.consume(1);
                continue;
            }
            let total = header_len + payload_len + 2 + if signed { 13 } else { 0 };
            if b.len() < total {
                return;
            }
            let (seq, sys, comp, msgid) = if v2 {
                (
                    b[4],
                    b[5],
                    b[6],
                    u32::from(b[7]) | u32::from(b[8]) << 8 | u32::from(b[9]) << 16,
                )
            } else {
                (b[2], b[3], b[4], u32::from(b[5]))
            };
            let crc_at = header_len + payload_len;
            let crc = u16::from_le_bytes([b[crc_at], b[crc_at + 1]]);
            let extra = MavMessage::extra_crc(msgid);
            if mavlink::calculate_crc(&b[1..crc_at], extra) != crc {
                bump(&stats.rx_crc_errors, 1);
                bump(&stats.rx_garbage_bytes, 1);
                self.consume(1);
                continue;
            }
            let version = if v2 {
                MavlinkVersion::V2
            } else {
                MavlinkVersion::V1
            };
            match MavMessage::parse(version, msgid, &b[header_len..crc_at]) {
                Ok(msg) => {
                    bump(&stats.rx_frames, 1);
                    on_msg(
                        MavHeader {
                            system_id: sys,
                            component_id: comp,
                            sequence: seq,
                        },
                        msg,
                    );
                }
                Err(_) => bump(&stats.rx_unknown, 1),
            }
            self.consume(total);
        }
    }
}

/// What the link thread does with a received message: optionally answer.
pub type Handler = Box<dyn FnMut(&MavHeader, &MavMessage) -> Option<MavMessage> + Send>;

/// Messages a [`LinkClient`] sends from the link thread in one call (at
/// most [`Outbox::CAPACITY`]; beyond it they are dropped and counted).
pub struct Outbox {
    msgs: [Option<MavMessage>; Outbox::CAPACITY],
    len: usize,
    overflow: u64,
}

impl Default for Outbox {
    fn default() -> Self {
        Self {
            msgs: [const { None }; Outbox::CAPACITY],
            len: 0,
            overflow: 0,
        }
    }
}

impl Outbox {
    pub const CAPACITY: usize = 4;

    /// Queues `msg` for the port (false, counted, when full).
    pub fn push(&mut self, msg: MavMessage) -> bool {
        if self.len == Self::CAPACITY {
            self.overflow += 1;
            return false;
        }
        self.msgs[self.len] = Some(msg);
        self.len += 1;
        true
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Takes the queued messages out, oldest first.
    pub fn drain(&mut self) -> impl Iterator<Item = MavMessage> + '_ {
        let n = std::mem::take(&mut self.len);
        self.msgs[..n].iter_mut().filter_map(Option::take)
    }
}

/// What runs on the link thread: every received message, and a periodic
/// tick (at least every few milliseconds) to send requests of its own.
pub trait LinkClient: Send {
    fn on_message(&mut self, header: &MavHeader, msg: &MavMessage, out: &mut Outbox);
    fn tick(&mut self, _now: Instant, _out: &mut Outbox) {}
}

impl LinkClient for Handler {
    fn on_message(&mut self, header: &MavHeader, msg: &MavMessage, out: &mut Outbox) {
        if let Some(r) = self(header, msg) {
            out.push(r);
        }
    }
}

/// Settings of a link.
#[derive(Debug, Clone, Copy)]
pub struct LinkOptions {
    pub system_id: u8,
    pub component_id: u8,
    pub queue: usize,
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 197,
            queue: 64,
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(2),
        }
    }
}

/// An open port.
enum Port {
    Serial(Box<dyn serialport::SerialPort>),
    Udp {
        sock: UdpSocket,
        /// Where frames go: fixed for `udpout`, the last sender for `udpin`.
        peer: Option<SocketAddr>,
        learn_peer: bool,
    },
}

/// Whether an I/O error means the port is gone (reopen) or is transient.
fn is_fatal(e: &io::Error) -> bool {
    !matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

impl Port {
    fn open(url: &LinkUrl) -> Result<Self, PublishError> {
        match url {
            LinkUrl::Serial { device, baud } => {
                if !std::path::Path::new(device).exists() {
                    return Err(PublishError::Serial {
                        device: device.clone(),
                        message: "no such device".into(),
                    });
                }
                let port = serialport::new(device, *baud)
                    .timeout(Duration::from_millis(10))
                    .flow_control(serialport::FlowControl::None)
                    .open()
                    .map_err(|e| PublishError::Serial {
                        device: device.clone(),
                        message: e.to_string(),
                    })?;
                Ok(Port::Serial(port))
            }
            LinkUrl::UdpOut { address } | LinkUrl::UdpIn { address } => {
                let udp_err = |m: String| PublishError::Udp {
                    address: address.clone(),
                    message: m,
                };
                let addr = address
                    .to_socket_addrs()
                    .map_err(|e| udp_err(format!("cannot resolve: {e}")))?
                    .next()
                    .ok_or_else(|| udp_err("resolves to no address".into()))?;
                let out = matches!(url, LinkUrl::UdpOut { .. });
                let bind: SocketAddr = if out {
                    if addr.is_ipv4() {
                        SocketAddr::from(([0, 0, 0, 0], 0))
                    } else {
                        SocketAddr::from(([0u16; 8], 0))
                    }
                } else {
                    addr
                };
                let sock =
                    UdpSocket::bind(bind).map_err(|e| udp_err(format!("cannot bind: {e}")))?;
                sock.set_nonblocking(true)
                    .map_err(|e| udp_err(format!("cannot set non-blocking: {e}")))?;
                Ok(Port::Udp {
                    sock,
                    peer: out.then_some(addr),
                    learn_peer: !out,
                })
            }
        }
    }

    /// Writes one frame. `Ok(false)`: nobody to send to yet (udpin).
    fn write_frame(&mut self, bytes: &[u8]) -> io::Result<bool> {
        match self {
            Port::Serial(p) => {
                p.write_all(bytes)?;
                Ok(true)
            }
            Port::Udp { sock, peer, .. } => match peer {
                Some(a) => sock.send_to(bytes, *a).map(|_| true),
                None => Ok(false),
            },
        }
    }

    /// Reads what is available without blocking (0 = nothing).
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Port::Serial(p) => {
                let avail = p.bytes_to_read().map_err(io::Error::from)? as usize;
                if avail == 0 {
                    return Ok(0);
                }
                let n = avail.min(buf.len());
                p.read(&mut buf[..n])
            }
            Port::Udp {
                sock,
                peer,
                learn_peer,
            } => match sock.recv_from(buf) {
                Ok((n, from)) => {
                    if *learn_peer {
                        *peer = Some(from);
                    }
                    Ok(n)
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(0),
                // An ICMP "port unreachable" from an earlier send: not fatal.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(0),
                Err(e) => Err(e),
            },
        }
    }

    fn is_serial(&self) -> bool {
        matches!(self, Port::Serial(_))
    }
}

/// Shared between [`Link`] and its thread: header state for serialising.
struct Encoder {
    system_id: u8,
    component_id: u8,
    sequence: AtomicU8,
}

impl Encoder {
    fn encode(&self, msg: &MavMessage) -> Result<Frame, PublishError> {
        let header = MavHeader {
            system_id: self.system_id,
            component_id: self.component_id,
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
        };
        Frame::encode(header, msg)
    }
}

/// A running link: queue in, link thread out.
pub struct Link {
    url: LinkUrl,
    tx: Option<Sender<Frame>>,
    /// Receiver clone, used to drop the oldest frame when full.
    rx: Receiver<Frame>,
    stats: Arc<LinkStats>,
    encoder: Arc<Encoder>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("url", &self.url)
            .field("stats", &self.stats.snapshot())
            .finish()
    }
}

impl Link {
    /// Opens the port (a missing serial device or an unbindable address is
    /// an error naming it) and starts the link thread.
    pub fn open(url: &LinkUrl, opts: LinkOptions, handler: Handler) -> Result<Self, PublishError> {
        Self::open_client(url, opts, Box::new(handler))
    }

    /// [`open`](Self::open) with a [`LinkClient`] (messages and ticks).
    pub fn open_client(
        url: &LinkUrl,
        opts: LinkOptions,
        client: Box<dyn LinkClient>,
    ) -> Result<Self, PublishError> {
        let port = Port::open(url)?;
        let (tx, rx) = bounded::<Frame>(opts.queue.max(1));
        let stats = Arc::new(LinkStats::default());
        stats.connected.store(true, Ordering::Relaxed);
        let encoder = Arc::new(Encoder {
            system_id: opts.system_id,
            component_id: opts.component_id,
            sequence: AtomicU8::new(0),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let worker = LinkThread {
            url: url.clone(),
            port: Some(port),
            rx: rx.clone(),
            stats: stats.clone(),
            encoder: encoder.clone(),
            stop: stop.clone(),
            client,
            outbox: Outbox::default(),
            opts,
            backoff: opts.reconnect_min,
            next_attempt: Instant::now(),
        };
        let thread = std::thread::Builder::new()
            .name("mavlink-link".into())
            .spawn(move || worker.run())
            .map_err(|e| PublishError::Thread(format!("cannot start: {e}")))?;
        Ok(Self {
            url: url.clone(),
            tx: Some(tx),
            rx,
            stats,
            encoder,
            stop,
            thread: Some(thread),
        })
    }

    pub fn url(&self) -> &LinkUrl {
        &self.url
    }

    pub fn stats(&self) -> LinkStatsSnapshot {
        self.stats.snapshot()
    }

    /// Queues `msg`; never blocks. A full queue drops its oldest frame.
    pub fn send(&self, msg: &MavMessage) -> Result<(), PublishError> {
        let frame = self.encoder.encode(msg)?;
        let Some(tx) = &self.tx else {
            return Err(PublishError::Thread("link closed".into()));
        };
        let mut frame = frame;
        loop {
            match tx.try_send(frame) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Full(f)) => {
                    if self.rx.try_recv().is_ok() {
                        bump(&self.stats.dropped_queue_full, 1);
                    }
                    frame = f;
                }
                Err(TrySendError::Disconnected(_)) => {
                    return Err(PublishError::Thread("the link thread stopped".into()))
                }
            }
        }
    }

    /// Waits up to `timeout` for the queue to drain.
    pub fn flush(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while !self.rx.is_empty() {
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        true
    }

    /// Flushes (bounded by 500 ms), stops and joins the link thread.
    pub fn close(&mut self) {
        if self.thread.is_none() {
            return;
        }
        self.flush(Duration::from_millis(500));
        self.stop.store(true, Ordering::Relaxed);
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.close();
    }
}

struct LinkThread {
    url: LinkUrl,
    port: Option<Port>,
    rx: Receiver<Frame>,
    stats: Arc<LinkStats>,
    encoder: Arc<Encoder>,
    stop: Arc<AtomicBool>,
    client: Box<dyn LinkClient>,
    outbox: Outbox,
    opts: LinkOptions,
    backoff: Duration,
    next_attempt: Instant,
}

impl LinkThread {
    fn run(mut self) {
        let mut framer = Framer::default();
        let mut rbuf = [0u8; 1024];
        loop {
            if self.stop.load(Ordering::Relaxed) && self.rx.is_empty() {
                break;
            }
            if self.port.is_none() && Instant::now() >= self.next_attempt {
                self.reopen();
            }
            let wait = if self.port.is_some() {
                Duration::from_millis(1)
            } else {
                Duration::from_millis(5)
            };
            match self.rx.recv_timeout(wait) {
                Ok(frame) => {
                    self.write(&frame);
                    // Drain whatever else is queued before polling reads.
                    while let Ok(f) = self.rx.try_recv() {
                        self.write(&f);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    if self.rx.is_empty() {
                        break;
                    }
                }
            }
            self.poll_reads(&mut framer, &mut rbuf);
            self.client.tick(Instant::now(), &mut self.outbox);
            self.send_outbox();
        }
        if let Some(Port::Serial(p)) = self.port.as_mut() {
            let _ = p.flush();
        }
    }

    fn reopen(&mut self) {
        match Port::open(&self.url) {
            Ok(p) => {
                self.port = Some(p);
                self.backoff = self.opts.reconnect_min;
                bump(&self.stats.reconnects, 1);
                self.stats.connected.store(true, Ordering::Relaxed);
            }
            Err(_) => {
                self.next_attempt = Instant::now() + self.backoff;
                self.backoff = (self.backoff * 2).min(self.opts.reconnect_max);
            }
        }
    }

    fn lose_port(&mut self) {
        self.port = None;
        self.stats.connected.store(false, Ordering::Relaxed);
        bump(&self.stats.disconnects, 1);
        self.backoff = self.opts.reconnect_min;
        self.next_attempt = Instant::now() + self.backoff;
    }

    fn write(&mut self, frame: &Frame) {
        let Some(port) = self.port.as_mut() else {
            bump(&self.stats.dropped_link_down, 1);
            return;
        };
        match port.write_frame(frame.as_bytes()) {
            Ok(true) => {
                bump(&self.stats.sent_frames, 1);
                bump(&self.stats.sent_bytes, frame.len as u64);
            }
            Ok(false) => bump(&self.stats.dropped_link_down, 1),
            Err(e) => {
                bump(&self.stats.write_errors, 1);
                if port.is_serial() && is_fatal(&e) {
                    self.lose_port();
                }
            }
        }
    }

    fn poll_reads(&mut self, framer: &mut Framer, rbuf: &mut [u8]) {
        // A bounded number of reads per turn keeps writes timely.
        for _ in 0..8 {
            let Some(port) = self.port.as_mut() else {
                return;
            };
            let n = match port.read_some(rbuf) {
                Ok(0) => return,
                Ok(n) => n,
                Err(e) => {
                    if port.is_serial() && is_fatal(&e) {
                        self.lose_port();
                    }
                    return;
                }
            };
            let client = &mut self.client;
            let outbox = &mut self.outbox;
            framer.push(&rbuf[..n], &self.stats, &mut |h, m| {
                client.on_message(&h, &m, outbox);
            });
            self.send_outbox();
        }
    }

    fn send_outbox(&mut self) {
        if self.outbox.is_empty() {
            return;
        }
        let mut frames = [None; Outbox::CAPACITY];
        for (slot, m) in frames.iter_mut().zip(self.outbox.drain()) {
            *slot = self.encoder.encode(&m).ok();
        }
        for f in frames.iter().flatten() {
            self.write(f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::ardupilotmega::TIMESYNC_DATA;

    #[test]
    fn urls_parse() {
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyS1:57600").unwrap(),
            LinkUrl::Serial {
                device: "/dev/ttyS1".into(),
                baud: 57600
            }
        );
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyS1").unwrap(),
            LinkUrl::Serial {
                device: "/dev/ttyS1".into(),
                baud: DEFAULT_BAUD
            }
        );
        assert_eq!(
            LinkUrl::parse("udpout:127.0.0.1:14550").unwrap(),
            LinkUrl::UdpOut {
                address: "127.0.0.1:14550".into()
            }
        );
        for bad in [
            "tcp:1.2.3.4:5",
            "udpout:localhost",
            "serial:",
            "nothing",
            "udpin::x",
        ] {
            let e = LinkUrl::parse(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    fn timesync_frame(seq: u8) -> Frame {
        let msg = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 1234 + i64::from(seq),
            ..Default::default()
        });
        Frame::encode(
            MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: seq,
            },
            &msg,
        )
        .unwrap()
    }

    #[test]
    fn framer_skips_and_counts_garbage() {
        let stats = LinkStats::default();
        let mut framer = Framer::default();
        let mut got = Vec::new();
        let mut stream = vec![0x00, 0x11, 0xFD, 0x05, 0x22]; // 5 bytes of junk, one fake STX
        stream.extend_from_slice(timesync_frame(1).as_bytes());
        stream.extend_from_slice(&[0xAA; 7]);
        stream.extend_from_slice(timesync_frame(2).as_bytes());
        // Feed in awkward pieces.
        for chunk in stream.chunks(3) {
            framer.push(chunk, &stats, &mut |h, m| got.push((h.sequence, m)));
        }
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, 1);
        assert_eq!(got[1].0, 2);
        let s = stats.snapshot();
        assert_eq!(s.rx_frames, 2);
        assert_eq!(s.rx_garbage_bytes, 12, "{s:?}");
    }

    #[test]
    fn framer_rejects_corrupt_crc() {
        let stats = LinkStats::default();
        let mut framer = Framer::default();
        let mut bytes = timesync_frame(3).as_bytes().to_vec();
        let last = bytes.len() - 3;
        bytes[last] ^= 0x40; // payload bit flip
        bytes.extend_from_slice(timesync_frame(4).as_bytes());
        let mut got = Vec::new();
        framer.push(&bytes, &stats, &mut |h, _| got.push(h.sequence));
        assert_eq!(got, vec![4]);
        assert!(stats.snapshot().rx_crc_errors >= 1);
    }
}
