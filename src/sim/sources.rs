//! Simple sources: frame sets held in memory ([`MemorySource`], with
//! optional error injection), a synthetic *tracked-feature* generator
//! ([`PointFeatureScene`]) that exercises the estimation stage without
//! images: the paper's hallway points projected through the true rig (camera
//! models, offsets), pixel noise, a tracker-like life cycle of features (a
//! live set per camera, dropped when they leave the image, replenished with
//! new ids below `min_features`), and optionally slipping tracks; and a
//! cheap *image* source ([`RotatingSky`]): the rig rotating under a textured
//! sky at infinity, geometrically exact for a pure rotation, to run the whole
//! pipeline (trackers included) in tests without the hallway renderer; and
//! the textured hallway itself ([`RenderedSource`]: `sim::render` along the
//! built-in flight or any list of poses, rendered on demand into recycled
//! buffers, or all at once into memory for throughput measurements).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::flight::Flight;
use super::hallway::Hallway;
use super::render::{builtin_renderer, Renderer, BUILTIN_FPS};
use crate::geometry::rig::Rig;
use crate::stream::{
    CameraFeatures, FrameSet, FrameSource, ImuSample, SourceError, TrackedBearing,
};
use crate::track::synth::BlobTexture;
use crate::track::GrayImage;

/// Frame sets held in memory (pre-rendered), delivered in order.
#[derive(Debug, Default)]
pub struct MemorySource {
    frames: VecDeque<FrameSet>,
    delivered: u64,
    error_at: Option<(u64, String)>,
    recycled: usize,
}

impl MemorySource {
    pub fn new(frames: Vec<FrameSet>) -> Self {
        Self {
            frames: frames.into(),
            ..Self::default()
        }
    }

    /// Delivers an error instead of frame set number `index` (0-based), then
    /// ends.
    pub fn with_error_at(mut self, index: u64, message: &str) -> Self {
        self.error_at = Some((index, message.to_string()));
        self
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Images handed back by the pipeline.
    pub fn recycled(&self) -> usize {
        self.recycled
    }
}

impl FrameSource for MemorySource {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        if let Some((i, msg)) = &self.error_at {
            if *i == self.delivered {
                self.frames.clear();
                self.delivered += 1;
                return Some(Err(SourceError::Other(msg.clone())));
            }
        }
        let f = self.frames.pop_front()?;
        self.delivered += 1;
        Some(Ok(f))
    }

    fn recycle(&mut self, _camera: usize, _image: GrayImage) {
        self.recycled += 1;
    }
}

/// Trajectory shapes of [`PointFeatureScene`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Path {
    /// Along the hallway at 1.2 m/s with small attitude oscillations.
    Straight,
    /// Part of an ellipse with turns about all axes (yaw up to ~25 deg/s).
    Curved,
}

#[derive(Debug, Clone, Copy)]
struct LiveFeature {
    id: u64,
    point: usize,
    /// Slipping track: pixel drift per frame (zero for a good track).
    drift_px: Vector2<f64>,
    offset_px: Vector2<f64>,
}

/// Synthetic tracked features of the hallway (module doc), 30 fps.
pub struct PointFeatureScene {
    rig: Rig,
    points: Vec<Vector3<f64>>,
    path: Path,
    noise_px: f64,
    /// Fraction of new features that slip (drift 0.2-1 px per frame).
    pub slip_ratio: f64,
    pub max_features: usize,
    pub min_features: usize,
    rng: ChaCha8Rng,
    live: Vec<Vec<LiveFeature>>,
    next_id: Vec<u64>,
    visible: Vec<bool>,
}

/// Frame period of the scene, nanoseconds.
pub const SCENE_FRAME_NS: u64 = 33_333_333;

impl PointFeatureScene {
    fn new(rig: &Rig, path: Path, noise_px: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let hallway = Hallway {
            points_per_wall: 3000,
            ..Hallway::default()
        };
        let points = hallway.points(&mut rng);
        let n = rig.cameras.len();
        Self {
            rig: rig.clone(),
            visible: vec![false; points.len()],
            points,
            path,
            noise_px,
            slip_ratio: 0.0,
            max_features: 300,
            min_features: 200,
            rng,
            live: (0..n).map(|_| Vec::with_capacity(300)).collect(),
            next_id: vec![0; n],
        }
    }

    /// Straight flight along the hallway (z) at 1.2 m/s.
    pub fn straight(rig: &Rig, noise_px: f64, seed: u64) -> Self {
        Self::new(rig, Path::Straight, noise_px, seed)
    }

    /// Curved flight with turns about every axis.
    pub fn curved(rig: &Rig, noise_px: f64, seed: u64) -> Self {
        Self::new(rig, Path::Curved, noise_px, seed)
    }

    /// One empty record per camera.
    pub fn new_buffers(&self) -> Vec<CameraFeatures> {
        (0..self.rig.cameras.len())
            .map(|k| CameraFeatures::with_capacity(k, self.max_features))
            .collect()
    }

    /// Ground-truth `T_world_rig` at time `t_s` (world = hallway box).
    pub fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        match self.path {
            Path::Straight => {
                let p = Vector3::new(0.5 + 0.1 * (0.7 * t_s).sin(), -0.5, -6.0 + 1.2 * t_s);
                let r = Rotation3::from_euler_angles(
                    0.05 * (0.9 * t_s).sin(),
                    0.2 + 0.1 * (0.5 * t_s).sin(),
                    0.04 * (1.3 * t_s).cos(),
                );
                Isometry3::from_parts(
                    Translation3::from(p),
                    UnitQuaternion::from_rotation_matrix(&r),
                )
            }
            Path::Curved => {
                let w = 0.25;
                let a = w * t_s - 1.2;
                let p = Vector3::new(2.5 * a.cos(), 1.0 * (2.0 * a).sin(), 6.0 * a.sin());
                let v = Vector3::new(-2.5 * a.sin(), 2.0 * (2.0 * a).cos(), 6.0 * a.cos());
                let heading = v.x.atan2(v.z);
                let yaw = heading + 0.3 * (0.7 * t_s).sin();
                let r = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
                    * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.12 * (1.1 * t_s).sin())
                    * Rotation3::from_axis_angle(&Vector3::z_axis(), 0.1 * (0.8 * t_s).cos());
                Isometry3::from_parts(
                    Translation3::from(p),
                    UnitQuaternion::from_rotation_matrix(&r),
                )
            }
        }
    }

    fn pixel(&self, k: usize, t_world_rig: &Isometry3<f64>, point: usize) -> Option<Vector2<f64>> {
        let cam = &self.rig.cameras[k];
        let x_rig = t_world_rig.inverse_transform_point(&Point3::from(self.points[point]));
        let p_cam = cam.r_rig_cam.inverse() * (x_rig.coords - cam.t_rig_cam);
        if p_cam.norm() < 0.3 {
            return None;
        }
        let px = cam.model.project(&p_cam)?;
        let m = 12.0;
        let (w, h) = (f64::from(cam.model.width), f64::from(cam.model.height));
        (px.x >= m && px.y >= m && px.x < w - m && px.y < h - m).then_some(px)
    }

    /// Frame set `n`: writes every camera's live features into `out` and
    /// returns `(timestamp_ns, T_world_rig)`. Frames must be requested in
    /// increasing order (features are tracked from the previous request).
    pub fn frame(&mut self, n: usize, out: &mut [CameraFeatures]) -> (u64, Isometry3<f64>) {
        let ts = n as u64 * SCENE_FRAME_NS;
        let pose = self.pose_at(ts as f64 * 1e-9);
        let noise = Normal::new(0.0, self.noise_px.max(0.0)).ok();
        for (k, o) in out.iter_mut().enumerate().take(self.rig.cameras.len()) {
            let mut live = std::mem::take(&mut self.live[k]);
            // Track: keep the features still visible.
            let before = live.len();
            live.retain_mut(|f| {
                f.offset_px += f.drift_px;
                self.pixel(k, &pose, f.point).is_some()
            });
            let tracked = live.len().min(before);
            // Replenish below min_features with new ids.
            if live.len() < self.min_features {
                self.visible.iter_mut().for_each(|v| *v = false);
                for f in &live {
                    self.visible[f.point] = true;
                }
                let start = self.rng.gen_range(0..self.points.len());
                for i in 0..self.points.len() {
                    if live.len() >= self.max_features {
                        break;
                    }
                    let p = (start + i * 7919) % self.points.len();
                    if self.visible[p] || self.pixel(k, &pose, p).is_none() {
                        continue;
                    }
                    self.visible[p] = true;
                    let slip = self.slip_ratio > 0.0 && self.rng.gen_bool(self.slip_ratio.min(1.0));
                    let drift_px = if slip {
                        let a: f64 = self.rng.gen_range(0.0..std::f64::consts::TAU);
                        Vector2::new(a.cos(), a.sin()) * self.rng.gen_range(0.2..1.0)
                    } else {
                        Vector2::zeros()
                    };
                    live.push(LiveFeature {
                        id: self.next_id[k],
                        point: p,
                        drift_px,
                        offset_px: Vector2::zeros(),
                    });
                    self.next_id[k] += 1;
                }
            }
            o.clear();
            o.camera = k;
            o.ok = true;
            o.tracked = tracked;
            let cam = &self.rig.cameras[k];
            for f in &live {
                let Some(px) = self.pixel(k, &pose, f.point) else {
                    continue;
                };
                let mut sample = || noise.map_or(0.0, |d| d.sample(&mut self.rng));
                let px = px + f.offset_px + Vector2::new(sample(), sample());
                if let Some(b) = cam.model.unproject(&px) {
                    o.features.push(TrackedBearing {
                        id: f.id,
                        bearing_rig: cam.r_rig_cam * b,
                    });
                }
            }
            self.live[k] = live;
        }
        (ts, pose)
    }
}

/// The rig rotating at a constant rate under a sky at infinity (module doc).
///
/// Camera `k` sees its own textured plane, fixed in the world (= rig frame
/// at t = 0) at unit distance along its optical axis at rest, through the
/// camera's true model (distortion included); pixels are bilinear samples of
/// a pre-rendered texture. Frame sets at 30 fps; camera images can be made
/// black to test failures.
pub struct RotatingSky {
    rig: Rig,
    /// Rig angular velocity, rad/s (rig frame = world frame axes at t = 0).
    pub rate_rad_s: Vector3<f64>,
    textures: Vec<GrayImage>,
    tex_focal: f64,
    /// Per camera, per pixel: camera-frame bearing (NaN: no ray).
    rays: Vec<Vec<[f32; 3]>>,
    frames: u64,
    next: u64,
    /// `(camera, first, last)`: camera black in frame sets first..=last.
    pub black: Vec<(usize, u64, u64)>,
    /// Images handed back by the pipeline, reused (per camera).
    pool: Vec<Vec<GrayImage>>,
    recycled: usize,
}

impl RotatingSky {
    /// `frames` frame sets of `rig` rotating at `rate_rad_s`.
    pub fn new(rig: &Rig, rate_rad_s: Vector3<f64>, frames: u64, seed: u64) -> Self {
        // Texture planes at the cameras' scale, wide enough for ~10 degrees
        // of rotation beyond the field of view.
        let wmax = rig
            .cameras
            .iter()
            .map(|c| c.model.width)
            .max()
            .unwrap_or(640) as usize;
        let hmax = rig
            .cameras
            .iter()
            .map(|c| c.model.height)
            .max()
            .unwrap_or(480) as usize;
        let (tw, th) = (wmax * 8 / 5, hmax * 5 / 3);
        let textures = (0..rig.cameras.len())
            .map(|k| {
                BlobTexture::with_scales(seed + k as u64, tw, th, 0.0, &[2.5, 5.0, 10.0], 60.0)
                    .render(tw, th, |p| p)
            })
            .collect();
        let rays = rig
            .cameras
            .iter()
            .map(|c| {
                let (w, h) = (c.model.width as usize, c.model.height as usize);
                let mut v = Vec::with_capacity(w * h);
                for y in 0..h {
                    for x in 0..w {
                        let b = c
                            .model
                            .unproject(&Vector2::new(x as f64, y as f64))
                            .map_or([f32::NAN; 3], |b| [b.x as f32, b.y as f32, b.z as f32]);
                        v.push(b);
                    }
                }
                v
            })
            .collect();
        Self {
            rig: rig.clone(),
            rate_rad_s,
            textures,
            tex_focal: rig.mean_focal_px(),
            rays,
            frames,
            next: 0,
            black: Vec::new(),
            pool: (0..rig.cameras.len()).map(|_| Vec::new()).collect(),
            recycled: 0,
        }
    }

    /// Images handed back by the pipeline.
    pub fn recycled(&self) -> usize {
        self.recycled
    }

    /// Ground-truth `T_world_rig` of frame set `n`.
    pub fn pose(&self, n: u64) -> Isometry3<f64> {
        let t = n as f64 * SCENE_FRAME_NS as f64 * 1e-9;
        Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_scaled_axis(self.rate_rad_s * t),
        )
    }

    fn render(&mut self, k: usize, n: u64) -> GrayImage {
        let cam = &self.rig.cameras[k];
        let (w, h) = (cam.model.width as usize, cam.model.height as usize);
        let mut img = match self.pool[k].pop() {
            Some(i) if i.width() == w && i.height() == h => i,
            _ => GrayImage::new(w, h),
        };
        for y in 0..h {
            img.row_mut(y).fill(0);
        }
        if self
            .black
            .iter()
            .any(|&(c, a, b)| c == k && (a..=b).contains(&n))
        {
            return img;
        }
        // Direction in camera k's rest frame: R_rc^T R_wr(t) R_rc b_cam.
        let r =
            cam.r_rig_cam.inverse() * self.pose(n).rotation.to_rotation_matrix() * cam.r_rig_cam;
        let m: [f32; 9] = std::array::from_fn(|i| r.matrix()[(i / 3, i % 3)] as f32);
        let tex = &self.textures[k];
        let (tw, th) = (tex.width(), tex.height());
        let f = self.tex_focal as f32;
        let (cx, cy) = (tw as f32 * 0.5, th as f32 * 0.5);
        for y in 0..h {
            let row = img.row_mut(y);
            for (x, px) in row.iter_mut().enumerate() {
                let b = self.rays[k][y * w + x];
                let e = [
                    m[0] * b[0] + m[1] * b[1] + m[2] * b[2],
                    m[3] * b[0] + m[4] * b[1] + m[5] * b[2],
                    m[6] * b[0] + m[7] * b[1] + m[8] * b[2],
                ];
                if !(e[2] > 0.1) {
                    continue;
                }
                let u = f * e[0] / e[2] + cx;
                let v = f * e[1] / e[2] + cy;
                if !(u >= 0.0 && v >= 0.0 && u < (tw - 1) as f32 && v < (th - 1) as f32) {
                    continue;
                }
                let (u0, v0) = (u.floor(), v.floor());
                let (a, c) = (u - u0, v - v0);
                let (iu, iv) = (u0 as usize, v0 as usize);
                let p = |xx: usize, yy: usize| f32::from(tex.row(yy)[xx]);
                let val = (1.0 - c) * ((1.0 - a) * p(iu, iv) + a * p(iu + 1, iv))
                    + c * ((1.0 - a) * p(iu, iv + 1) + a * p(iu + 1, iv + 1));
                *px = val.round().clamp(0.0, 255.0) as u8;
            }
        }
        img
    }
}

impl FrameSource for RotatingSky {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        if self.next >= self.frames {
            return None;
        }
        let n = self.next;
        self.next += 1;
        Some(Ok(FrameSet {
            sequence: n,
            timestamp_ns: n * SCENE_FRAME_NS,
            images: (0..self.rig.cameras.len())
                .map(|k| self.render(k, n))
                .collect(),
            ground_truth: Some(self.pose(n)),
            imu: Vec::new(),
        }))
    }

    fn recycle(&mut self, camera: usize, image: GrayImage) {
        self.recycled += 1;
        if let Some(p) = self.pool.get_mut(camera) {
            if p.len() < 8 {
                p.push(image);
            }
        }
    }
}

/// Where a [`RenderedSource`] flies.
enum RenderedPath {
    Flight { flight: Box<Flight>, fps: f64 },
    Poses(Vec<Isometry3<f64>>),
}

/// The textured hallway rendered through the rig (module doc). Frame set `n`
/// is at `n / fps` seconds; ground truth is the renderer's `T_world_rig`
/// (hallway box frame; the pipeline re-expresses it relative to the first
/// frame set).
pub struct RenderedSource {
    renderer: Renderer,
    path: RenderedPath,
    frames: u64,
    fps: f64,
    next: u64,
    buffers: Vec<Vec<u8>>,
    pool: Vec<Vec<GrayImage>>,
    /// `(camera, first, last)`: camera black in frame sets first..=last.
    pub black: Vec<(usize, u64, u64)>,
    /// Deliver an error instead of this frame set (then end).
    pub error_at: Option<u64>,
    /// IMU samples to attach (oldest first) and the first not yet attached.
    imu: Vec<ImuSample>,
    imu_next: usize,
}

impl RenderedSource {
    /// `frames` frame sets of the built-in flight of `seed` at 30 fps (the
    /// frames of `sim::render::render_builtin_flight`).
    pub fn builtin_flight(seed: u64, frames: u64) -> Self {
        let flight = Flight::builtin(seed);
        Self::with_path(
            builtin_renderer(seed),
            RenderedPath::Flight {
                flight: Box::new(flight),
                fps: BUILTIN_FPS,
            },
            frames,
            BUILTIN_FPS,
        )
    }

    /// One frame set per pose of `t_world_rig` (box frame), at `fps`.
    pub fn poses(renderer: Renderer, t_world_rig: Vec<Isometry3<f64>>, fps: f64) -> Self {
        let n = t_world_rig.len() as u64;
        Self::with_path(renderer, RenderedPath::Poses(t_world_rig), n, fps)
    }

    fn with_path(renderer: Renderer, path: RenderedPath, frames: u64, fps: f64) -> Self {
        let buffers = renderer.new_buffers();
        let n = renderer.camera_count();
        Self {
            renderer,
            path,
            frames,
            fps: if fps.is_finite() && fps > 0.0 {
                fps
            } else {
                BUILTIN_FPS
            },
            next: 0,
            buffers,
            pool: (0..n).map(|_| Vec::new()).collect(),
            black: Vec::new(),
            error_at: None,
            imu: Vec::new(),
            imu_next: 0,
        }
    }

    /// Attaches IMU samples (oldest first, e.g. from
    /// [`crate::sim::imu::synthesize`]): each frame set gets those stamped in
    /// `(previous set's timestamp, its own]` (the first: all up to it), as
    /// [`crate::sim::imu::split_by_frames`] splits them.
    pub fn with_imu(mut self, samples: Vec<ImuSample>) -> Self {
        self.imu = samples;
        self.imu_next = 0;
        self
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Renders every remaining frame set into memory (for measuring the
    /// pipeline alone).
    pub fn render_all(&mut self) -> Vec<FrameSet> {
        let mut out = Vec::with_capacity(self.frames.saturating_sub(self.next) as usize);
        while let Some(Ok(f)) = self.next_frame_set() {
            out.push(f);
        }
        out
    }

    fn render_one(&mut self, n: u64) -> FrameSet {
        let (t_s, pose) = match &self.path {
            RenderedPath::Flight { flight, fps } => {
                self.renderer
                    .render_frame_set(flight, n, *fps, &mut self.buffers)
            }
            RenderedPath::Poses(p) => {
                let pose = p[n as usize];
                self.renderer.render(&pose, n, &mut self.buffers);
                (n as f64 / self.fps, pose)
            }
        };
        let mut images = Vec::with_capacity(self.buffers.len());
        for (k, buf) in self.buffers.iter().enumerate() {
            let (w, h) = self.renderer.image_size(k).unwrap_or((0, 0));
            let mut img = match self.pool[k].pop() {
                Some(i) if i.width() == w && i.height() == h => i,
                _ => GrayImage::new(w, h),
            };
            let black = self
                .black
                .iter()
                .any(|&(c, a, b)| c == k && (a..=b).contains(&n));
            for y in 0..h {
                let row = img.row_mut(y);
                if black {
                    row.fill(0);
                } else {
                    row.copy_from_slice(&buf[y * w..(y + 1) * w]);
                }
            }
            images.push(img);
        }
        let timestamp_ns = (t_s * 1e9).round() as u64;
        let start = self.imu_next;
        let upto = start + self.imu[start..].partition_point(|s| s.timestamp_ns <= timestamp_ns);
        self.imu_next = upto;
        FrameSet {
            sequence: n,
            timestamp_ns,
            images,
            ground_truth: Some(pose),
            imu: self.imu[start..upto].to_vec(),
        }
    }
}

impl FrameSource for RenderedSource {
    fn next_frame_set(&mut self) -> Option<Result<FrameSet, SourceError>> {
        if self.next >= self.frames {
            return None;
        }
        let n = self.next;
        self.next += 1;
        if self.error_at == Some(n) {
            self.frames = n;
            return Some(Err(SourceError::Other(format!(
                "injected error at frame set {n}"
            ))));
        }
        Some(Ok(self.render_one(n)))
    }

    fn recycle(&mut self, camera: usize, image: GrayImage) {
        if let Some(p) = self.pool.get_mut(camera) {
            if p.len() < 8 {
                p.push(image);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_features_persist_and_replenish() {
        let rig = Rig::builtin_uav();
        let mut s = PointFeatureScene::curved(&rig, 0.0, 1);
        let mut cams = s.new_buffers();
        s.frame(0, &mut cams);
        let first: Vec<u64> = cams[0].features.iter().map(|f| f.id).collect();
        assert!(first.len() >= 200, "{}", first.len());
        for n in 1..30 {
            s.frame(n, &mut cams);
            for c in &cams {
                assert!(c.features.len() >= 150, "{n}: {}", c.features.len());
                assert!(c.features.windows(2).all(|w| w[0].id < w[1].id));
            }
        }
        let common = cams[0]
            .features
            .iter()
            .filter(|f| first.contains(&f.id))
            .count();
        assert!(common > 50, "{common}");
        let g = s.pose_at(0.0);
        assert!(g.translation.vector.norm() < 8.0);
    }

    #[test]
    fn memory_source_injects_errors() {
        let f = FrameSet {
            sequence: 0,
            timestamp_ns: 0,
            images: vec![],
            ground_truth: None,
            imu: Vec::new(),
        };
        let mut src = MemorySource::new(vec![f.clone(), f.clone(), f]).with_error_at(1, "boom");
        assert!(matches!(src.next_frame_set(), Some(Ok(_))));
        assert!(matches!(src.next_frame_set(), Some(Err(SourceError::Other(m))) if m == "boom"));
        assert!(src.next_frame_set().is_none());
    }
}
