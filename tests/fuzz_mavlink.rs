//! Mutation fuzzing of the MAVLink input path: the [`Framer`] that finds frames in the bytes
//! an autopilot (or anything on the wire) sends, and the link thread that runs it on a real
//! UDP socket.
//!
//! # Approach, and why
//! As for the bag and the configuration: a coverage-guided fuzzer needs nightly and open-ended
//! time, CI has stable Rust and a budget, so this is a seeded, bounded `proptest` run. Each
//! case builds a stream of valid MAVLink 2 and MAVLink 1 frames (TIMESYNC, HEARTBEAT,
//! ATTITUDE, and the autopilot IMU's HIGHRES_IMU, SCALED_IMU, RAW_IMU, ATTITUDE_QUATERNION,
//! with realistic fields), interleaves random garbage (which contains fake start
//! bytes 0xFD/0xFE about one byte in 128), mutates some frames (bit flips, truncation), and
//! feeds it in random chunk sizes, as a serial port delivers it. Properties:
//! - no panic, no hang (the framer's buffer is a fixed array: its memory cannot grow);
//! - every intact frame is delivered, in order, with its header (a fake start byte may hold
//!   a real frame back while it waits for bytes, never lose it);
//! - a mutated frame is never delivered as something else (CRC with CRC_EXTRA);
//! - the counters add up: garbage bytes are counted.
//!
//! The IMU receiver gets the delivered frames, and a second property feeds it IMU messages
//! with arbitrary bit patterns (NaN, infinities, huge values, any timestamps): no panic, and
//! every sample it queues is finite, within range and later than the one before.
//!
//! Cases run in CI: 1000 framer cases, 300 IMU-value cases, and one 3000-datagram run
//! (2000 datagrams/s) through a live `udpin` link.
//! `PROPTEST_CASES` overrides the framer count.

use std::cell::Cell;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::ardupilotmega::{
    HighresImuUpdatedFlags, MavAutopilot, MavMessage, MavModeFlag, MavState, MavType,
    ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, HEARTBEAT_DATA, HIGHRES_IMU_DATA, RAW_IMU_DATA,
    SCALED_IMU_DATA, TIMESYNC_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, RngAlgorithm, TestRng, TestRunner};
use spherevo::publish::autopilot_rx::{AutopilotRx, MAX_ACCEL_M_S2, MAX_GYRO_RAD_S};
use spherevo::publish::link::{Framer, LinkClient, LinkOptions, Outbox};
use spherevo::publish::AutopilotImuConfig;
use spherevo::publish::{Link, LinkStats, LinkUrl};

fn message(kind: u8, k: u32) -> MavMessage {
    match kind % 7 {
        0 => MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 1_000_000 + i64::from(k),
            ..Default::default()
        }),
        1 => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: k,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
        3 => MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            time_usec: 1_000 * u64::from(k),
            xacc: 0.1,
            yacc: -0.2,
            zacc: -9.8,
            xgyro: 0.01 * k as f32,
            ygyro: 0.5,
            zgyro: -1.0,
            fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x3F),
            ..Default::default()
        }),
        4 => MavMessage::SCALED_IMU(SCALED_IMU_DATA {
            time_boot_ms: k,
            xacc: 12,
            zacc: -1001,
            xgyro: k as i16,
            ..Default::default()
        }),
        5 => MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: 500 * u64::from(k),
            zacc: -998,
            zgyro: 300,
            ..Default::default()
        }),
        6 => MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: k,
            q1: 1.0,
            q4: 0.01 * k as f32,
            yawspeed: 0.2,
            ..Default::default()
        }),
        _ => MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: k,
            roll: 0.01 * k as f32,
            pitch: -0.02,
            yaw: 1.5,
            rollspeed: 0.1,
            pitchspeed: 0.0,
            yawspeed: -0.3,
        }),
    }
}

fn encode(version: MavlinkVersion, seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::with_capacity(280);
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    };
    mavlink::write_versioned_msg(&mut out, version, header, msg).unwrap();
    out
}

#[derive(Debug, Clone)]
struct Piece {
    garbage: Vec<u8>,
    v1: bool,
    kind: u8,
    /// `None`: intact; `Some((at, bit))`: one bit flipped; a bit past the frame truncates it.
    damage: Option<(usize, u8)>,
}

fn piece() -> impl Strategy<Value = Piece> {
    (
        prop::collection::vec(any::<u8>(), 0..120),
        any::<bool>(),
        any::<u8>(),
        prop::option::weighted(0.25, (0usize..300, 0u8..9)),
    )
        .prop_map(|(garbage, v1, kind, damage)| Piece {
            garbage,
            v1,
            kind,
            damage,
        })
}

fn seeded(cases: u32, seed: u8) -> TestRunner {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(cases);
    TestRunner::new_with_rng(
        PtConfig {
            cases,
            failure_persistence: None,
            ..PtConfig::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

#[test]
fn framer_recovers_every_intact_frame_from_garbage_and_damage() {
    let mut runner = seeded(1000, 21);
    let delivered_total = Cell::new(0u64);
    let damaged_total = Cell::new(0u64);
    runner
        .run(
            &(
                prop::collection::vec(piece(), 1..30),
                prop::collection::vec(1usize..64, 1..8),
            ),
            |(pieces, chunk_sizes)| {
                let mut stream = Vec::new();
                // (sequence, frame bytes) of the intact frames, in order.
                let mut intact: Vec<(u8, MavMessage)> = Vec::new();
                for (k, p) in pieces.iter().enumerate() {
                    stream.extend_from_slice(&p.garbage);
                    let seq = k as u8;
                    let msg = message(p.kind, k as u32);
                    let version = if p.v1 {
                        MavlinkVersion::V1
                    } else {
                        MavlinkVersion::V2
                    };
                    let mut bytes = encode(version, seq, &msg);
                    match p.damage {
                        None => intact.push((seq, msg)),
                        Some((at, 8)) => {
                            bytes.truncate(at % bytes.len());
                            damaged_total.set(damaged_total.get() + 1);
                        }
                        Some((at, bit)) => {
                            let i = 1 + at % (bytes.len() - 1);
                            bytes[i] ^= 1 << bit;
                            damaged_total.set(damaged_total.get() + 1);
                        }
                    }
                    stream.extend_from_slice(&bytes);
                }
                // The line goes quiet: zeros (no start byte) release anything held back.
                stream.extend_from_slice(&[0u8; 600]);

                let stats = LinkStats::default();
                let mut framer = Framer::default();
                let mut got: Vec<(u8, MavMessage)> = Vec::new();
                let (mut imu, _samples) = synced_imu();
                let mut out = Outbox::default();
                let mut rest: &[u8] = &stream;
                let mut c = 0;
                while !rest.is_empty() {
                    let n = chunk_sizes[c % chunk_sizes.len()].min(rest.len());
                    c += 1;
                    framer.push(&rest[..n], &stats, &mut |h, m| {
                        imu.on_message(&h, &m, &mut out);
                        got.push((h.sequence, m))
                    });
                    rest = &rest[n..];
                }
                // Intact frames arrive in order; a damaged frame is never delivered as
                // something else (a frame delivered is one of ours, with its own fields).
                let mut it = got.iter();
                for want in &intact {
                    let found = it.by_ref().find(|g| g.0 == want.0);
                    prop_assert!(found.is_some(), "intact frame {} lost", want.0);
                    prop_assert_eq!(&found.unwrap().1, &want.1);
                }
                for g in &got {
                    prop_assert_eq!(
                        &g.1,
                        &message(pieces[g.0 as usize].kind, u32::from(g.0)),
                        "frame {} delivered with other content",
                        g.0
                    );
                }
                let s = stats.snapshot();
                prop_assert_eq!(s.rx_frames, got.len() as u64);
                let garbage: usize = pieces.iter().map(|p| p.garbage.len()).sum();
                prop_assert!(s.rx_garbage_bytes >= garbage as u64 + 600);
                delivered_total.set(delivered_total.get() + got.len() as u64);
                Ok(())
            },
        )
        .unwrap();
    let (delivered_total, damaged_total) = (delivered_total.get(), damaged_total.get());
    assert!(delivered_total > 1000, "{delivered_total} frames delivered");
    assert!(damaged_total > 100, "{damaged_total} frames damaged");
}

/// The clock of the IMU tests (constant: round trips of zero length).
fn fixed_clock() -> u64 {
    5_000_000_000
}

/// An IMU receiver whose clock map is set (three TIMESYNC replies: the
/// autopilot's clock reads ours minus 4 s).
fn synced_imu() -> (AutopilotRx, spherevo::publish::ImuReceiver) {
    let (mut imu, rx) = AutopilotRx::new(&AutopilotImuConfig::default(), (1, 197), fixed_clock);
    let mut out = Outbox::default();
    let h = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    for _ in 0..3 {
        let ts1 = fixed_clock() as i64;
        let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: ts1 - 4_000_000_000,
            ts1,
            ..Default::default()
        });
        imu.on_message(&h, &reply, &mut out);
    }
    (imu, rx)
}

#[test]
fn imu_receiver_queues_only_finite_plausible_ordered_samples() {
    let mut runner = seeded(300, 33);
    let queued_total = Cell::new(0u64);
    let value = || prop_oneof![any::<u32>().prop_map(f32::from_bits), -40f32..40.0];
    runner
        .run(
            &prop::collection::vec(
                (
                    0u8..3,
                    any::<u64>(),
                    prop::array::uniform6(value()),
                    any::<u16>(),
                    prop::array::uniform6(any::<i16>()),
                ),
                1..60,
            ),
            |msgs| {
                let (mut imu, mut rx) = synced_imu();
                let mut out = Outbox::default();
                let h = MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: 0,
                };
                for (kind, t, v, flags, iv) in &msgs {
                    let m = match kind {
                        0 => MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                            time_usec: *t % 20_000_000_000,
                            xacc: v[0],
                            yacc: v[1],
                            zacc: v[2],
                            xgyro: v[3],
                            ygyro: v[4],
                            zgyro: v[5],
                            fields_updated: HighresImuUpdatedFlags::from_bits_retain(*flags),
                            ..Default::default()
                        }),
                        1 => MavMessage::SCALED_IMU(SCALED_IMU_DATA {
                            time_boot_ms: *t as u32,
                            xacc: iv[0],
                            yacc: iv[1],
                            zacc: iv[2],
                            xgyro: iv[3],
                            ygyro: iv[4],
                            zgyro: iv[5],
                            ..Default::default()
                        }),
                        _ => MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                            time_boot_ms: *t as u32,
                            q1: v[0],
                            q2: v[1],
                            q3: v[2],
                            q4: v[3],
                            rollspeed: v[4],
                            ..Default::default()
                        }),
                    };
                    imu.on_message(&h, &m, &mut out);
                }
                let mut samples = Vec::new();
                rx.fill(u64::MAX, &mut samples);
                for w in samples.windows(2) {
                    prop_assert!(w[1].timestamp_ns > w[0].timestamp_ns);
                }
                for s in &samples {
                    prop_assert!(s.is_finite());
                    prop_assert!(s.gyro_rad_s.norm() <= MAX_GYRO_RAD_S);
                    prop_assert!(s.accel_m_s2.norm() <= MAX_ACCEL_M_S2);
                }
                if let Some(a) = imu.status().attitude() {
                    prop_assert!(a.q_ned_body.coords.iter().all(|c| c.is_finite()));
                }
                queued_total.set(queued_total.get() + samples.len() as u64);
                Ok(())
            },
        )
        .unwrap();
    assert!(
        queued_total.get() > 100,
        "{} samples queued",
        queued_total.get()
    );
}

#[test]
fn live_udpin_link_survives_garbage_and_answers_every_valid_frame() {
    let url = LinkUrl::parse("udpin:127.0.0.1:0").unwrap();
    // Bind to a free port first, learn it, free it, and let the link bind it.
    let port = {
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        probe.local_addr().unwrap().port()
    };
    let url = match url {
        LinkUrl::UdpIn { .. } => LinkUrl::UdpIn {
            address: format!("127.0.0.1:{port}"),
        },
        other => other,
    };
    let heard = Arc::new(AtomicU64::new(0));
    let heard_in = heard.clone();
    let link = Link::open(
        &url,
        LinkOptions::default(),
        Box::new(move |_, msg| {
            heard_in.fetch_add(1, Ordering::Relaxed);
            // Answer every TIMESYNC request, as the service does.
            match msg {
                MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                    Some(MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: 1,
                        ts1: t.ts1,
                        ..Default::default()
                    }))
                }
                _ => None,
            }
        }),
    )
    .unwrap();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    // SplitMix64: seeded garbage, the same on every run.
    let mut state = 0x5eed_u64;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let mut valid = 0u64;
    for k in 0..3000u32 {
        let len = next() % 200;
        let mut datagram: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        if k % 3 == 0 {
            datagram.extend_from_slice(&encode(MavlinkVersion::V2, k as u8, &message(0, k)));
            valid += 1;
        }
        peer.send_to(&datagram, ("127.0.0.1", port)).unwrap();
        // 2000 datagrams/s, about 200 kB/s: twice what a 921600-baud serial line carries.
        std::thread::sleep(Duration::from_micros(500));
    }
    // Every valid request is heard (loopback loses no datagram at this rate; a fake start
    // byte in the garbage may hold a frame back until more bytes come, so send zeros).
    peer.send_to(&[0u8; 600], ("127.0.0.1", port)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while heard.load(Ordering::Relaxed) < valid && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    let s = link.stats();
    assert_eq!(heard.load(Ordering::Relaxed), valid, "{s:?}");
    assert!(s.rx_garbage_bytes > 100_000, "{s:?}");
    // The link still answers: read back TIMESYNC answers addressed to us.
    let mut buf = [0u8; 2048];
    let mut answers = 0;
    let stats = LinkStats::default();
    let mut framer = Framer::default();
    while let Ok((n, _)) = peer.recv_from(&mut buf) {
        framer.push(&buf[..n], &stats, &mut |_, m| {
            if matches!(m, MavMessage::TIMESYNC(t) if t.tc1 == 1) {
                answers += 1;
            }
        });
    }
    assert!(answers > 0, "no TIMESYNC answer came back");
    eprintln!(
        "fuzz_mavlink: {valid} valid of 3000 datagrams, {answers} answers, {} garbage bytes counted",
        s.rx_garbage_bytes
    );
}
