//! The robust loss of every least-squares refinement in `geometry` (the
//! central and generalized relative-pose refinements on angles in radians,
//! the bundle adjustment on reprojection errors in pixels).
//!
//! # Maths
//! The loss acts on the squared error `s = |r|^2` of one correspondence or
//! observation; [`RobustLoss::evaluate`] returns `(rho(s), rho'(s))`. The
//! refinements are iteratively reweighted Gauss-Newton: the normal
//! equations use the weight `rho'(s)` (`H = sum rho' J^T J`,
//! `g = sum rho' J^T r`) and the Levenberg-Marquardt engine (`lm`) compares
//! robust costs `sum rho(s)`. With the scale `k` (same unit as `r`):
//! - trivial: `rho(s) = s`, `rho' = 1` (least squares);
//! - Huber: `rho(s) = s` for `s <= k^2`, else `2 k sqrt(s) - k^2`
//!   (`rho' = k / sqrt(s)`): quadratic near zero, linear beyond `k`;
//! - Cauchy: `rho(s) = k^2 ln(1 + s / k^2)`, `rho' = 1 / (1 + s / k^2)`.

/// Robust loss with its scale (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum RobustLoss {
    /// `rho(s) = s` (least squares).
    #[default]
    Trivial,
    /// `rho(s) = s` for `s <= k^2`, else `2 k sqrt(s) - k^2`.
    Huber { scale: f64 },
    /// `rho(s) = k^2 ln(1 + s / k^2)`.
    Cauchy { scale: f64 },
}

impl RobustLoss {
    /// `(rho(s), rho'(s))` of a squared error `s`.
    #[inline]
    pub fn evaluate(&self, s: f64) -> (f64, f64) {
        match *self {
            RobustLoss::Trivial => (s, 1.0),
            RobustLoss::Huber { scale } => {
                let k2 = scale * scale;
                if s <= k2 {
                    (s, 1.0)
                } else {
                    let r = s.sqrt();
                    (2.0 * scale * r - k2, scale / r)
                }
            }
            RobustLoss::Cauchy { scale } => {
                let k2 = scale * scale;
                let u = s / k2;
                (k2 * u.ln_1p(), 1.0 / (1.0 + u))
            }
        }
    }

    /// The scale (if any) is positive and finite.
    pub fn is_valid(&self) -> bool {
        match *self {
            RobustLoss::Trivial => true,
            RobustLoss::Huber { scale } | RobustLoss::Cauchy { scale } => {
                scale.is_finite() && scale > 0.0
            }
        }
    }
}

/// The shape of a robust loss without its scale, as configured
/// (`[estimator.ba] loss = "huber" | "cauchy"`; the scale is a key of its
/// own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    #[default]
    Huber,
    Cauchy,
}

impl LossKind {
    /// The loss of this shape with scale `scale`.
    pub fn with_scale(self, scale: f64) -> RobustLoss {
        match self {
            LossKind::Huber => RobustLoss::Huber { scale },
            LossKind::Cauchy => RobustLoss::Cauchy { scale },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `rho'` is the derivative of `rho` (central differences), `rho` is
    /// continuous at the Huber corner, and the scale check rejects bad
    /// scales.
    #[test]
    fn weight_is_the_derivative_and_scales_are_checked() {
        let k = 0.7;
        for loss in [
            RobustLoss::Trivial,
            LossKind::Huber.with_scale(k),
            LossKind::Cauchy.with_scale(k),
        ] {
            assert!(loss.is_valid());
            for s in [0.01, 0.3, 0.48, 0.5, 2.0, 30.0] {
                let h = 1e-6 * s;
                let num = (loss.evaluate(s + h).0 - loss.evaluate(s - h).0) / (2.0 * h);
                let (rho, w) = loss.evaluate(s);
                assert!((num - w).abs() < 1e-6, "{loss:?} s={s}: {num} vs {w}");
                assert!(
                    rho <= s + 1e-15,
                    "{loss:?}: robust cost above least squares"
                );
            }
        }
        let huber = LossKind::Huber.with_scale(k);
        let corner = k * k;
        assert!((huber.evaluate(corner * (1.0 + 1e-12)).0 - corner).abs() < 1e-9);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(!LossKind::Huber.with_scale(bad).is_valid());
            assert!(!LossKind::Cauchy.with_scale(bad).is_valid());
        }
    }
}
