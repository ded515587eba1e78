//! The pipeline with the IMU (`pipeline::gyro`): a rotating rig under a
//! textured sky, the simulated IMU (`sim::imu`) attached to its frame sets.
//! - vision fails (every camera black): the gyro carries the orientation;
//! - a start tilted by 10 deg: MAVLink's z axis is gravity's within 0.5 deg;
//! - without a mount, or without samples, nothing changes.
//!
//! The measured flights (photographs, aggressive and racing motion) are run
//! by `examples/gyro_flights.rs`.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use spherevo::config::Rig;
use spherevo::pipeline::{
    FrameSet, FrameSource, PipelineBuilder, PipelineOptions, PoseStatus, SourceError, VecSink,
};
use spherevo::publish::mavlink::MountFrames;
use spherevo::publish::MavlinkConfig;
use spherevo::rig_file::ImuMount;
use spherevo::sim::imu::{split_by_frames, synthesize, ImuNoise, ImuSpec};
use spherevo::sim::sources::{RotatingSky, SCENE_FRAME_NS};
use spherevo::sim::trajectory::Trajectory;
use spherevo::stream::ImuSample;
use spherevo::track::GrayImage;

/// The built-in rig at half resolution (fast image tests).
fn small_rig() -> Rig {
    let mut rig = Rig::builtin_uav();
    for c in &mut rig.cameras {
        let m = &mut c.model;
        m.width /= 2;
        m.height /= 2;
        m.fx *= 0.5;
        m.fy *= 0.5;
        m.cx = (m.cx + 0.5) * 0.5 - 0.5;
        m.cy = (m.cy + 0.5) * 0.5 - 0.5;
    }
    rig
}

/// The sky's rotation in a gravity world where the rig starts at `start`
/// (the IMU's trajectory; the sky itself does not know `start`).
struct SkyMotion {
    start: Rotation3<f64>,
    rate: Vector3<f64>,
}

impl Trajectory for SkyMotion {
    fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        let r = self.start * Rotation3::from_scaled_axis(self.rate * t_s);
        Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }
    fn duration_s(&self) -> Option<f64> {
        None
    }
}

/// A frame source with the IMU samples of each frame set attached.
struct WithImu {
    sky: RotatingSky,
    imu: VecDeque<Vec<ImuSample>>,
}

impl FrameSource for WithImu {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        let mut f = self.sky.next_frame_set()?;
        if let Ok(f) = f.as_mut() {
            f.imu = self.imu.pop_front().unwrap_or_default();
        }
        Some(f)
    }
    fn recycle(&mut self, camera: usize, image: GrayImage) {
        self.sky.recycle(camera, image);
    }
}

const R_RIG_IMU: [[f64; 3]; 3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]];

fn mount() -> ImuMount {
    ImuMount {
        rotation_rig_imu: R_RIG_IMU,
        time_offset_ms: 0.0,
    }
}

/// A Pixhawk-class IMU (the figures of `examples/gyro_flights.rs`).
fn pixhawk() -> ImuNoise {
    ImuNoise {
        gyro_noise_density: 1.7e-4,
        gyro_bias_random_walk: 2e-5,
        accel_noise_density: 2e-3,
        accel_bias_random_walk: 3e-4,
        gyro_initial_bias: 0.005,
        accel_initial_bias: 0.02,
    }
}

fn source(
    rate: Vector3<f64>,
    start: Rotation3<f64>,
    frames: u64,
    noise: ImuNoise,
    black: &[(u64, u64)],
) -> WithImu {
    let rig = small_rig();
    let mut sky = RotatingSky::new(&rig, rate, frames, 7);
    for &(a, b) in black {
        for k in 0..rig.cameras.len() {
            sky.black.push((k, a, b));
        }
    }
    let motion = SkyMotion { start, rate };
    let spec = ImuSpec {
        rate_hz: 200.0,
        r_rig_imu: Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_fn(|r, c| {
            R_RIG_IMU[r][c]
        })),
        noise,
        time_offset_s: 0.0,
        seed: 11,
    };
    let times: Vec<u64> = (0..frames).map(|n| n * SCENE_FRAME_NS).collect();
    let t_end = (frames - 1) as f64 * SCENE_FRAME_NS as f64 * 1e-9;
    let samples = synthesize(&motion, &spec, 0.0, t_end);
    WithImu {
        sky,
        imu: split_by_frames(&samples, &times).into(),
    }
}

fn run(src: WithImu, imu: Option<ImuMount>) -> (VecSink, spherevo::pipeline::ReplayReport) {
    let mut sink = VecSink::default();
    let mut pipeline = PipelineBuilder::new(small_rig(), PipelineOptions::default())
        .imu(imu)
        .build()
        .unwrap();
    let report = pipeline.run(src, &mut [&mut sink]).unwrap();
    (sink, report)
}

/// Vision fails for 6 frame sets (every camera black: a reset), the rig
/// turning 5.7 deg meanwhile. The gyro carries the orientation across; vision
/// alone restarts with the orientation it had before the gap.
#[test]
fn the_gyro_carries_the_orientation_over_a_vision_failure() {
    let rate = Vector3::new(0.03, 0.6, -0.04);
    let frames = 40;
    let black = [(12, 17)];
    let truth_end = {
        let sky = RotatingSky::new(&small_rig(), rate, frames, 7);
        sky.pose(frames - 1)
    };
    let err_deg = |sink: &VecSink| {
        let end = sink.poses.last().unwrap().t_world_rig;
        end.rotation.angle_to(&truth_end.rotation).to_degrees()
    };
    let (with, report) = run(
        source(rate, Rotation3::identity(), frames, pixhawk(), &black),
        Some(mount()),
    );
    assert!(report.imu);
    assert!(report.odometry.gyro_bridged >= 6, "{:?}", report.odometry);
    assert!(
        with.poses[12..18]
            .iter()
            .all(|p| p.status.contains(PoseStatus::LOST)),
        "the gap is still flagged lost (no translation)"
    );
    let (without, report_v) = run(
        source(rate, Rotation3::identity(), frames, pixhawk(), &black),
        None,
    );
    assert!(!report_v.imu);
    let (e_imu, e_vision) = (err_deg(&with), err_deg(&without));
    assert!(e_imu < 0.5, "with the IMU: {e_imu} deg");
    assert!(e_vision > 4.0, "vision alone: {e_vision} deg");
    assert!(
        report.track_survival.unwrap() > 0.5,
        "{:?}",
        report.track_survival
    );
}

/// The first frame set is tilted by 10 deg from level: with the IMU the
/// MAVLink local frame's z axis (default mount) is gravity's within
/// 0.5 deg at every frame set; without it the tilt is all there.
#[test]
fn a_tilted_start_is_levelled_for_mavlink() {
    let tilt = Rotation3::from_euler_angles(0.0, 0.0, 10f64.to_radians())
        * Rotation3::from_euler_angles(4f64.to_radians(), 0.0, 0.0);
    let tilt_deg = tilt.angle().to_degrees();
    assert!(tilt_deg > 10.0, "{tilt_deg}");
    let rate = Vector3::new(0.02, 0.3, 0.01);
    let frames = 36;
    let motion = SkyMotion { start: tilt, rate };
    let frames_ned = MountFrames::from_config(&MavlinkConfig::default()).unwrap();
    let worst_deg = |sink: &VecSink| {
        let mut worst = 0.0f64;
        for p in sink.poses.iter().skip(2) {
            let t = p.timestamp_ns as f64 * 1e-9;
            // Gravity (hallway y down) in the rig, the body, then N.
            let r_hall_rig = motion.pose_at(t).rotation.to_rotation_matrix();
            let g_rig = r_hall_rig.inverse() * Vector3::y();
            let g_body = frames_ned.r_body_rig * g_rig;
            let g_n = frames_ned.ned_body(&p.t_world_rig).rotation * g_body;
            worst = worst.max(g_n.angle(&Vector3::z()).to_degrees());
        }
        worst
    };
    let (with, _) = run(source(rate, tilt, frames, pixhawk(), &[]), Some(mount()));
    let (without, _) = run(source(rate, tilt, frames, pixhawk(), &[]), None);
    let (w, v) = (worst_deg(&with), worst_deg(&without));
    assert!(w < 0.5, "with the IMU: {w} deg from gravity");
    assert!(v > 9.0, "without: {v} deg");
}

/// Without a mount the samples are ignored; with a mount but no samples
/// nothing is used: the poses are those of the run without an IMU, bit
/// for bit.
#[test]
fn without_a_mount_or_without_samples_nothing_changes() {
    let rate = Vector3::new(0.03, 0.15, -0.04);
    let frames = 24;
    let src = |noise| source(rate, Rotation3::identity(), frames, noise, &[(10, 10)]);
    let (base, report_base) = run(
        WithImu {
            imu: VecDeque::new(),
            ..src(pixhawk())
        },
        None,
    );
    let (ignored, report_ignored) = run(src(pixhawk()), None);
    let (empty, report_empty) = run(
        WithImu {
            imu: VecDeque::new(),
            ..src(pixhawk())
        },
        Some(mount()),
    );
    assert!(!report_base.imu && !report_ignored.imu && !report_empty.imu);
    let key = |s: &VecSink| {
        s.poses
            .iter()
            .map(|p| (p.sequence, p.t_world_rig, p.status, p.covariance))
            .collect::<Vec<_>>()
    };
    assert_eq!(key(&base), key(&ignored));
    assert_eq!(key(&base), key(&empty));
    assert_eq!(report_base.track_survival, report_ignored.track_survival);
    // The same frames with the IMU used do differ (the test can fail).
    let (used, report_used) = run(src(pixhawk()), Some(mount()));
    assert!(report_used.imu);
    assert_ne!(key(&base), key(&used));
}
