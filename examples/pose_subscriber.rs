//! Subscribes to spherevo's iceoryx2 pose service and prints every pose.
//!
//! ```text
//! cargo run --release --example pose_subscriber -- [SERVICE] [--count N] [--timeout S]
//! ```
//! Defaults: service `spherevo/pose`, no count limit, 10 s without a pose
//! ends it. The payload is `spherevo::publish::RigPose` (see its layout).

use std::time::Duration;

use spherevo::publish::IpcSubscriber;

fn main() {
    let mut service = "spherevo/pose".to_string();
    let mut count: u64 = 0;
    let mut timeout_s: f64 = 10.0;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| {
            args.next().unwrap_or_else(|| {
                eprintln!("pose_subscriber: {name} needs a value");
                std::process::exit(2)
            })
        };
        match a.as_str() {
            "--count" => count = value("--count").parse().unwrap_or(0),
            "--timeout" => timeout_s = value("--timeout").parse().unwrap_or(10.0),
            "-h" | "--help" => {
                println!("pose_subscriber [SERVICE] [--count N] [--timeout S]");
                return;
            }
            s => service = s.to_string(),
        }
    }
    let sub = match IpcSubscriber::open(&service, 16) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("pose_subscriber: {e}");
            std::process::exit(1)
        }
    };
    let mut received = 0u64;
    loop {
        match sub.receive_timeout(Duration::from_secs_f64(timeout_s.max(0.001))) {
            Ok(Some(p)) => {
                received += 1;
                let [x, y, z] = p.position_m;
                println!(
                    "seq {} t {:.6} s p [{x:.4} {y:.4} {z:.4}] m status {:#x} inliers {} cameras {} reset {}",
                    p.sequence,
                    p.timestamp_ns as f64 * 1e-9,
                    p.status,
                    p.inliers,
                    p.cameras_used,
                    p.reset_counter
                );
                if count > 0 && received >= count {
                    break;
                }
            }
            Ok(None) => break,
            Err(e) => {
                eprintln!("pose_subscriber: {e}");
                std::process::exit(1)
            }
        }
    }
    eprintln!("pose_subscriber: {received} poses");
}
