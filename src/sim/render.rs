//! Renders the rig's mono8 images of a textured hallway: the image source of
//! the offline pipeline (`spherevo sim`, `spherevo replay` without a bag) and
//! the ground truth of the front-end's tests and accuracy figures.
//!
//! # Scene
//! The hallway box `|x| <= w/2, |y| <= h/2, |z| <= d/2` (world = box frame,
//! y down) seen from inside. Face `f = 2 axis + (1 if on the + side)` lies in
//! the plane `p[axis] = +-half[axis]`; its surface coordinates in metres are
//! `(u, v) = (p[a_u] + half[a_u], p[a_v] + half[a_v])` with
//! `(a_u, a_v) = (z, y)` for the x faces, `(x, z)` for the y faces and
//! `(x, y)` for the z faces, so every face starts at `(0, 0)` in a corner.
//! Each face carries a tiling [`Texture`].
//!
//! # Image formation
//! Pixel `(col, row)` of camera `k` is the sample at pixel coordinates
//! `(col, row)` (OpenCV's convention: integer coordinates are pixel
//! centres). Its ray, fixed for the rig and precomputed once per camera, is
//! ```text
//! bearing_rig = R_rig_cam * unproject(col, row)     (distortion included)
//! origin_w = R_world_rig * t_rig_cam + p_world_rig  (the camera's centre)
//! dir_w    = R_world_rig * bearing_rig
//! ```
//! It leaves the box (seen from inside) through the face of the smallest
//! `t_a = n_a / |dir_w[a]|`, `n_a = half[a] - sign(dir_w[a]) origin_w[a]`
//! (the distance to the plane ahead), at `x = origin_w + t dir_w`.
//!
//! The pixel sees a patch of the wall: with `dtheta` the angle between
//! neighbouring pixels' bearings (precomputed, it grows towards the corners
//! with barrel distortion), the patch is an ellipse with minor axis
//! `t dtheta` and major axis `t dtheta / cos(incidence)`
//! (`cos(incidence) = |dir_w[axis]|`) along the ray's projection on the
//! face. [`Texture::sample_aniso`] filters the texture over it (mip-map level
//! from the footprint, up to `max_anisotropy` trilinear taps along the
//! major axis), so distant and oblique walls do not alias.
//!
//! Motion blur (optional) averages `N` such renders at poses spread evenly
//! over the exposure, centred on the frame time (the ground-truth pose is the
//! one at mid-exposure). Then Gaussian sensor noise of `noise_sigma` grey
//! levels is added and the value rounded and clamped to `u8`. The noise of
//! pixel `i` of camera `k` in frame `n` is entry `hash(seed, n, k, i) mod
//! 2^16` of a fixed table of 65536 standard-normal draws, so it is
//! deterministic per seed and independent of the number of threads. A pose
//! whose camera centre is outside the box renders that camera black, and so
//! are pixels that do not unproject (beyond a lens model's valid range).
//!
//! # Speed
//! Rows are split into bands rendered in parallel with
//! `std::thread::scope` (every camera's bands at once). The ray stage works
//! on eight pixels at a time in fixed-size lane arrays without branches
//! (ray rotation, exit face chosen by cross-multiplied comparisons so only
//! one reciprocal per ray, footprint and filter parameters), and so does
//! the texture filter ([`sample_filtered_lanes`]: texel addressing,
//! bilinear weights and level blends on lanes, the level looked up once when
//! all eight pixels see the same face at the same level, the usual case);
//! only the texel fetches are per pixel (one 4-byte load per bilinear
//! lookup, see [`Texture`]). On x86-64 CPUs with AVX2 the band loop is
//! compiled a second time for AVX2 and chosen at run time: eight f32 per
//! instruction instead of SSE's four, and the same IEEE operations in the
//! same order (no fused multiply-add), so the images are the same bytes on
//! every CPU. On aarch64 the ray stage is written with NEON intrinsics
//! (`render_neon`, two four-lane halves; NEON is baseline there) and the
//! texture stage is the lane code, which LLVM vectorises to NEON itself.
//! All of it is f32; the ground-truth functions below use f64.
//! The cost is ~195 instructions per pixel (callgrind, AVX2); the built-in
//! flight's 300 frame sets are 276 M pixels (`examples/render_time.rs`
//! times them).
//!
//! # Ground truth
//! [`Renderer::hit`] intersects a pixel's ray (f64) with the box,
//! [`Renderer::project_world`] projects a world point into a camera if it is
//! visible (camera centre inside the box, nothing of the box in front of
//! it, in front of the lens, inside the image), and
//! [`Renderer::correspondence`] chains them: where the wall point seen by a
//! pixel at pose A is imaged at pose B. These are the flows the front-end's
//! endpoint-error checks compare against.

use std::sync::{Arc, OnceLock};

use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::geometry::rig::Rig;
use crate::sim::flight::Flight;
use crate::sim::hallway::Hallway;
use crate::sim::texture::{
    footprint_filter, round_i32, sample_filtered_lanes, FootprintFilter, ProceduralOptions,
    Texture, MAX_ANISOTROPY, SAMPLE_LANES,
};
use crate::sim::trajectory::Trajectory;

/// Faces of the box.
pub const FACE_COUNT: usize = 6;
/// Most motion-blur sub-frames per image.
pub const MAX_BLUR_SAMPLES: usize = 16;
/// Pixels per step of the ray stage (those of the texture lanes).
const LANES: usize = SAMPLE_LANES;
/// Frame rate of the built-in flight.
pub const BUILTIN_FPS: f64 = 30.0;
/// Frame sets of the built-in flight.
pub const BUILTIN_FRAMES: usize = 300;
/// Surface axes `(a_u, a_v)` of the faces perpendicular to x, y, z.
const UV_AXES: [(usize, usize); 3] = [(2, 1), (0, 2), (0, 1)];

/// `out[j] = f(j)` for every lane, as a plain loop (which LLVM vectorises
/// more reliably than `array::from_fn`).
macro_rules! lanes {
    ($ty:ty, $init:expr, |$j:ident| $e:expr) => {{
        let mut out: [$ty; LANES] = [$init; LANES];
        for $j in 0..LANES {
            out[$j] = $e;
        }
        out
    }};
}

/// Face index of the face perpendicular to `axis` (0..3) on the given side.
pub fn face_index(axis: usize, positive: bool) -> usize {
    2 * axis.min(2) + usize::from(positive)
}

/// The textured hallway box.
#[derive(Debug, Clone)]
pub struct Scene {
    half: Vector3<f64>,
    faces: [Arc<Texture>; FACE_COUNT],
}

impl Scene {
    /// The hallway with a different procedural texture on each face
    /// (default 1024^2 texels of 1 cm), deterministic per seed.
    pub fn procedural(hallway: &Hallway, seed: u64) -> Self {
        Self::procedural_with(hallway, seed, &ProceduralOptions::default())
    }

    /// Same with explicit texture options (textures made in parallel).
    pub fn procedural_with(hallway: &Hallway, seed: u64, opts: &ProceduralOptions) -> Self {
        let mut made: [Option<Texture>; FACE_COUNT] = Default::default();
        std::thread::scope(|s| {
            for (f, slot) in made.iter_mut().enumerate() {
                let face_seed = seed
                    .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                    .wrapping_add(f as u64 + 1);
                s.spawn(move || *slot = Some(Texture::procedural(face_seed, opts)));
            }
        });
        let faces = made.map(|t| Arc::new(t.unwrap_or_else(|| Texture::procedural(0, opts))));
        Self::from_face_textures(hallway, faces)
    }

    /// The hallway with the given textures (e.g. photographs) cycled over
    /// the faces; `None` when there are none.
    pub fn from_textures(hallway: &Hallway, textures: &[Arc<Texture>]) -> Option<Self> {
        if textures.is_empty() {
            return None;
        }
        let faces = std::array::from_fn(|f| Arc::clone(&textures[f % textures.len()]));
        Some(Self::from_face_textures(hallway, faces))
    }

    /// The hallway with one texture per face (index as [`face_index`]).
    pub fn from_face_textures(hallway: &Hallway, faces: [Arc<Texture>; FACE_COUNT]) -> Self {
        let h = hallway.half_extents().abs();
        let half = if h.iter().all(|v| v.is_finite()) {
            h
        } else {
            Vector3::zeros()
        };
        Self { half, faces }
    }

    pub fn half_extents(&self) -> Vector3<f64> {
        self.half
    }

    pub fn texture(&self, face: usize) -> Option<&Texture> {
        self.faces.get(face).map(|t| t.as_ref())
    }

    /// Strictly inside the box.
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|a| p[a].abs() < self.half[a])
    }

    /// Exit of the ray `origin + t dir` (origin inside the box, `dir` of any
    /// non-zero length): `(t, face)`; `None` if the origin is not inside or
    /// the input is degenerate.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, usize)> {
        if !self.contains(origin) {
            return None;
        }
        let mut best: Option<(f64, usize)> = None;
        for a in 0..3 {
            let d = dir[a];
            if d != 0.0 && d.is_finite() {
                let s = if d > 0.0 { self.half[a] } else { -self.half[a] };
                let t = (s - origin[a]) / d;
                if t >= 0.0 && !matches!(best, Some((bt, _)) if bt <= t) {
                    best = Some((t, face_index(a, d > 0.0)));
                }
            }
        }
        best
    }

    /// Surface coordinates (metres) of a point on `face`.
    pub fn face_coords(&self, face: usize, p: &Vector3<f64>) -> Vector2<f64> {
        let (au, av) = UV_AXES[(face / 2).min(2)];
        Vector2::new(p[au] + self.half[au], p[av] + self.half[av])
    }

    /// The point of `face` with surface coordinates `uv` (metres).
    pub fn face_point(&self, face: usize, uv: &Vector2<f64>) -> Vector3<f64> {
        let axis = (face / 2).min(2);
        let (au, av) = UV_AXES[axis];
        let mut p = Vector3::zeros();
        p[axis] = if face % 2 == 1 {
            self.half[axis]
        } else {
            -self.half[axis]
        };
        p[au] = uv.x - self.half[au];
        p[av] = uv.y - self.half[av];
        p
    }
}

/// Rendering settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Standard deviation of the Gaussian sensor noise, grey levels.
    pub noise_sigma: f64,
    /// Seed of the sensor noise.
    pub seed: u64,
    /// Sub-frames averaged for motion blur (1 = none; at most 16).
    pub motion_blur_samples: u32,
    /// Exposure time over which the sub-frames are spread, seconds.
    pub exposure_s: f64,
    /// Most texture taps along an oblique footprint (1 = isotropic).
    pub max_anisotropy: u32,
    /// Worker threads (0 = all available cores).
    pub threads: usize,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            noise_sigma: 2.0,
            seed: 0,
            motion_blur_samples: 1,
            exposure_s: 0.008,
            max_anisotropy: 4,
            threads: 0,
        }
    }
}

/// Where a pixel's ray meets the box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceHit {
    pub point_world: Vector3<f64>,
    pub face: usize,
    /// From the camera centre, metres.
    pub distance_m: f64,
}

/// One rendered frame set with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    pub index: u64,
    /// Mid-exposure time since the start of the flight.
    pub t_s: f64,
    pub timestamp_ns: u64,
    /// Ground-truth `T_world_rig` (box frame) at mid-exposure.
    pub t_world_rig: Isometry3<f64>,
    /// One row-major mono8 image per camera.
    pub images: Vec<Vec<u8>>,
}

/// Precomputed rays of one camera, structure of arrays (so the ray stage
/// vectorises): `bearing_rig` components, the angle `dtheta` to the
/// neighbouring pixels, and whether the pixel unprojects at all.
#[derive(Debug, Clone)]
struct CamRays {
    width: usize,
    height: usize,
    bx: Vec<f32>,
    by: Vec<f32>,
    bz: Vec<f32>,
    dtheta: Vec<f32>,
    valid: Vec<bool>,
}

/// Per-camera pose for one sub-frame, f32.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct SubPose {
    /// `R_world_rig`, row-major (the ray bearings are in the rig frame).
    pub r: [f32; 9],
    /// Camera centre in the world.
    pub o: [f32; 3],
    pub inside: bool,
}

/// Renders a rig's images of a [`Scene`].
#[derive(Debug, Clone)]
pub struct Renderer {
    rig: Rig,
    scene: Scene,
    opts: RenderOptions,
    cams: Vec<CamRays>,
    threads: usize,
    half: [f32; 3],
    /// Per face: `log2` texels per metre and top level, for the lane stage.
    face_lod: [(f32, f32); FACE_COUNT],
}

impl Renderer {
    /// Precomputes every camera's pixel rays (in parallel over cameras).
    pub fn new(rig: &Rig, scene: Scene, opts: RenderOptions) -> Self {
        let threads = if opts.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            opts.threads
        }
        .clamp(1, 64);
        let mut cams: Vec<Option<CamRays>> = vec![None; rig.cameras.len()];
        std::thread::scope(|s| {
            for (slot, cam) in cams.iter_mut().zip(&rig.cameras) {
                s.spawn(move || *slot = Some(camera_rays(cam)));
            }
        });
        let cams = cams
            .into_iter()
            .zip(&rig.cameras)
            .map(|(c, cam)| c.unwrap_or_else(|| camera_rays(cam)))
            .collect();
        let h = scene.half;
        let face_lod = std::array::from_fn(|f| {
            let t = &scene.faces[f];
            (t.log2_texels_per_m(), t.top_level() as f32)
        });
        Self {
            rig: rig.clone(),
            half: [h.x as f32, h.y as f32, h.z as f32],
            face_lod,
            scene,
            opts,
            cams,
            threads,
        }
    }

    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn options(&self) -> &RenderOptions {
        &self.opts
    }

    pub fn camera_count(&self) -> usize {
        self.cams.len()
    }

    /// `(width, height)` of camera `cam`'s images.
    pub fn image_size(&self, cam: usize) -> Option<(usize, usize)> {
        self.cams.get(cam).map(|c| (c.width, c.height))
    }

    /// Zeroed image buffers of the right sizes, one per camera.
    pub fn new_buffers(&self) -> Vec<Vec<u8>> {
        self.cams
            .iter()
            .map(|c| vec![0u8; c.width * c.height])
            .collect()
    }

    /// Renders one frame set at `t_world_rig` (no motion blur) into `out`
    /// (one buffer per camera, resized as needed; cameras beyond
    /// `out.len()` are skipped).
    pub fn render(&self, t_world_rig: &Isometry3<f64>, frame_index: u64, out: &mut [Vec<u8>]) {
        self.render_blurred(std::slice::from_ref(t_world_rig), frame_index, out);
    }

    /// Renders the average of sub-frames at `poses` (at most
    /// [`MAX_BLUR_SAMPLES`] are used; none gives black images plus noise).
    pub fn render_blurred(&self, poses: &[Isometry3<f64>], frame_index: u64, out: &mut [Vec<u8>]) {
        let poses = &poses[..poses.len().min(MAX_BLUR_SAMPLES)];
        let n = self.cams.len().min(out.len());
        for (img, cam) in out.iter_mut().zip(&self.cams) {
            img.resize(cam.width * cam.height, 0);
        }
        if self.threads <= 1 {
            for (k, img) in out.iter_mut().take(n).enumerate() {
                self.render_rows(k, 0, img, poses, frame_index);
            }
            return;
        }
        std::thread::scope(|s| {
            for (k, img) in out.iter_mut().take(n).enumerate() {
                let (w, h) = (self.cams[k].width, self.cams[k].height);
                let band = h.div_ceil(self.threads).max(1);
                for (b, chunk) in img.chunks_mut((band * w).max(1)).enumerate() {
                    s.spawn(move || self.render_rows(k, b * band, chunk, poses, frame_index));
                }
            }
        });
    }

    /// Renders frame set `index` of `flight` at `fps` into `out`, with motion
    /// blur if configured; returns `(t_s, T_world_rig)` at mid-exposure.
    pub fn render_frame_set<F: Trajectory + ?Sized>(
        &self,
        flight: &F,
        index: u64,
        fps: f64,
        out: &mut [Vec<u8>],
    ) -> (f64, Isometry3<f64>) {
        let fps = if fps.is_finite() && fps > 0.0 {
            fps
        } else {
            BUILTIN_FPS
        };
        let t = index as f64 / fps;
        let pose = flight.pose_at(t);
        let n = (self.opts.motion_blur_samples as usize).clamp(1, MAX_BLUR_SAMPLES);
        let exposure = if self.opts.exposure_s.is_finite() {
            self.opts.exposure_s.clamp(0.0, 1.0)
        } else {
            0.0
        };
        if n == 1 || exposure == 0.0 {
            self.render(&pose, index, out);
        } else {
            let mut poses = [pose; MAX_BLUR_SAMPLES];
            for (j, p) in poses.iter_mut().take(n).enumerate() {
                *p = flight.pose_at(t + exposure * ((j as f64 + 0.5) / n as f64 - 0.5));
            }
            self.render_blurred(&poses[..n], index, out);
        }
        (t, pose)
    }

    /// Renders `frames` frame sets of `flight` at `fps`.
    pub fn render_flight<F: Trajectory + ?Sized>(
        &self,
        flight: &F,
        frames: usize,
        fps: f64,
    ) -> Vec<FrameSet> {
        (0..frames as u64)
            .map(|index| {
                let mut images = self.new_buffers();
                let (t_s, t_world_rig) = self.render_frame_set(flight, index, fps, &mut images);
                FrameSet {
                    index,
                    t_s,
                    timestamp_ns: (t_s * 1e9).round() as u64,
                    t_world_rig,
                    images,
                }
            })
            .collect()
    }

    /// Where the ray of `pixel` in camera `cam` at `t_world_rig` meets the
    /// box (f64, from the camera model directly).
    pub fn hit(
        &self,
        cam: usize,
        pixel: &Vector2<f64>,
        t_world_rig: &Isometry3<f64>,
    ) -> Option<SurfaceHit> {
        let c = self.rig.cameras.get(cam)?;
        let b_cam = c.model.unproject(pixel)?;
        let dir_w = t_world_rig.rotation * (c.r_rig_cam * b_cam);
        let origin_w = (t_world_rig * Point3::from(c.t_rig_cam)).coords;
        let (t, face) = self.scene.intersect(&origin_w, &dir_w)?;
        let point_world = origin_w + dir_w * t;
        point_world
            .iter()
            .all(|v| v.is_finite())
            .then_some(SurfaceHit {
                point_world,
                face,
                distance_m: t,
            })
    }

    /// Pixel of `point_world` in camera `cam` at `t_world_rig`, if visible:
    /// camera centre inside the box, no part of the box between them, in
    /// front of the lens and inside the image.
    pub fn project_world(
        &self,
        cam: usize,
        t_world_rig: &Isometry3<f64>,
        point_world: &Vector3<f64>,
    ) -> Option<Vector2<f64>> {
        let c = self.rig.cameras.get(cam)?;
        let centre_w = (t_world_rig * Point3::from(c.t_rig_cam)).coords;
        let ray = point_world - centre_w;
        let dist = ray.norm();
        if !(dist.is_finite() && dist > 1e-9) {
            return None;
        }
        let (t, _) = self.scene.intersect(&centre_w, &(ray / dist))?;
        if t < dist * (1.0 - 1e-9) - 1e-9 {
            return None;
        }
        let x_rig = t_world_rig.inverse_transform_point(&Point3::from(*point_world));
        let p_cam = c.r_rig_cam.inverse() * (x_rig.coords - c.t_rig_cam);
        let px = c.model.project(&p_cam)?;
        c.model.in_image(&px).then_some(px)
    }

    /// Ground-truth flow: where the wall point seen by `pixel_a` of camera
    /// `cam` at pose A is imaged by the same camera at pose B (`None` if the
    /// pixel has no ray or the point is not visible at B).
    pub fn correspondence(
        &self,
        cam: usize,
        pixel_a: &Vector2<f64>,
        t_world_rig_a: &Isometry3<f64>,
        t_world_rig_b: &Isometry3<f64>,
    ) -> Option<Vector2<f64>> {
        let hit = self.hit(cam, pixel_a, t_world_rig_a)?;
        self.project_world(cam, t_world_rig_b, &hit.point_world)
    }

    fn sub_pose(&self, cam: usize, pose: &Isometry3<f64>) -> SubPose {
        let r = pose.rotation.to_rotation_matrix();
        let m = r.matrix();
        let o = (pose * Point3::from(self.rig.cameras[cam].t_rig_cam)).coords;
        let finite = m.iter().chain(o.iter()).all(|v| v.is_finite());
        SubPose {
            r: std::array::from_fn(|i| m[(i / 3, i % 3)] as f32),
            o: [o.x as f32, o.y as f32, o.z as f32],
            inside: finite && self.scene.contains(&o),
        }
    }

    /// Renders rows `row0..` of camera `k` into `buf` (whole rows), with
    /// AVX2 code where the CPU has it (the lane loops then run eight f32 at
    /// a time instead of four) and the NEON ray stage on aarch64; the same
    /// IEEE operations in the same order, so the same bytes.
    fn render_rows(
        &self,
        k: usize,
        row0: usize,
        buf: &mut [u8],
        poses: &[Isometry3<f64>],
        frame_index: u64,
    ) {
        if !crate::simd::portable_forced() {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above), the only
                // requirement of the target-feature function.
                unsafe { self.render_rows_avx2(k, row0, buf, poses, frame_index) };
                return;
            }
            #[cfg(target_arch = "aarch64")]
            {
                self.render_rows_lanes::<super::render_neon::NeonRays>(
                    k,
                    row0,
                    buf,
                    poses,
                    frame_index,
                );
                return;
            }
        }
        self.render_rows_lanes::<PortableRays>(k, row0, buf, poses, frame_index);
    }

    /// [`Self::render_rows_lanes`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn render_rows_avx2(
        &self,
        k: usize,
        row0: usize,
        buf: &mut [u8],
        poses: &[Isometry3<f64>],
        frame_index: u64,
    ) {
        self.render_rows_lanes::<PortableRays>(k, row0, buf, poses, frame_index);
    }

    /// The band loop, with ray stage `R`.
    #[inline(always)]
    fn render_rows_lanes<R: RayStage>(
        &self,
        k: usize,
        row0: usize,
        buf: &mut [u8],
        poses: &[Isometry3<f64>],
        frame_index: u64,
    ) {
        let cam = &self.cams[k];
        let mut subs = [SubPose::default(); MAX_BLUR_SAMPLES];
        for (s, p) in subs.iter_mut().zip(poses) {
            *s = self.sub_pose(k, p);
        }
        let subs = &subs[..poses.len()];
        let inv_n = 1.0 / poses.len().max(1) as f32;
        let sigma = if self.opts.noise_sigma.is_finite() {
            self.opts.noise_sigma.max(0.0) as f32
        } else {
            0.0
        };
        let table = noise_table();
        let base = splitmix64(
            self.opts
                .seed
                .wrapping_mul(0xa076_1d64_78bd_642f)
                .wrapping_add(frame_index.wrapping_mul(0xe703_7ed1_a0b4_28db))
                .wrapping_add((k as u64).wrapping_mul(0x8ebc_6af0_9c88_c6e3)),
        );
        let (key, salt) = (base as u32, (base >> 32) as u32);
        let start = row0 * cam.width;
        let end = (start + buf.len()).min(cam.width * cam.height);
        let mut acc = [0f32; LANES];
        for (c, out) in buf[..end.saturating_sub(start)]
            .chunks_mut(LANES)
            .enumerate()
        {
            let i0 = start + c * LANES;
            acc.fill(0.0);
            for sp in subs {
                self.shade_lanes::<R>(sp, cam, i0, out.len(), &mut acc);
            }
            let noise: [f32; LANES] = if sigma > 0.0 {
                let idx: [u32; LANES] = lanes!(u32, 0, |j| mix32(key ^ (i0 + j) as u32)
                    .wrapping_add(salt)
                    >> 16);
                lanes!(f32, 0.0, |j| sigma * table[idx[j] as usize & 0xffff])
            } else {
                [0.0; LANES]
            };
            let valid = &cam.valid[i0..i0 + LANES];
            let px = lanes!(u8, 0, |j| {
                let v = acc[j] * inv_n + noise[j];
                // NaN becomes 0.
                let v = if valid[j] && v > 0.0 {
                    v.min(255.0)
                } else {
                    0.0
                };
                round_i32(v) as u8
            });
            out.copy_from_slice(&px[..out.len()]);
        }
    }

    /// Adds the texture value seen along the rays of pixels `i0..i0 + m`
    /// (`m <= LANES`) from one sub-frame pose to `acc`. The ray stage (`R`)
    /// works on fixed-size lane arrays without branches so that it
    /// vectorises; the texture lookups are per pixel.
    #[inline(always)]
    fn shade_lanes<R: RayStage>(
        &self,
        sp: &SubPose,
        cam: &CamRays,
        i0: usize,
        m: usize,
        acc: &mut [f32; LANES],
    ) {
        if !sp.inside {
            return;
        }
        let mut b = [[0f32; LANES]; 4];
        // The ray arrays are padded to whole lanes.
        for (dst, src) in b.iter_mut().zip([&cam.bx, &cam.by, &cam.bz, &cam.dtheta]) {
            dst.copy_from_slice(&src[i0..i0 + LANES]);
        }
        let ray = R::rays(sp, &self.half, &b);
        let face = lanes!(usize, 0, |j| ray.face[j] as usize);
        let log2s = lanes!(f32, 0.0, |j| self.face_lod[face[j]].0);
        let tops = lanes!(f32, 0.0, |j| self.face_lod[face[j]].1);
        let cap = self.opts.max_anisotropy.clamp(1, MAX_ANISOTROPY) as f32;
        let mut filt = [FootprintFilter::default(); LANES];
        for j in 0..LANES {
            filt[j] = footprint_filter(
                ray.minor[j],
                ray.major[j],
                ray.du[j],
                ray.dv[j],
                cap,
                log2s[j],
                tops[j],
            );
        }
        let tex: [&Texture; LANES] = std::array::from_fn(|j| self.scene.faces[face[j]].as_ref());
        let s = sample_filtered_lanes(&tex, &ray.u, &ray.v, &filt);
        for j in 0..m {
            acc[j] += s[j];
        }
    }
}

/// What the ray stage gives the texture stage for `LANES` pixels: where each
/// ray leaves the box (face, surface coordinates) and its footprint there.
#[derive(Debug, Clone, Copy)]
pub(super) struct RayLanes {
    /// Face index, `2 axis + positive` (see [`face_index`]).
    pub face: [u32; LANES],
    /// Surface coordinates on that face, metres from its corner.
    pub u: [f32; LANES],
    pub v: [f32; LANES],
    /// Ray direction components along the face's surface axes.
    pub du: [f32; LANES],
    pub dv: [f32; LANES],
    /// Footprint axes (metres): across the ray, and stretched by obliquity.
    pub minor: [f32; LANES],
    pub major: [f32; LANES],
}

/// One implementation of the ray stage (the portable lane code, or NEON
/// intrinsics on aarch64); all give the same bits.
pub(super) trait RayStage {
    /// The rays of bearings `b = [bx, by, bz, dtheta]` (rig frame, unit;
    /// pixel angle) from sub-frame pose `sp` to the walls of a box of half
    /// extents `half`. `sp` must be inside the box.
    fn rays(sp: &SubPose, half: &[f32; 3], b: &[[f32; LANES]; 4]) -> RayLanes;
}

/// The ray stage as fixed-size lane arrays that LLVM vectorises.
pub(super) struct PortableRays;

impl RayStage for PortableRays {
    #[inline(always)]
    fn rays(sp: &SubPose, half: &[f32; 3], b: &[[f32; LANES]; 4]) -> RayLanes {
        let [bx, by, bz, dth] = b.map(F8);
        let (r, o, h) = (&sp.r, &sp.o, half);
        let sp8 = F8::splat;
        let dx = sp8(r[0]) * bx + sp8(r[1]) * by + sp8(r[2]) * bz;
        let dy = sp8(r[3]) * bx + sp8(r[4]) * by + sp8(r[5]) * bz;
        let dz = sp8(r[6]) * bx + sp8(r[7]) * by + sp8(r[8]) * bz;
        let (ax, ay, az) = (dx.abs(), dy.abs(), dz.abs());
        // Distance to the plane ahead along each axis (>= 0 from inside).
        let (px_, py_, pz_) = (dx.positive(), dy.positive(), dz.positive());
        let nx = F8::select(px_, sp8(h[0] - o[0]), sp8(h[0] + o[0]));
        let ny = F8::select(py_, sp8(h[1] - o[1]), sp8(h[1] + o[1]));
        let nz = F8::select(pz_, sp8(h[2] - o[2]), sp8(h[2] + o[2]));
        // Exit axis: smallest n_a / |d_a|, compared without dividing.
        let y_first = (ny * ax).lt(nx * ay);
        let n1 = F8::select(y_first, ny, nx);
        let a1 = F8::select(y_first, ay, ax);
        let z_first = (nz * a1).lt(n1 * az);
        let ns = F8::select(z_first, nz, n1);
        let inv = F8::select(z_first, az, a1).recip();
        let t = ns * inv;
        let (px, py, pz) = (sp8(o[0]) + t * dx, sp8(o[1]) + t * dy, sp8(o[2]) + t * dz);
        // Surface axes: x faces (z, y), y faces (x, z), z faces (x, y).
        let x_face = !(y_first | z_first);
        let y_face = y_first & !z_first;
        let positive = (x_face & px_) | (y_face & py_) | (z_first & pz_);
        RayLanes {
            // face = 2 axis + positive
            face: lanes!(u32, 0, |j| (y_face.0[j] & 2)
                | (z_first.0[j] & 4)
                | (positive.0[j] & 1)),
            u: F8::select(x_face, pz + sp8(h[2]), px + sp8(h[0])).0,
            v: F8::select(y_face, pz + sp8(h[2]), py + sp8(h[1])).0,
            du: F8::select(x_face, dz, dx).0,
            dv: F8::select(y_face, dz, dy).0,
            minor: (t * dth).0,
            major: (t * dth * inv.min(sp8(MAX_OBLIQUITY))).0,
        }
    }
}

/// Cap on the footprint's stretch `1 / |cos|` at grazing incidence.
pub(super) const MAX_OBLIQUITY: f32 = 1e4;

/// Eight f32 lanes; element-wise loops that LLVM turns into SIMD.
#[derive(Debug, Clone, Copy)]
struct F8([f32; LANES]);

/// Eight lane masks (all ones or all zeros).
#[derive(Debug, Clone, Copy)]
struct M8([u32; LANES]);

impl F8 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Self([v; LANES])
    }
    #[inline(always)]
    fn abs(self) -> Self {
        Self(lanes!(f32, 0.0, |j| self.0[j].abs()))
    }
    #[inline(always)]
    fn recip(self) -> Self {
        Self(lanes!(f32, 0.0, |j| 1.0 / self.0[j]))
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        Self(lanes!(f32, 0.0, |j| if o.0[j] < self.0[j] {
            o.0[j]
        } else {
            self.0[j]
        }))
    }
    #[inline(always)]
    fn lt(self, o: Self) -> M8 {
        M8(lanes!(u32, 0, |j| if self.0[j] < o.0[j] { !0 } else { 0 }))
    }
    #[inline(always)]
    fn positive(self) -> M8 {
        M8(lanes!(u32, 0, |j| if self.0[j] > 0.0 { !0 } else { 0 }))
    }
    /// `m ? a : b` per lane, by bit masks.
    #[inline(always)]
    fn select(m: M8, a: Self, b: Self) -> Self {
        Self(lanes!(f32, 0.0, |j| f32::from_bits(
            (a.0[j].to_bits() & m.0[j]) | (b.0[j].to_bits() & !m.0[j])
        )))
    }
}

macro_rules! lane_op {
    ($t:ident, $el:ty, $init:expr, $tr:ident, $f:ident, $op:tt) => {
        impl std::ops::$tr for $t {
            type Output = $t;
            #[inline(always)]
            fn $f(self, o: $t) -> $t {
                $t(lanes!($el, $init, |j| self.0[j] $op o.0[j]))
            }
        }
    };
}
lane_op!(F8, f32, 0.0, Add, add, +);
lane_op!(F8, f32, 0.0, Sub, sub, -);
lane_op!(F8, f32, 0.0, Mul, mul, *);
lane_op!(M8, u32, 0, BitAnd, bitand, &);
lane_op!(M8, u32, 0, BitOr, bitor, |);

impl std::ops::Not for M8 {
    type Output = M8;
    #[inline(always)]
    fn not(self) -> M8 {
        M8(lanes!(u32, 0, |j| !self.0[j]))
    }
}

/// Unprojects every pixel of a camera and measures the angle between
/// neighbouring pixels.
fn camera_rays(cam: &crate::geometry::rig::RigCamera) -> CamRays {
    let (w, h) = (cam.model.width as usize, cam.model.height as usize);
    let bearings: Vec<Option<Vector3<f64>>> = (0..w * h)
        .map(|i| {
            let px = Vector2::new((i % w) as f64, (i / w) as f64);
            cam.model.unproject(&px).map(|b| cam.r_rig_cam * b)
        })
        .collect();
    let at = |x: i64, y: i64| -> Option<Vector3<f64>> {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            None
        } else {
            bearings[y as usize * w + x as usize]
        }
    };
    let fallback = cam.model.pixel_to_angle(1.0);
    let spacing = |x: i64, y: i64, dx: i64, dy: i64| -> Option<f64> {
        match (at(x + dx, y + dy), at(x - dx, y - dy), at(x, y)) {
            (Some(a), Some(b), _) => Some(0.5 * a.angle(&b)),
            (Some(a), None, Some(c)) | (None, Some(a), Some(c)) => Some(a.angle(&c)),
            _ => None,
        }
    };
    // Padded to whole lanes (padding: a harmless ray, never written out).
    let n = (w * h).div_ceil(LANES) * LANES;
    let mut rays = CamRays {
        width: w,
        height: h,
        bx: vec![0.0; n],
        by: vec![0.0; n],
        bz: vec![1.0; n],
        dtheta: vec![fallback as f32; n],
        valid: vec![false; n],
    };
    // Pixels that do not unproject keep the padding ray and are written black.
    for (i, b) in bearings.iter().enumerate() {
        let (x, y) = ((i % w) as i64, (i / w) as i64);
        if let Some(b) = b {
            let du = spacing(x, y, 1, 0).unwrap_or(fallback);
            let dv = spacing(x, y, 0, 1).unwrap_or(fallback);
            let dtheta = du.max(dv);
            rays.bx[i] = b.x as f32;
            rays.by[i] = b.y as f32;
            rays.bz[i] = b.z as f32;
            rays.dtheta[i] = if dtheta.is_finite() { dtheta } else { fallback } as f32;
            rays.valid[i] = true;
        }
    }
    rays
}

/// 32-bit integer hash (a "lowbias32" xorshift-multiply mix); vectorises.
#[inline(always)]
fn mix32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// 65536 standard-normal draws (fixed seed), shared by all renderers.
fn noise_table() -> &'static [f32] {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(0x5e45_0e00_0000_0001);
        (0..1 << 16)
            .map(|_| {
                let v: f64 = StandardNormal.sample(&mut rng);
                v as f32
            })
            .collect()
    })
}

/// The renderer of the built-in flight: the paper's rig, the default
/// hallway with procedural textures of `seed`, default options with noise
/// seed `seed`.
pub fn builtin_renderer(seed: u64) -> Renderer {
    let scene = Scene::procedural(&Hallway::default(), seed);
    let opts = RenderOptions {
        seed,
        ..RenderOptions::default()
    };
    Renderer::new(&Rig::builtin_uav(), scene, opts)
}

/// The built-in flight rendered: `frames` frame sets (300 for the
/// built-in) at 30 fps of [`Flight::builtin`]`(seed)` through
/// [`builtin_renderer`]`(seed)`.
pub fn render_builtin_flight(seed: u64, frames: usize) -> Vec<FrameSet> {
    builtin_renderer(seed).render_flight(&Flight::builtin(seed), frames, BUILTIN_FPS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use std::time::Instant;

    /// One shared renderer of the built-in flight (textures are built once).
    fn fixture() -> &'static (Renderer, Flight) {
        static F: OnceLock<(Renderer, Flight)> = OnceLock::new();
        F.get_or_init(|| (builtin_renderer(7), Flight::builtin(7)))
    }

    fn noise_free(r: &Renderer) -> Renderer {
        Renderer {
            opts: RenderOptions {
                noise_sigma: 0.0,
                ..r.opts
            },
            ..r.clone()
        }
    }

    fn bilinear(img: &[u8], w: usize, h: usize, p: &Vector2<f64>) -> Option<f64> {
        let (x0, y0) = (p.x.floor(), p.y.floor());
        if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= w as f64 || y0 + 1.0 >= h as f64 {
            return None;
        }
        let (fx, fy) = (p.x - x0, p.y - y0);
        let (x, y) = (x0 as usize, y0 as usize);
        let g = |xx: usize, yy: usize| f64::from(img[yy * w + xx]);
        let top = g(x, y) * (1.0 - fx) + g(x + 1, y) * fx;
        let bot = g(x, y + 1) * (1.0 - fx) + g(x + 1, y + 1) * fx;
        Some(top * (1.0 - fy) + bot * fy)
    }

    /// Fraction of 16x16 blocks whose Shi-Tomasi score (smaller eigenvalue
    /// of the mean structure tensor) exceeds `min_eig`, and the mean
    /// gradient magnitude.
    fn texture_stats(img: &[u8], w: usize, h: usize, min_eig: f64) -> (f64, f64) {
        let g = |x: usize, y: usize| f64::from(img[y * w + x]);
        let (mut good, mut blocks, mut grad, mut cnt) = (0, 0, 0.0, 0.0);
        for by in (1..h - 17).step_by(16) {
            for bx in (1..w - 17).step_by(16) {
                let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
                for y in by..by + 16 {
                    for x in bx..bx + 16 {
                        let ix = 0.5 * (g(x + 1, y) - g(x - 1, y));
                        let iy = 0.5 * (g(x, y + 1) - g(x, y - 1));
                        sxx += ix * ix;
                        syy += iy * iy;
                        sxy += ix * iy;
                        grad += (ix * ix + iy * iy).sqrt();
                        cnt += 1.0;
                    }
                }
                let (a, c, b) = (sxx / 256.0, syy / 256.0, sxy / 256.0);
                let lmin = 0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt();
                blocks += 1;
                if lmin > min_eig {
                    good += 1;
                }
            }
        }
        (good as f64 / blocks as f64, grad / cnt)
    }

    #[test]
    fn images_are_textured_everywhere() {
        let (r, f) = fixture();
        let r = noise_free(r);
        let mut out = r.new_buffers();
        for t in [0.0, 4.0, 9.0] {
            r.render(&f.pose_at(t), 0, &mut out);
            for (k, img) in out.iter().enumerate() {
                let (w, h) = r.image_size(k).unwrap();
                let mean = img.iter().map(|&v| f64::from(v)).sum::<f64>() / img.len() as f64;
                let var = img
                    .iter()
                    .map(|&v| (f64::from(v) - mean).powi(2))
                    .sum::<f64>()
                    / img.len() as f64;
                assert!(var.sqrt() > 25.0, "t {t} cam {k}: std {}", var.sqrt());
                // Shi-Tomasi: a KLT window anywhere has two strong gradient directions
                // (min eigenvalue 10 grey^2: RMS gradient >= 3 grey levels per pixel
                // both ways, twice the gradient noise of sigma = 2 sensor noise).
                let (frac, grad) = texture_stats(img, w, h, 10.0);
                assert!(frac > 0.95, "t {t} cam {k}: {frac} of blocks trackable");
                assert!(grad > 8.0, "t {t} cam {k}: mean gradient {grad}");
            }
        }
    }

    #[test]
    fn deterministic_per_seed_and_thread_count() {
        let (r, f) = fixture();
        let pose = f.pose_at(2.0);
        let mut a = r.new_buffers();
        let mut b = r.new_buffers();
        r.render(&pose, 5, &mut a);
        r.render(&pose, 5, &mut b);
        assert_eq!(a, b);
        let single = Renderer {
            threads: 1,
            ..r.clone()
        };
        single.render(&pose, 5, &mut b);
        assert_eq!(a, b);
        // The noise changes with the frame index and the seed, and has the set sigma.
        r.render(&pose, 6, &mut b);
        let reseeded = Renderer {
            opts: RenderOptions { seed: 99, ..r.opts },
            ..r.clone()
        };
        let mut c = r.new_buffers();
        reseeded.render(&pose, 5, &mut c);
        for other in [&b, &c] {
            let diff: Vec<f64> = a[0]
                .iter()
                .zip(&other[0])
                .map(|(&x, &y)| f64::from(x) - f64::from(y))
                .collect();
            let changed = diff.iter().filter(|d| **d != 0.0).count();
            assert!(changed > diff.len() / 2);
            let std = (diff.iter().map(|d| d * d).sum::<f64>() / diff.len() as f64).sqrt();
            // Difference of two noises: sigma sqrt(2), plus rounding.
            let expect = r.opts.noise_sigma * 2f64.sqrt();
            assert!((std - expect).abs() < 0.25 * expect, "{std} vs {expect}");
        }
        // A different scene seed gives different walls.
        let other = Renderer::new(
            r.rig(),
            Scene::procedural_with(
                &Hallway::default(),
                8,
                &ProceduralOptions {
                    size_log2: 7,
                    texel_m: 0.08,
                },
            ),
            r.opts,
        );
        other.render(&pose, 5, &mut c);
        let same = a[0].iter().zip(&c[0]).filter(|(x, y)| x == y).count();
        assert!(same < a[0].len() / 5, "{same}");
    }

    #[test]
    fn dispatched_and_portable_paths_render_the_same_bytes() {
        // `render` takes the AVX2 path where the CPU has it; the portable
        // lane code must give the same bytes (same operations, same order).
        let (r, f) = fixture();
        for (t, blur) in [(1.5, 1usize), (6.0, 3)] {
            let poses: Vec<Isometry3<f64>> =
                (0..blur).map(|j| f.pose_at(t + 0.004 * j as f64)).collect();
            let mut a = r.new_buffers();
            r.render_blurred(&poses, 3, &mut a);
            for (k, img) in a.iter().enumerate() {
                let mut b = vec![0u8; img.len()];
                r.render_rows_lanes::<PortableRays>(k, 0, &mut b, &poses, 3);
                assert!(*img == b, "t {t} cam {k}");
            }
        }
    }

    /// A one-texel bright marker at a known surface position of every face.
    fn marker_scene() -> (Scene, Vector2<f64>) {
        let (n, texel) = (256usize, 0.1);
        let (i, j) = (47usize, 87usize);
        let mut data = vec![0.0f32; n * n];
        data[j * n + i] = 255.0;
        let t = Arc::new(Texture::from_luma(n, n, texel, &data).unwrap());
        let uv = Vector2::new((i as f64 + 0.5) * texel, (j as f64 + 0.5) * texel);
        (Scene::from_textures(&Hallway::default(), &[t]).unwrap(), uv)
    }

    #[test]
    fn hallway_points_project_where_the_renderer_draws_them() {
        let (scene, uv) = marker_scene();
        let markers: Vec<Vector3<f64>> =
            (0..FACE_COUNT).map(|f| scene.face_point(f, &uv)).collect();
        let opts = RenderOptions {
            noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let r = Renderer::new(&Rig::builtin_uav(), scene, opts);
        let pose = Isometry3::from_parts(
            Translation3::new(0.3, 0.4, -4.0),
            UnitQuaternion::from_euler_angles(0.06, -0.12, 0.04),
        );
        let mut out = r.new_buffers();
        r.render(&pose, 0, &mut out);
        let mut found = [0usize; 3];
        for (k, img) in out.iter().enumerate() {
            let (w, h) = r.image_size(k).unwrap();
            for m in &markers {
                let Some(px) = r.project_world(k, &pose, m) else {
                    continue;
                };
                let rad = 12i64;
                let (cx, cy) = (px.x.round() as i64, px.y.round() as i64);
                if cx < rad || cy < rad || cx + rad >= w as i64 || cy + rad >= h as i64 {
                    continue;
                }
                let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
                for y in cy - rad..=cy + rad {
                    for x in cx - rad..=cx + rad {
                        let v = f64::from(img[y as usize * w + x as usize]);
                        sw += v;
                        sx += v * x as f64;
                        sy += v * y as f64;
                    }
                }
                assert!(sw > 500.0, "cam {k}: no marker drawn near {px}");
                let centroid = Vector2::new(sx / sw, sy / sw);
                let err = (centroid - px).norm();
                println!(
                    "marker: cam {k}, projected ({:.2}, {:.2}), drawn at ({:.2}, {:.2}): {err:.3} px",
                    px.x, px.y, centroid.x, centroid.y
                );
                assert!(err < 0.15, "cam {k}: marker at {centroid}, projected {px}");
                found[k] += 1;
            }
        }
        assert!(found.iter().all(|&n| n >= 1), "{found:?}");
    }

    #[test]
    fn ground_truth_correspondences_round_trip_and_match_the_images() {
        let (r, _) = fixture();
        let r = noise_free(r);
        let pose_a = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.5, -0.05),
        );
        let motion = Isometry3::from_parts(
            Translation3::new(0.15, -0.05, 0.25),
            UnitQuaternion::from_euler_angles(0.02, -0.04, 0.01),
        );
        let pose_b = pose_a * motion;
        let mut img_a = r.new_buffers();
        let mut img_b = r.new_buffers();
        r.render(&pose_a, 0, &mut img_a);
        r.render(&pose_b, 1, &mut img_b);
        for k in 0..r.camera_count() {
            let (w, h) = r.image_size(k).unwrap();
            let (mut n, mut err_flow, mut err_static) = (0usize, 0.0, 0.0);
            for y in (20..h - 20).step_by(23) {
                for x in (20..w - 20).step_by(19) {
                    let p = Vector2::new(x as f64, y as f64);
                    let same = r.correspondence(k, &p, &pose_a, &pose_a).unwrap();
                    assert!((same - p).norm() < 1e-6);
                    let Some(q) = r.correspondence(k, &p, &pose_a, &pose_b) else {
                        continue;
                    };
                    let back = r.correspondence(k, &q, &pose_b, &pose_a).unwrap();
                    assert!((back - p).norm() < 1e-6, "{p} -> {q} -> {back}");
                    let Some(ib) = bilinear(&img_b[k], w, h, &q) else {
                        continue;
                    };
                    let ia = f64::from(img_a[k][y * w + x]);
                    err_flow += (ia - ib).abs();
                    err_static += (ia - f64::from(img_b[k][y * w + x])).abs();
                    n += 1;
                }
            }
            assert!(n > 300, "cam {k}: {n}");
            let (ef, es) = (err_flow / n as f64, err_static / n as f64);
            println!("flow: cam {k}, {n} points, |I_a - I_b(flow)| {ef:.2}, |I_a - I_b| {es:.2}");
            // The flow explains the image change: residual a fraction of the raw change.
            assert!(ef < 0.25 * es && ef < 8.0, "cam {k}: {ef} vs {es}");
        }
        // Out of view and degenerate input.
        let turned = pose_a * Isometry3::rotation(Vector3::new(0.0, std::f64::consts::PI, 0.0));
        let p = Vector2::new(320.0, 240.0);
        assert!(r.correspondence(0, &p, &pose_a, &turned).is_none());
        assert!(r
            .correspondence(0, &Vector2::new(f64::NAN, 1.0), &pose_a, &pose_b)
            .is_none());
        assert!(r.correspondence(9, &p, &pose_a, &pose_b).is_none());
        let outside = Isometry3::translation(0.0, 0.0, 30.0);
        assert!(r.hit(0, &p, &outside).is_none());
        let hit = r.hit(0, &p, &pose_a).unwrap();
        assert!(r.project_world(0, &outside, &hit.point_world).is_none());
    }

    #[test]
    fn motion_blur_smooths_and_degenerates_to_the_plain_render() {
        let (r, f) = fixture();
        let r = noise_free(r);
        let pose = f.pose_at(3.0);
        let mut plain = r.new_buffers();
        let mut blurred = r.new_buffers();
        r.render(&pose, 0, &mut plain);
        r.render_blurred(&[pose; 4], 0, &mut blurred);
        let max_diff = plain
            .iter()
            .flatten()
            .zip(blurred.iter().flatten())
            .map(|(&a, &b)| (i16::from(a) - i16::from(b)).abs())
            .max()
            .unwrap();
        assert!(max_diff <= 1, "{max_diff}");
        // A 2 degree/frame sweep blurs along the motion.
        let sweep: Vec<Isometry3<f64>> = (0..8)
            .map(|j| pose * Isometry3::rotation(Vector3::new(0.0, 0.005 * j as f64, 0.0)))
            .collect();
        r.render_blurred(&sweep, 0, &mut blurred);
        let (w, h) = r.image_size(0).unwrap();
        let (_, g_plain) = texture_stats(&plain[0], w, h, 0.0);
        let (_, g_blur) = texture_stats(&blurred[0], w, h, 0.0);
        assert!(g_blur < 0.85 * g_plain, "{g_blur} vs {g_plain}");
        // Through the flight convenience.
        let blur = Renderer {
            opts: RenderOptions {
                motion_blur_samples: 4,
                exposure_s: 0.02,
                ..r.opts
            },
            ..r.clone()
        };
        let (t, p) = blur.render_frame_set(f, 90, 30.0, &mut blurred);
        assert!((t - 3.0).abs() < 1e-12 && p == pose);
        assert_ne!(blurred, plain);
    }

    #[test]
    fn degenerate_poses_and_buffers_do_not_panic() {
        let (r, _) = fixture();
        let mut out = vec![Vec::new()];
        r.render(&Isometry3::translation(0.0, 0.0, 50.0), 0, &mut out);
        assert_eq!(out[0].len(), 640 * 480);
        assert!(
            out[0].iter().all(|&v| v <= 12),
            "outside the box is black + noise"
        );
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
        r.render(&nan, 0, &mut out);
        r.render_blurred(&[], 0, &mut out);
        let mut none: Vec<Vec<u8>> = Vec::new();
        r.render(&Isometry3::identity(), 0, &mut none);
        assert!(Scene::from_textures(&Hallway::default(), &[]).is_none());
    }

    #[test]
    fn photographs_tile_across_the_walls() {
        // A 48 x 32 RGB "photo" of diagonal stripes, tiled every 0.96 m.
        let path = std::env::temp_dir().join(format!("spherevo-render-{}.png", std::process::id()));
        let (w, h) = (48u32, 32u32);
        let data: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = if ((i % w) / 4 + (i / w) / 4) % 2 == 0 {
                    40
                } else {
                    210
                };
                [v, v, v]
            })
            .collect();
        {
            let file = std::fs::File::create(&path).unwrap();
            let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header().unwrap().write_image_data(&data).unwrap();
        }
        let photo = Texture::from_png(&path).unwrap().with_tile_width_m(0.96);
        let _ = std::fs::remove_file(&path);
        let (tw, _) = photo.tile_size_m();
        let scene = Scene::from_textures(&Hallway::default(), &[Arc::new(photo)]).unwrap();
        let tex = scene.texture(0).unwrap();
        // Same value one tile over, on any face.
        let a = tex.sample(0.3, 0.2, 1e-3);
        let b = tex.sample(0.3 + 3.0 * tw as f32, 0.2, 1e-3);
        assert!((a - b).abs() < 0.5, "{a} vs {b}");
        let opts = RenderOptions {
            noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let r = Renderer::new(&Rig::builtin_uav(), scene, opts);
        let mut out = r.new_buffers();
        r.render(&Isometry3::translation(0.5, 1.0, -2.0), 0, &mut out);
        for img in &out {
            let (_, grad) = texture_stats(img, 640, 480, 0.0);
            assert!(grad > 5.0, "{grad}");
        }
    }

    #[test]
    fn scene_geometry() {
        let (r, _) = fixture();
        let s = r.scene();
        for f in 0..FACE_COUNT {
            let uv = Vector2::new(1.25, 3.5);
            let p = s.face_point(f, &uv);
            assert!((s.face_coords(f, &p) - uv).norm() < 1e-12);
            let axis = f / 2;
            assert_eq!(p[axis].abs(), s.half_extents()[axis]);
            // The ray from the centre towards the point exits through that face.
            let (t, face) = s.intersect(&Vector3::zeros(), &p).unwrap();
            assert_eq!(face, f);
            assert!((t - 1.0).abs() < 1e-12);
        }
        assert!(s
            .intersect(&Vector3::new(0.0, 0.0, 11.0), &Vector3::z())
            .is_none());
        assert!(s.intersect(&Vector3::zeros(), &Vector3::zeros()).is_none());
    }

    #[test]
    fn render_time_of_one_frame_set() {
        let (r, f) = fixture();
        let mut out = r.new_buffers();
        r.render(&f.pose_at(0.0), 0, &mut out); // warm-up
        let n = 5;
        let start = Instant::now();
        for i in 0..n {
            r.render(&f.pose_at(i as f64 / 30.0), i, &mut out);
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / n as f64;
        println!(
            "render: {ms:.2} ms per frame set of {} cameras at 640x480 ({} threads)",
            r.camera_count(),
            r.threads
        );
    }

    /// `cargo test --release -- --ignored --nocapture builtin_flight_render_time`
    #[test]
    #[ignore]
    fn builtin_flight_render_time() {
        let t0 = Instant::now();
        let r = builtin_renderer(0);
        let setup = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let frames = r.render_flight(&Flight::builtin(0), BUILTIN_FRAMES, BUILTIN_FPS);
        let render = t1.elapsed().as_secs_f64();
        assert_eq!(frames.len(), BUILTIN_FRAMES);
        println!(
            "built-in flight: setup {setup:.2} s, {} frame sets in {render:.2} s ({:.1} ms each, {} threads)",
            frames.len(),
            render * 1e3 / frames.len() as f64,
            r.threads
        );
    }
}
