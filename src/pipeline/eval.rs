//! Trajectory evaluation and TUM files.
//!
//! # ATE ([`ate`])
//! A monocular-style trajectory is known up to a similarity, so the
//! estimated positions `x_i` are aligned to the ground truth `y_i` by the
//! 7-DoF similarity minimising `sum_i |y_i - (s R x_i + t)|^2` (Umeyama 1991,
//! closed form): with the centroids `mu_x, mu_y`, the cross-covariance
//! `S_xy = 1/n sum (y_i - mu_y)(x_i - mu_x)^T = U D V^T` (SVD),
//! `W = diag(1, 1, sign(det U det V))`, `R = U W V^T`,
//! `s = tr(D W) / sigma_x^2` (`sigma_x^2 = 1/n sum |x_i - mu_x|^2`) and
//! `t = mu_y - s R mu_x`. ATE is the RMS of the aligned residuals;
//! `ate_percent = 100 ATE / path length` (ground-truth path length).
//!
//! # Metric ATE ([`ate_se3`])
//! The same with a rigid 6-DoF alignment (no scale: Kabsch, the Umeyama
//! solution with `s = 1`, `t = mu_y - R mu_x`): the error of a trajectory
//! whose positions are meant to be metres. A wrong scale shows here and not
//! in the 7-DoF ATE.
//!
//! # Scale error ([`scale_error_percent`])
//! The matched poses are cut into [`SCALE_SEGMENT_S`]-second segments by
//! timestamp (from the first one); each step between consecutive poses
//! belongs to the segment of its first pose. Per segment, the ratio of the
//! estimated path length (positions as published, no alignment: a length
//! does not depend on a rotation or a shift) to the true one; the figure is
//! the median over segments of `|ratio - 1| * 100`. A trailing segment
//! shorter than half a segment is left out unless it is the only one, and
//! so is a segment whose true path is under [`SCALE_MIN_PATH_M`] (a hover:
//! its ratio means nothing).
//!
//! # Per-segment scale check ([`scale_segments`])
//! The same segments as the scale error (same cut, same tail and hover
//! rules). A segment is **within 5 %** when `|ratio - 1| <= 0.05`, and
//! **flagged** when more than half of its frame sets were published with the
//! `SCALE_UNOBSERVED` or the `DEGRADED` bit. `unflagged_outside_5_percent`
//! counts the segments that are neither: a scale error the autopilot was not
//! told about. The target is zero.
//!
//! # Position NEES ([`nees_position`])
//! The published position covariance `P` (the 3x3 block of the pose's
//! covariance) is of the position in the world frame of the first frame set,
//! in metres once the scale is known. The ground truth is expressed the same
//! way (relative to the first frame set), so the error is `e = p_est - p_gt`
//! with **no alignment**: the first pose anchors both. Per frame
//! `nees = e^T P^-1 e`, chi-square with 3 degrees of freedom for a consistent
//! covariance; the figure is the mean of `nees / 3` (about 1 when
//! consistent, >> 1 overconfident, << 1 too pessimistic) and the fraction of
//! frames with `nees <=` [`CHI2_3_95`]. Frames whose `P` is not positive
//! definite (the anchor pose itself) are left out.
//!
//! # RPE rotation ([`rpe_rot_deg_per_m`])
//! For every frame `i`, the first later frame `j` at least `delta_m` metres
//! further along the ground-truth path: the angle of
//! `(G_i^-1 G_j)^-1 (E_i^-1 E_j)` (relative rotations are invariant to the
//! alignment) divided by that path distance; the mean over `i`, in degrees
//! per metre.
//!
//! # TUM format
//! One pose per line: `timestamp_s tx ty tz qx qy qz qw` (seconds with
//! nanosecond digits).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3};
use serde_json::{json, Value};

use super::{PoseEstimate, PoseSink, PoseStatus, SinkError};
use crate::geometry::rotation_angle_between_deg;

/// A similarity `y = scale * rotation * x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * x * self.scale + self.translation
    }
}

/// Umeyama's least-squares similarity mapping `x[i]` onto `y[i]`; `None`
/// with fewer than 3 pairs, different lengths, non-finite input or all `x`
/// at one point.
pub fn umeyama(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Option<Similarity> {
    fit(x, y, true)
}

/// The least-squares rigid motion (Kabsch: rotation and translation, unit
/// scale) mapping `x[i]` onto `y[i]`; `None` with fewer than 3 pairs, different
/// lengths or non-finite input. With all `x` at one point the rotation is
/// the identity (any rotation fits equally well).
pub fn rigid_alignment(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Option<Similarity> {
    fit(x, y, false)
}

fn fit(x: &[Vector3<f64>], y: &[Vector3<f64>], scaled: bool) -> Option<Similarity> {
    let n = x.len();
    if n < 3 || y.len() != n {
        return None;
    }
    if !x.iter().chain(y).all(|p| p.iter().all(|v| v.is_finite())) {
        return None;
    }
    let nf = n as f64;
    let mu_x = x.iter().sum::<Vector3<f64>>() / nf;
    let mu_y = y.iter().sum::<Vector3<f64>>() / nf;
    let mut s_xy = Matrix3::zeros();
    let mut var_x = 0.0;
    for (p, q) in x.iter().zip(y) {
        let (dx, dy) = (p - mu_x, q - mu_y);
        s_xy += dy * dx.transpose();
        var_x += dx.norm_squared();
    }
    s_xy /= nf;
    var_x /= nf;
    if !(var_x > 1e-300) {
        if scaled {
            return None;
        }
        return Some(Similarity {
            scale: 1.0,
            rotation: Rotation3::identity(),
            translation: mu_y - mu_x,
        });
    }
    let svd = s_xy.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = svd.singular_values;
    let sign = if (u.determinant() * v_t.determinant()) < 0.0 {
        -1.0
    } else {
        1.0
    };
    let w = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign));
    let r = u * w * v_t;
    let scale = if scaled {
        (d[0] + d[1] + sign * d[2]) / var_x
    } else {
        1.0
    };
    let rotation = Rotation3::from_matrix_unchecked(r);
    let translation = mu_y - rotation * mu_x * scale;
    (scale.is_finite() && translation.iter().all(|v| v.is_finite())).then_some(Similarity {
        scale,
        rotation,
        translation,
    })
}

/// Result of [`ate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ate {
    pub rmse_m: f64,
    pub alignment: Similarity,
    /// `alignment.scale` (estimated metres -> true metres).
    pub scale: f64,
}

/// Absolute trajectory error of `est` against `gt` (same length, same
/// order) after the similarity alignment. An estimate that never moved
/// (all positions equal) is compared through its centroid alone.
pub fn ate(est: &[Isometry3<f64>], gt: &[Isometry3<f64>]) -> Option<Ate> {
    if est.len() != gt.len() || est.is_empty() {
        return None;
    }
    let x: Vec<Vector3<f64>> = est.iter().map(|p| p.translation.vector).collect();
    let y: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let alignment = umeyama(&x, &y).unwrap_or_else(|| {
        let n = y.len() as f64;
        Similarity {
            scale: 0.0,
            rotation: Rotation3::identity(),
            translation: y.iter().sum::<Vector3<f64>>() / n,
        }
    });
    let sq: f64 = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (q - alignment.apply(p)).norm_squared())
        .sum();
    let rmse_m = (sq / x.len() as f64).sqrt();
    rmse_m.is_finite().then_some(Ate {
        rmse_m,
        scale: alignment.scale,
        alignment,
    })
}

/// RMS position error of `est` against `gt` (same length, same order)
/// after the rigid 6-DoF alignment ([`rigid_alignment`]), metres.
pub fn ate_se3(est: &[Isometry3<f64>], gt: &[Isometry3<f64>]) -> Option<f64> {
    if est.len() != gt.len() || est.is_empty() {
        return None;
    }
    let x: Vec<Vector3<f64>> = est.iter().map(|p| p.translation.vector).collect();
    let y: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let a = rigid_alignment(&x, &y)?;
    let sq: f64 = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (q - a.apply(p)).norm_squared())
        .sum();
    let rmse = (sq / x.len() as f64).sqrt();
    rmse.is_finite().then_some(rmse)
}

/// Length of the segments of [`scale_error_percent`], seconds.
pub const SCALE_SEGMENT_S: f64 = 10.0;
/// Least true path length of a segment [`scale_error_percent`] uses, metres.
pub const SCALE_MIN_PATH_M: f64 = 0.1;

/// One usable segment of the scale checks (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    /// Estimated / true path length.
    ratio: f64,
    /// Frame sets in the segment, and how many were flagged.
    frames: usize,
    flagged: usize,
}

/// The usable [`SCALE_SEGMENT_S`] segments (module doc, "Scale error");
/// `flagged[i]` is frame `i`'s flag (all false when `flagged` is empty).
fn segments(
    timestamps_ns: &[u64],
    est: &[Isometry3<f64>],
    gt: &[Isometry3<f64>],
    flagged: &[bool],
) -> Vec<Segment> {
    let n = timestamps_ns.len();
    if est.len() != n || gt.len() != n || n < 2 || !(flagged.is_empty() || flagged.len() == n) {
        return Vec::new();
    }
    let seg_ns = (SCALE_SEGMENT_S * 1e9) as u64;
    let t0 = timestamps_ns[0];
    let segment = |i: usize| (timestamps_ns[i].saturating_sub(t0) / seg_ns) as usize;
    let count = segment(n - 1) + 1;
    // Per segment: estimated length, true length, first and last time,
    // frames, flagged frames.
    let mut segs = vec![(0.0f64, 0.0f64, u64::MAX, 0u64, 0usize, 0usize); count];
    for i in 0..n {
        let s = &mut segs[segment(i)];
        s.2 = s.2.min(timestamps_ns[i]);
        s.3 = s.3.max(timestamps_ns[i]);
        s.4 += 1;
        s.5 += usize::from(flagged.get(i).copied().unwrap_or(false));
        if i + 1 < n {
            s.0 += (est[i + 1].translation.vector - est[i].translation.vector).norm();
            s.1 += (gt[i + 1].translation.vector - gt[i].translation.vector).norm();
        }
    }
    segs.iter()
        .enumerate()
        .filter(|(k, s)| {
            let span_s = s.3.saturating_sub(s.2) as f64 * 1e-9;
            (count == 1 || *k + 1 < count || span_s >= 0.5 * SCALE_SEGMENT_S)
                && s.1 >= SCALE_MIN_PATH_M
        })
        .map(|(_, s)| Segment {
            ratio: s.0 / s.1,
            frames: s.4,
            flagged: s.5,
        })
        .filter(|s| s.ratio.is_finite())
        .collect()
}

/// Median over [`SCALE_SEGMENT_S`] segments of `|estimated / true path
/// length - 1| * 100` (module doc); `timestamps_ns[i]` is the time of
/// `est[i]` and `gt[i]` (increasing). `None` without a usable segment.
pub fn scale_error_percent(
    timestamps_ns: &[u64],
    est: &[Isometry3<f64>],
    gt: &[Isometry3<f64>],
) -> Option<f64> {
    let mut errors: Vec<f64> = segments(timestamps_ns, est, gt, &[])
        .iter()
        .map(|s| (s.ratio - 1.0).abs() * 100.0)
        .collect();
    if errors.is_empty() {
        return None;
    }
    errors.sort_by(f64::total_cmp);
    let m = errors.len();
    Some(if m % 2 == 1 {
        errors[m / 2]
    } else {
        0.5 * (errors[m / 2 - 1] + errors[m / 2])
    })
}

/// Largest `|ratio - 1|` a segment of [`scale_segments`] may have to count
/// as within tolerance.
pub const SEGMENT_TOLERANCE: f64 = 0.05;

/// Result of [`scale_segments`] (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ScaleSegments {
    pub count: usize,
    pub within_5_percent: usize,
    pub flagged: usize,
    pub unflagged_outside_5_percent: usize,
}

impl ScaleSegments {
    pub fn to_json(&self) -> Value {
        json!({
            "count": self.count,
            "within_5_percent": self.within_5_percent,
            "flagged": self.flagged,
            "unflagged_outside_5_percent": self.unflagged_outside_5_percent,
        })
    }
}

/// The per-segment scale check (module doc); `flagged[i]`: frame `i` was
/// published with the scale-unobserved or the degraded bit. `None` without
/// a usable segment or with mismatched lengths.
pub fn scale_segments(
    timestamps_ns: &[u64],
    est: &[Isometry3<f64>],
    gt: &[Isometry3<f64>],
    flagged: &[bool],
) -> Option<ScaleSegments> {
    if flagged.len() != timestamps_ns.len() {
        return None;
    }
    let segs = segments(timestamps_ns, est, gt, flagged);
    if segs.is_empty() {
        return None;
    }
    let mut out = ScaleSegments {
        count: segs.len(),
        ..ScaleSegments::default()
    };
    for s in &segs {
        let within = (s.ratio - 1.0).abs() <= SEGMENT_TOLERANCE;
        let is_flagged = 2 * s.flagged > s.frames;
        out.within_5_percent += usize::from(within);
        out.flagged += usize::from(is_flagged);
        out.unflagged_outside_5_percent += usize::from(!within && !is_flagged);
    }
    Some(out)
}

/// The 95 % quantile of the chi-square distribution with 3 degrees of
/// freedom.
pub const CHI2_3_95: f64 = 7.814_727_903_251_178;

/// Result of [`nees_position`] (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Nees {
    /// Mean of `e^T P^-1 e / 3`.
    pub mean: f64,
    /// Fraction of frames with `e^T P^-1 e <= CHI2_3_95`.
    pub within_95: f64,
    /// Frames used.
    pub frames: usize,
    /// The mean over the frames published without the scale-unobserved or
    /// the degraded bit alone (those the pose claims to be right), and their
    /// count; the mean is 0 without such frames.
    pub unflagged_mean: f64,
    pub unflagged_frames: usize,
}

impl Nees {
    pub fn to_json(&self) -> Value {
        json!({
            "mean": self.mean,
            "within_95_percent": self.within_95,
            "frames": self.frames,
            "unflagged_mean": self.unflagged_mean,
            "unflagged_frames": self.unflagged_frames,
        })
    }
}

/// `e^T P^-1 e` of one position error and covariance; `None` when `P` is
/// not positive definite or the result not finite.
pub fn nees3(error: &Vector3<f64>, cov: &Matrix3<f64>) -> Option<f64> {
    let sym = (cov + cov.transpose()) * 0.5;
    let ch = sym.cholesky()?;
    let v = error.dot(&ch.solve(error));
    (v.is_finite() && v >= 0.0).then_some(v)
}

/// The position NEES of `est` (with its published position covariances
/// `cov`) against `gt`, both in the world frame of the first frame set, no
/// alignment (module doc); `flagged[i]`: frame `i` carried the
/// scale-unobserved or the degraded bit (empty: none did). `None` when no
/// frame has a usable covariance or the lengths differ.
pub fn nees_position(
    est: &[Isometry3<f64>],
    cov: &[Matrix3<f64>],
    gt: &[Isometry3<f64>],
    flagged: &[bool],
) -> Option<Nees> {
    if est.len() != gt.len() || cov.len() != gt.len() {
        return None;
    }
    if !flagged.is_empty() && flagged.len() != gt.len() {
        return None;
    }
    let (mut sum, mut inside, mut frames) = (0.0, 0usize, 0usize);
    let (mut sum_u, mut frames_u) = (0.0, 0usize);
    for (i, ((e, p), g)) in est.iter().zip(cov).zip(gt).enumerate() {
        let err = e.translation.vector - g.translation.vector;
        if let Some(v) = nees3(&err, p) {
            sum += v / 3.0;
            inside += usize::from(v <= CHI2_3_95);
            frames += 1;
            if !flagged.get(i).copied().unwrap_or(false) {
                sum_u += v / 3.0;
                frames_u += 1;
            }
        }
    }
    (frames > 0).then(|| Nees {
        mean: sum / frames as f64,
        within_95: inside as f64 / frames as f64,
        frames,
        unflagged_mean: if frames_u > 0 {
            sum_u / frames_u as f64
        } else {
            0.0
        },
        unflagged_frames: frames_u,
    })
}

/// Length of the path through the positions, metres.
pub fn path_length(poses: &[Isometry3<f64>]) -> f64 {
    poses
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum()
}

/// Mean rotation drift in degrees per metre over segments of at least
/// `delta_m` metres of ground-truth path; `None` when the path is shorter.
pub fn rpe_rot_deg_per_m(
    est: &[Isometry3<f64>],
    gt: &[Isometry3<f64>],
    delta_m: f64,
) -> Option<f64> {
    if est.len() != gt.len() || gt.len() < 2 || !(delta_m > 0.0) {
        return None;
    }
    let mut cum = Vec::with_capacity(gt.len());
    let mut acc = 0.0;
    cum.push(0.0);
    for w in gt.windows(2) {
        acc += (w[1].translation.vector - w[0].translation.vector).norm();
        cum.push(acc);
    }
    let (mut sum, mut count) = (0.0, 0usize);
    let mut j = 0;
    for i in 0..gt.len() {
        j = j.max(i + 1);
        while j < gt.len() && cum[j] - cum[i] < delta_m {
            j += 1;
        }
        if j >= gt.len() {
            break;
        }
        let d = cum[j] - cum[i];
        let rel_gt = (gt[i].rotation.inverse() * gt[j].rotation).to_rotation_matrix();
        let rel_est = (est[i].rotation.inverse() * est[j].rotation).to_rotation_matrix();
        sum += rotation_angle_between_deg(&rel_gt, &rel_est) / d;
        count += 1;
    }
    (count > 0).then(|| sum / count as f64)
}

/// Writes TUM lines to any writer.
#[derive(Debug)]
pub struct TumWriter<W: Write> {
    out: W,
}

impl<W: Write> TumWriter<W> {
    pub fn new(out: W) -> Self {
        Self { out }
    }

    pub fn write(
        &mut self,
        timestamp_ns: u64,
        t_world_rig: &Isometry3<f64>,
    ) -> std::io::Result<()> {
        let t = t_world_rig.translation.vector;
        let q = t_world_rig.rotation;
        writeln!(
            self.out,
            "{}.{:09} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            timestamp_ns / 1_000_000_000,
            timestamp_ns % 1_000_000_000,
            t.x,
            t.y,
            t.z,
            q.i,
            q.j,
            q.k,
            q.w
        )
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

/// Writes a whole trajectory `(timestamp_ns, pose)` to a TUM file.
pub fn write_tum_file<'a>(
    path: &Path,
    poses: impl IntoIterator<Item = (u64, &'a Isometry3<f64>)>,
) -> std::io::Result<()> {
    let mut w = TumWriter::new(BufWriter::new(File::create(path)?));
    for (ts, p) in poses {
        w.write(ts, p)?;
    }
    w.flush()
}

/// Index of the first pose published with a known metric scale (no
/// `SCALE_UNOBSERVED` bit); 0 when there is none. The poses before it are
/// in the starting guess's units, not metres (`metric_scale` module doc):
/// the TUM file and the ground-truth figures leave them out, as the
/// autopilot never receives them. A run that never knew its scale keeps
/// every pose (all of them flagged).
pub fn first_metric(statuses: impl IntoIterator<Item = PoseStatus>) -> usize {
    statuses
        .into_iter()
        .position(|s| !s.contains(PoseStatus::SCALE_UNOBSERVED))
        .unwrap_or(0)
}

/// A pose sink writing a TUM file: every published pose (lost ones too:
/// they repeat the held pose), except the leading ones published before
/// the scale was first known ([`first_metric`]), which are held back and
/// dropped once it is, or written at the end if it never is.
#[derive(Debug)]
pub struct TumFileSink {
    writer: TumWriter<BufWriter<File>>,
    metric_seen: bool,
    held: Vec<(u64, Isometry3<f64>)>,
}

impl TumFileSink {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Ok(Self {
            writer: TumWriter::new(BufWriter::new(File::create(path)?)),
            metric_seen: false,
            held: Vec::with_capacity(1024),
        })
    }
}

impl PoseSink for TumFileSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        if !self.metric_seen {
            if pose.status.contains(PoseStatus::SCALE_UNOBSERVED) {
                self.held.push((pose.timestamp_ns, pose.t_world_rig));
                return Ok(());
            }
            self.metric_seen = true;
            self.held.clear();
        }
        Ok(self.writer.write(pose.timestamp_ns, &pose.t_world_rig)?)
    }

    fn finish(&mut self) -> Result<(), SinkError> {
        if !self.metric_seen {
            for (ts, p) in self.held.drain(..) {
                self.writer.write(ts, &p)?;
            }
        }
        Ok(self.writer.flush()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn trajectory() -> Vec<Isometry3<f64>> {
        (0..100)
            .map(|i| {
                let t = i as f64 * 0.1;
                Isometry3::from_parts(
                    Translation3::new(2.0 * t.cos(), 0.3 * (2.0 * t).sin(), 5.0 * t.sin()),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1 * t, t, -0.05 * t)),
                )
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_known_similarity_exactly() {
        let x: Vec<Vector3<f64>> = trajectory().iter().map(|p| p.translation.vector).collect();
        let truth = Similarity {
            scale: 2.7,
            rotation: Rotation3::from_scaled_axis(Vector3::new(0.4, -2.0, 1.1)),
            translation: Vector3::new(-3.0, 1.5, 10.0),
        };
        let y: Vec<Vector3<f64>> = x.iter().map(|p| truth.apply(p)).collect();
        let s = umeyama(&x, &y).unwrap();
        assert!((s.scale - truth.scale).abs() < 1e-12, "{}", s.scale);
        assert!(rotation_angle_between_deg(&s.rotation, &truth.rotation) < 1e-9);
        assert!((s.translation - truth.translation).norm() < 1e-10);
        // A reflection is not a similarity: planar mirrored data keeps det R = +1.
        let mirrored: Vec<Vector3<f64>> = x.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let m = umeyama(&x, &mirrored).unwrap();
        assert!((m.rotation.matrix().determinant() - 1.0).abs() < 1e-9);
        // Degenerate input.
        assert!(umeyama(&x[..2], &y[..2]).is_none());
        assert!(umeyama(&x, &y[..10]).is_none());
        let same = vec![Vector3::new(1.0, 2.0, 3.0); 10];
        assert!(umeyama(&same, &y[..10]).is_none());
        let mut nan = x.clone();
        nan[3].x = f64::NAN;
        assert!(umeyama(&nan, &y).is_none());
    }

    #[test]
    fn ate_of_a_scaled_rotated_copy_is_zero() {
        let gt = trajectory();
        let g = Isometry3::from_parts(
            Translation3::new(4.0, -1.0, 2.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 1.2, 0.3)),
        );
        let est: Vec<Isometry3<f64>> = gt
            .iter()
            .map(|p| {
                let mut q = g * p;
                q.translation.vector *= 0.37;
                q
            })
            .collect();
        let a = ate(&est, &gt).unwrap();
        assert!(a.rmse_m < 1e-9, "{}", a.rmse_m);
        assert!((a.scale - 1.0 / 0.37).abs() < 1e-9);
        assert!(rpe_rot_deg_per_m(&est, &gt, 1.0).unwrap() < 1e-6);
        // A perturbed copy has a positive error; a constant estimate the GT spread.
        let mut noisy = est.clone();
        noisy[50].translation.vector.x += 0.37;
        assert!(ate(&noisy, &gt).unwrap().rmse_m > 0.05);
        let frozen = vec![Isometry3::identity(); gt.len()];
        assert!(ate(&frozen, &gt).unwrap().rmse_m > 1.0);
        assert!(ate(&est[..5], &gt).is_none());
    }

    #[test]
    fn rigid_ate_sees_scale_and_the_similarity_does_not() {
        let gt = trajectory();
        let g = Isometry3::from_parts(
            Translation3::new(4.0, -1.0, 2.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 1.2, -0.4)),
        );
        // A rigidly moved copy: zero either way.
        let moved: Vec<Isometry3<f64>> = gt.iter().map(|p| g * p).collect();
        assert!(ate_se3(&moved, &gt).unwrap() < 1e-9);
        assert!(ate(&moved, &gt).unwrap().rmse_m < 1e-9);
        let x: Vec<Vector3<f64>> = moved.iter().map(|p| p.translation.vector).collect();
        let y: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
        let r = rigid_alignment(&x, &y).unwrap();
        assert_eq!(r.scale, 1.0);
        let g_inv = g.inverse();
        assert!(
            rotation_angle_between_deg(&r.rotation, &g_inv.rotation.to_rotation_matrix()) < 1e-9
        );
        assert!((r.translation - g_inv.translation.vector).norm() < 1e-9);
        // A scaled copy (about the path's centroid: no shift to absorb):
        // the similarity fits it exactly, the rigid motion cannot.
        let mu = y.iter().sum::<Vector3<f64>>() / y.len() as f64;
        let scaled: Vec<Isometry3<f64>> = moved
            .iter()
            .zip(&gt)
            .map(|(m, p)| {
                let mut q = *m;
                let p_scaled = nalgebra::Point3::from(mu + (p.translation.vector - mu) * 1.5);
                q.translation.vector = (g * p_scaled).coords;
                q
            })
            .collect();
        assert!(ate(&scaled, &gt).unwrap().rmse_m < 1e-9);
        let rigid = ate_se3(&scaled, &gt).unwrap();
        // The best rigid fit of a 1.5x copy leaves a third of the spread.
        let spread =
            (y.iter().map(|p| (p - mu).norm_squared()).sum::<f64>() / y.len() as f64).sqrt();
        assert!(
            (rigid - 0.5 * spread).abs() < 1e-9 * spread.max(1.0),
            "{rigid} vs {spread}"
        );
        // A frozen estimate: the spread of the truth, rotation irrelevant.
        let frozen = vec![Isometry3::identity(); gt.len()];
        assert!((ate_se3(&frozen, &gt).unwrap() - spread).abs() < 1e-9);
        assert!(ate_se3(&moved[..5], &gt).is_none());
    }

    #[test]
    fn scale_error_is_the_median_segment_length_ratio() {
        // 36 s at 10 Hz along a wiggly path.
        let ts: Vec<u64> = (0..360).map(|i| 1_000_000_000 + i * 100_000_000).collect();
        let gt: Vec<Isometry3<f64>> = (0..360)
            .map(|i| {
                let t = i as f64 * 0.1;
                Isometry3::translation(t.sin(), 0.2 * t, (0.5 * t).cos())
            })
            .collect();
        let g = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.5, -0.2, 1.0)),
        );
        let scaled: Vec<Isometry3<f64>> = gt
            .iter()
            .map(|p| {
                let mut q = g * p;
                q.translation.vector *= 1.1;
                q
            })
            .collect();
        let e = scale_error_percent(&ts, &scaled, &gt).unwrap();
        assert!((e - 10.0).abs() < 1e-9, "{e}");
        assert!(scale_error_percent(&ts, &gt, &gt).unwrap() < 1e-12);
        // Segments 0..10, 10..20, 20..30 s scaled 0.8, 1.05, 1.3 (by the
        // step's first pose); the 5.9-s tail at 1.3 too: median of 20, 5, 30, 30.
        let factor = |t: f64| match t {
            t if t < 10.0 => 0.8,
            t if t < 20.0 => 1.05,
            _ => 1.3,
        };
        let mut piecewise = vec![gt[0]];
        for i in 1..gt.len() {
            let step = gt[i].translation.vector - gt[i - 1].translation.vector;
            let f = factor((i - 1) as f64 * 0.1);
            let prev = piecewise[i - 1].translation.vector;
            piecewise.push(Isometry3::translation(
                prev.x + f * step.x,
                prev.y + f * step.y,
                prev.z + f * step.z,
            ));
        }
        let e = scale_error_percent(&ts, &piecewise, &gt).unwrap();
        assert!((e - 25.0).abs() < 1e-9, "{e}");
        // A short tail (< 5 s) is left out: 25 s gives 20, 5 and no tail.
        let e = scale_error_percent(&ts[..250], &piecewise[..250], &gt[..250]).unwrap();
        assert!((e - 12.5).abs() < 1e-9, "{e}");
        // A hover has no usable segment.
        let still = vec![Isometry3::identity(); 50];
        assert!(scale_error_percent(&ts[..50], &still, &still).is_none());
        assert!(scale_error_percent(&ts[..1], &gt[..1], &gt[..1]).is_none());
    }

    /// A path along `gt` whose step `i -> i+1` is scaled by `factor(t_i)`.
    fn rescaled(gt: &[Isometry3<f64>], factor: impl Fn(f64) -> f64) -> Vec<Isometry3<f64>> {
        let mut out = vec![gt[0]];
        for i in 1..gt.len() {
            let step = gt[i].translation.vector - gt[i - 1].translation.vector;
            let prev = out[i - 1].translation.vector;
            let f = factor((i - 1) as f64 * 0.1);
            out.push(Isometry3::from_parts(
                Translation3::from(prev + f * step),
                gt[i].rotation,
            ));
        }
        out
    }

    #[test]
    fn scale_segments_count_an_unflagged_error_and_forgive_a_flagged_one() {
        // 40 s at 10 Hz: segments of 10 s scaled 1.0, 1.1 (unflagged), 0.7
        // (flagged in 60 % of its frames), 1.03 (flagged in 40 %).
        let ts: Vec<u64> = (0..400).map(|i| 5_000_000_000 + i * 100_000_000).collect();
        let gt: Vec<Isometry3<f64>> = (0..400)
            .map(|i| {
                let t = i as f64 * 0.1;
                Isometry3::translation(t.sin(), 0.2 * t, (0.5 * t).cos())
            })
            .collect();
        let est = rescaled(&gt, |t| match t {
            t if t < 10.0 => 1.0,
            t if t < 20.0 => 1.1,
            t if t < 30.0 => 0.7,
            _ => 1.03,
        });
        let flagged: Vec<bool> = (0..400)
            .map(|i| matches!(i, 200..=259 | 300..=339))
            .collect();
        let s = scale_segments(&ts, &est, &gt, &flagged).unwrap();
        assert_eq!(
            s,
            ScaleSegments {
                count: 4,
                within_5_percent: 2,
                flagged: 1,
                unflagged_outside_5_percent: 1,
            }
        );
        // Flagging the 10 % segment's majority forgives it; exactly half does not.
        let mut f2 = flagged.clone();
        f2[100..151].iter_mut().for_each(|f| *f = true);
        let s2 = scale_segments(&ts, &est, &gt, &f2).unwrap();
        assert_eq!((s2.flagged, s2.unflagged_outside_5_percent), (2, 0));
        let mut f3 = flagged.clone();
        f3[100..150].iter_mut().for_each(|f| *f = true);
        let s3 = scale_segments(&ts, &est, &gt, &f3).unwrap();
        assert_eq!((s3.flagged, s3.unflagged_outside_5_percent), (1, 1));
        // The median error agrees with the same segments: 0, 10, 30, 3 -> 6.5.
        let e = scale_error_percent(&ts, &est, &gt).unwrap();
        assert!((e - 6.5).abs() < 1e-9, "{e}");
        // Mismatched flags, or nothing usable.
        assert!(scale_segments(&ts, &est, &gt, &flagged[..10]).is_none());
        let still = vec![Isometry3::identity(); 50];
        assert!(scale_segments(&ts[..50], &still, &still, &flagged[..50]).is_none());
    }

    #[test]
    fn nees_is_one_for_errors_drawn_from_the_covariance() {
        use rand::SeedableRng;
        use rand_chacha::ChaCha8Rng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 20_000;
        let a = Matrix3::new(0.02, 0.0, 0.0, 0.01, 0.05, 0.0, -0.02, 0.01, 0.01);
        let cov = a * a.transpose();
        let gt: Vec<Isometry3<f64>> = (0..n)
            .map(|i| Isometry3::translation(i as f64 * 0.01, 1.0, -2.0))
            .collect();
        let est: Vec<Isometry3<f64>> = gt
            .iter()
            .map(|g| {
                let z = Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng));
                Isometry3::from_parts(Translation3::from(g.translation.vector + a * z), g.rotation)
            })
            .collect();
        let covs = vec![cov; n];
        let r = nees_position(&est, &covs, &gt, &[]).unwrap();
        assert_eq!(r.frames, n);
        assert!((r.mean - 1.0).abs() < 0.03, "{r:?}");
        assert!((r.within_95 - 0.95).abs() < 0.01, "{r:?}");
        assert_eq!((r.unflagged_frames, r.unflagged_mean), (n, r.mean));
        // The unflagged figure leaves the flagged frames out: flag the
        // second half and make its error 10x, the unflagged mean stays 1.
        let mut est2 = est.clone();
        for (e, g) in est2[n / 2..].iter_mut().zip(&gt[n / 2..]) {
            let d = e.translation.vector - g.translation.vector;
            e.translation.vector = g.translation.vector + 10.0 * d;
        }
        let flags: Vec<bool> = (0..n).map(|i| i >= n / 2).collect();
        let r2 = nees_position(&est2, &covs, &gt, &flags).unwrap();
        assert_eq!(r2.unflagged_frames, n / 2);
        assert!((r2.unflagged_mean - 1.0).abs() < 0.05, "{r2:?}");
        assert!(r2.mean > 40.0, "{r2:?}");
        assert!(nees_position(&est, &covs, &gt, &flags[..5]).is_none());
        // A covariance 9x too small in variance: NEES 9, few frames inside.
        let small = vec![cov / 9.0; n];
        let r = nees_position(&est, &small, &gt, &[]).unwrap();
        assert!((r.mean - 9.0).abs() < 0.3, "{r:?}");
        assert!(r.within_95 < 0.4, "{r:?}");
        // 100x too large: useless, NEES 0.01.
        let big = vec![cov * 100.0; n];
        assert!((nees_position(&est, &big, &gt, &[]).unwrap().mean - 0.01).abs() < 1e-3);
        // A singular covariance (the anchor pose) is left out.
        let mut mixed = covs.clone();
        mixed[0] = Matrix3::zeros();
        assert_eq!(nees_position(&est, &mixed, &gt, &[]).unwrap().frames, n - 1);
        let none = vec![Matrix3::zeros(); 3];
        assert!(nees_position(&est[..3], &none, &gt[..3], &[]).is_none());
        assert!(nees_position(&est[..3], &covs[..2], &gt[..3], &[]).is_none());
        // A known value: e = (1, 2, 0), P = diag(1, 4, 9) -> 1 + 1 = 2.
        let v = nees3(
            &Vector3::new(1.0, 2.0, 0.0),
            &Matrix3::from_diagonal(&Vector3::new(1.0, 4.0, 9.0)),
        );
        assert!((v.unwrap() - 2.0).abs() < 1e-12);
    }

    #[test]
    fn path_length_and_rpe_rotation() {
        let line: Vec<Isometry3<f64>> = (0..11)
            .map(|i| Isometry3::translation(0.0, 0.0, i as f64 * 0.5))
            .collect();
        assert!((path_length(&line) - 5.0).abs() < 1e-12);
        // 1 degree of extra yaw per metre in the estimate.
        let est: Vec<Isometry3<f64>> = line
            .iter()
            .map(|p| {
                let d = p.translation.vector.z;
                Isometry3::from_parts(
                    p.translation,
                    UnitQuaternion::from_scaled_axis(Vector3::y() * d.to_radians()),
                )
            })
            .collect();
        let r = rpe_rot_deg_per_m(&est, &line, 1.0).unwrap();
        assert!((r - 1.0).abs() < 1e-9, "{r}");
        assert!(rpe_rot_deg_per_m(&est, &line, 100.0).is_none());
    }

    #[test]
    fn tum_lines() {
        let mut w = TumWriter::new(Vec::new());
        let p = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 0.5),
            UnitQuaternion::identity(),
        );
        w.write(12_000_000_123, &p).unwrap();
        let text = String::from_utf8(w.into_inner()).unwrap();
        assert_eq!(
            text,
            "12.000000123 1.000000000 -2.000000000 0.500000000 0.000000000 0.000000000 0.000000000 1.000000000\n"
        );
    }
}
