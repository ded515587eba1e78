//! The pipeline through its public API: `run_offline` on an image source,
//! the replay JSON, TUM files.

use std::path::PathBuf;

use spherevo::config::{Config, Rig, RigConfig};
use spherevo::pipeline::{run_offline, PoseSink, PoseStatus, TumFileSink, VecSink};
use spherevo::sim::sources::RotatingSky;

/// The built-in rig at half resolution (fast image tests).
fn small_config() -> Config {
    let mut rig = RigConfig::builtin_uav();
    for c in &mut rig.cameras {
        c.width /= 2;
        c.height /= 2;
        c.fx *= 0.5;
        c.fy *= 0.5;
        c.cx = (c.cx + 0.5) * 0.5 - 0.5;
        c.cy = (c.cy + 0.5) * 0.5 - 0.5;
    }
    Config::with_rig(rig)
}

fn temp_file(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("spherevo-pipeline-{}-{name}", std::process::id()))
}

#[test]
fn run_offline_reports_json_and_writes_tum() {
    let cfg = small_config();
    let rig = Rig::from_cameras(&cfg.cameras);
    let source = RotatingSky::new(&rig, nalgebra::Vector3::new(0.0, 0.2, 0.05), 20, 3);
    let path = temp_file("est.tum");
    let mut tum = TumFileSink::create(&path).unwrap();
    let mut poses = VecSink::default();
    let sinks: &mut [&mut (dyn PoseSink + Send)] = &mut [&mut tum, &mut poses];
    let report = run_offline(&cfg, &rig, source, sinks).unwrap();
    assert_eq!(report.frames, 20);
    assert_eq!(report.published, 20);
    assert_eq!(report.dropped, 0);
    assert!(report.frame_sets_per_s > 0.0);
    assert!(report.latency_ms.p50 > 0.0 && report.latency_ms.p50 <= report.latency_ms.max);
    assert!(poses
        .poses
        .iter()
        .all(|p| p.status.contains(PoseStatus::OK)));

    // The replay keys of docs/contracts.md, nothing else (`skipped_frames` is the bag
    // source's: the CLI adds it).
    let json = report.to_json();
    let mut keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "ate_percent",
            "ate_rmse_m",
            "ate_se3_percent",
            "dropped",
            "flagged_frames",
            "frame_sets_per_s",
            "frames",
            "imu",
            "latency_ms",
            "nees_position",
            "path_length_m",
            "resets",
            "rpe_rot_deg_per_m",
            "scale_error_percent",
            "scale_segments",
            "stage_ms",
            "track_survival"
        ]
    );
    // A pure rotation has no path: ATE percent is null, not NaN.
    assert!(
        json["ate_percent"].is_null() || json["ate_percent"].as_f64().is_some_and(f64::is_finite)
    );
    assert!(report.rpe_rot_deg_per_m.is_none());

    let text = std::fs::read_to_string(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 20);
    for l in &lines {
        let f: Vec<f64> = l.split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(f.len(), 8, "{l}");
        let qn = (f[4] * f[4] + f[5] * f[5] + f[6] * f[6] + f[7] * f[7]).sqrt();
        assert!((qn - 1.0).abs() < 1e-6, "{l}");
    }
    assert!(lines[1].starts_with("0.033333333 "), "{}", lines[1]);
}

mod rendered {
    use std::sync::OnceLock;

    use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion};
    use spherevo::config::Rig;
    use spherevo::pipeline::{
        FrameSet, PipelineBuilder, PipelineError, PipelineOptions, PoseStatus, ReplayReport,
        VecSink,
    };
    use spherevo::sim::flight::Flight;
    use spherevo::sim::hallway::Hallway;
    use spherevo::sim::render::{RenderOptions, Renderer, Scene};
    use spherevo::sim::sources::{MemorySource, RenderedSource};
    use spherevo::track::GrayImage;

    use super::small_config;

    const FRAMES: usize = 90;

    fn small_rig() -> Rig {
        Rig::from_cameras(&small_config().cameras)
    }

    fn renderer(seed: u64) -> Renderer {
        let scene = Scene::procedural(&Hallway::default(), seed);
        let opts = RenderOptions {
            seed,
            ..RenderOptions::default()
        };
        Renderer::new(&small_rig(), scene, opts)
    }

    /// The built-in flight of seed 1, half resolution, rendered once.
    fn curved() -> &'static [FrameSet] {
        static F: OnceLock<Vec<FrameSet>> = OnceLock::new();
        F.get_or_init(|| {
            let poses = Flight::builtin(1).poses(FRAMES, 30.0);
            RenderedSource::poses(renderer(1), poses, 30.0).render_all()
        })
    }

    /// Straight along the hallway at 1.2 m/s with small attitude changes.
    fn straight() -> &'static [FrameSet] {
        static F: OnceLock<Vec<FrameSet>> = OnceLock::new();
        F.get_or_init(|| {
            let poses = (0..FRAMES)
                .map(|n| {
                    let t = n as f64 / 30.0;
                    let r = Rotation3::from_euler_angles(
                        0.04 * (1.1 * t).sin(),
                        0.3 + 0.05 * (0.7 * t).sin(),
                        0.03 * (0.9 * t).cos(),
                    );
                    Isometry3::from_parts(
                        Translation3::new(0.5, -0.5, -5.0 + 1.2 * t),
                        UnitQuaternion::from_rotation_matrix(&r),
                    )
                })
                .collect();
            RenderedSource::poses(renderer(2), poses, 30.0).render_all()
        })
    }

    fn run(frames: Vec<FrameSet>) -> (Result<ReplayReport, PipelineError>, VecSink) {
        let mut sink = VecSink::default();
        let mut p = PipelineBuilder::new(small_rig(), PipelineOptions::default())
            .build()
            .unwrap();
        let r = p.run(MemorySource::new(frames), &mut [&mut sink]);
        (r, sink)
    }

    fn blacken(f: &mut FrameSet, cam: usize) {
        let (w, h) = (f.images[cam].width(), f.images[cam].height());
        f.images[cam] = GrayImage::new(w, h);
    }

    #[test]
    fn rendered_flight_matches_ground_truth() {
        let (r, sink) = run(curved().to_vec());
        let r = r.unwrap();
        eprintln!("{} {:?}", r.to_json(), r.odometry);
        assert_eq!(
            (r.frames, r.published, r.resets),
            (FRAMES as u64, FRAMES as u64, 0)
        );
        let ate = r.ate_percent.unwrap();
        assert!(ate < 0.5, "ATE {ate} % of {:?} m", r.path_length_m);
        assert!(r.path_length_m.unwrap() > 3.0);
        assert!(sink.poses.iter().all(|p| p.status.contains(PoseStatus::OK)));
        assert!(r.rpe_rot_deg_per_m.unwrap() < 0.5);
    }

    #[test]
    fn scale_propagates_without_drift_on_a_straight_flight() {
        let (r, _) = run(straight().to_vec());
        let r = r.unwrap();
        assert_eq!(r.resets, 0);
        let (est, gt) = (&r.estimated, &r.ground_truth);
        // Estimated over true distance in the first and last thirds.
        let ratio = |a: usize, b: usize| {
            let de = (est[b].t_world_rig.translation.vector
                - est[a].t_world_rig.translation.vector)
                .norm();
            let dg = (gt[b].t_world_rig.translation.vector - gt[a].t_world_rig.translation.vector)
                .norm();
            de / dg
        };
        let (early, late) = (ratio(15, 45), ratio(55, 85));
        eprintln!("straight: early {early:.4} late {late:.4} {}", r.to_json());
        assert!(
            (late / early - 1.0).abs() < 0.03,
            "early {early} late {late}"
        );
        assert!(r.ate_percent.unwrap() < 0.5, "{}", r.to_json());
    }

    #[test]
    fn a_blank_camera_degrades_rather_than_fails() {
        let mut frames = curved().to_vec();
        blacken(&mut frames[40], 2);
        let (r, sink) = run(frames);
        let r = r.unwrap();
        assert_eq!(r.resets, 0);
        let p = &sink.poses[40];
        assert!(
            p.status.contains(PoseStatus::OK | PoseStatus::DEGRADED),
            "{:?}",
            p.status
        );
        assert_eq!(p.cameras_used, 2);
        assert!(sink
            .poses
            .iter()
            .all(|p| !p.status.contains(PoseStatus::LOST)));
        assert!(r.ate_percent.unwrap() < 1.0, "{}", r.to_json());
    }

    #[test]
    fn all_black_frames_lead_to_a_reset_not_a_panic() {
        let mut frames = curved().to_vec();
        for f in &mut frames[30..45] {
            for k in 0..3 {
                blacken(f, k);
            }
        }
        let (r, sink) = run(frames);
        let r = r.unwrap();
        assert_eq!(r.published, FRAMES as u64);
        assert_eq!(r.resets, 1, "{:?}", r.odometry);
        assert!(sink.poses[30..45]
            .iter()
            .all(|p| p.status.contains(PoseStatus::LOST)));
        assert!(sink.poses[48..]
            .iter()
            .all(|p| p.status.contains(PoseStatus::OK) && p.reset_counter == 1));
        assert!(sink
            .poses
            .iter()
            .all(|p| p.covariance.iter().all(|v| v.is_finite())));
    }

    #[test]
    fn a_source_error_is_reported() {
        let src =
            MemorySource::new(curved()[..30].to_vec()).with_error_at(20, "camera 1 timed out");
        let mut sink = VecSink::default();
        let mut p = PipelineBuilder::new(small_rig(), PipelineOptions::default())
            .build()
            .unwrap();
        match p.run(src, &mut [&mut sink]) {
            Err(PipelineError::Source {
                after_frames,
                source,
            }) => {
                assert_eq!(after_frames, 20);
                assert!(source.to_string().contains("timed out"));
            }
            other => panic!("expected a source error, got {other:?}"),
        }
        assert_eq!(sink.poses.len(), 20);
        // A rendered source's own error the same way.
        let mut src = RenderedSource::poses(renderer(3), Flight::builtin(3).poses(5, 30.0), 30.0);
        src.error_at = Some(2);
        let e = p.run(src, &mut []).unwrap_err();
        assert!(
            matches!(
                e,
                PipelineError::Source {
                    after_frames: 2,
                    ..
                }
            ),
            "{e}"
        );
    }

    /// The acceptance run: the built-in flight (300 frame sets, full
    /// resolution) pre-rendered into memory; `cargo test --release --test
    /// pipeline -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn builtin_flight_acceptance() {
        let frames = RenderedSource::builtin_flight(0, 300).render_all();
        let mut sink = VecSink::default();
        let mut p = PipelineBuilder::new(Rig::builtin_uav(), PipelineOptions::default())
            .build()
            .unwrap();
        let r = p.run(MemorySource::new(frames), &mut [&mut sink]).unwrap();
        println!("{}", r.to_json());
        assert!(r.ate_percent.unwrap() <= 0.5, "{}", r.to_json());
        assert_eq!(r.resets, 0);
    }
}
