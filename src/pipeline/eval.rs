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

// `!(a > b)` is deliberate throughout: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3};

use super::{PoseEstimate, PoseSink, SinkError};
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
        return None;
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
    let scale = (d[0] + d[1] + sign * d[2]) / var_x;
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

/// A pose sink writing a TUM file (every published pose, lost ones too:
/// they repeat the held pose).
#[derive(Debug)]
pub struct TumFileSink {
    writer: TumWriter<BufWriter<File>>,
}

impl TumFileSink {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Ok(Self {
            writer: TumWriter::new(BufWriter::new(File::create(path)?)),
        })
    }
}

impl PoseSink for TumFileSink {
    fn publish(&mut self, pose: &PoseEstimate) -> Result<(), SinkError> {
        Ok(self.writer.write(pose.timestamp_ns, &pose.t_world_rig)?)
    }

    fn finish(&mut self) -> Result<(), SinkError> {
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
