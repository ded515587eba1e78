//! Generalized correspondences: the type the multi-camera solvers take
//! (17-point RANSAC, generalized refinement, its re-classification).
//!
//! Correspondence `i` is the bearing pair `b_1[i] <-> b_2[i]` (rig frame)
//! seen by camera `cam_idx[i]` in both frame sets; `centres[k]` is camera
//! `k`'s centre in the rig frame (metres). [`RayPairs::new`] checks the
//! lengths once, so the functions that take a `RayPairs` need not; camera
//! indices out of range and non-finite centres are not an error here but
//! per-correspondence data that each solver skips ([`RayPairs::centre`]).

use nalgebra::Vector3;

use crate::geometry::EstimateError;

/// Borrowed generalized correspondences (module doc).
#[derive(Debug, Clone, Copy)]
pub struct RayPairs<'a> {
    b_1: &'a [Vector3<f64>],
    b_2: &'a [Vector3<f64>],
    cam_idx: &'a [u8],
    centres: &'a [Vector3<f64>],
}

impl<'a> RayPairs<'a> {
    /// Errors: `LengthMismatch` when `b_2` or `cam_idx` differ in length
    /// from `b_1` (`len_2` is the offending slice's length).
    pub fn new(
        b_1: &'a [Vector3<f64>],
        b_2: &'a [Vector3<f64>],
        cam_idx: &'a [u8],
        centres: &'a [Vector3<f64>],
    ) -> Result<Self, EstimateError> {
        for len_2 in [b_2.len(), cam_idx.len()] {
            if len_2 != b_1.len() {
                return Err(EstimateError::LengthMismatch {
                    len_1: b_1.len(),
                    len_2,
                });
            }
        }
        Ok(Self {
            b_1,
            b_2,
            cam_idx,
            centres,
        })
    }

    pub fn len(&self) -> usize {
        self.b_1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.b_1.is_empty()
    }

    pub fn b_1(&self) -> &'a [Vector3<f64>] {
        self.b_1
    }

    pub fn b_2(&self) -> &'a [Vector3<f64>] {
        self.b_2
    }

    pub fn cam_idx(&self) -> &'a [u8] {
        self.cam_idx
    }

    /// Camera centres, indexed by camera.
    pub fn centres(&self) -> &'a [Vector3<f64>] {
        self.centres
    }

    /// The centre of correspondence `i`'s camera; `None` when `i` or its
    /// camera index is out of range or the centre is not finite (skip it).
    #[inline]
    pub fn centre(&self, i: usize) -> Option<Vector3<f64>> {
        let c = self.centres.get(usize::from(*self.cam_idx.get(i)?))?;
        c.iter().all(|v| v.is_finite()).then_some(*c)
    }
}

/// Owned, reusable storage of generalized correspondences (a solver's
/// compacted copy of the valid ones); [`RayPairsBuf::view`] borrows it as
/// [`RayPairs`]. The lengths agree by construction.
#[derive(Debug, Clone, Default)]
pub struct RayPairsBuf {
    b_1: Vec<Vector3<f64>>,
    b_2: Vec<Vector3<f64>>,
    cam_idx: Vec<u8>,
    centres: Vec<Vector3<f64>>,
}

impl RayPairsBuf {
    /// Empties the correspondences (keeping the capacity) and sets the
    /// camera centres.
    pub fn reset(&mut self, centres: &[Vector3<f64>]) {
        self.b_1.clear();
        self.b_2.clear();
        self.cam_idx.clear();
        self.centres.clear();
        self.centres.extend_from_slice(centres);
    }

    pub fn push(&mut self, b_1: Vector3<f64>, b_2: Vector3<f64>, cam: u8) {
        self.b_1.push(b_1);
        self.b_2.push(b_2);
        self.cam_idx.push(cam);
    }

    pub fn len(&self) -> usize {
        self.b_1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.b_1.is_empty()
    }

    pub fn view(&self) -> RayPairs<'_> {
        RayPairs {
            b_1: &self.b_1,
            b_2: &self.b_2,
            cam_idx: &self.cam_idx,
            centres: &self.centres,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_are_checked_once_and_bad_cameras_are_skipped() {
        let b = [Vector3::z(); 4];
        let cam = [0u8, 1, 2, 0];
        let centres = [
            Vector3::zeros(),
            Vector3::new(f64::NAN, 0.0, 0.0),
            Vector3::x(),
        ];
        assert_eq!(
            RayPairs::new(&b, &b[..3], &cam, &centres).unwrap_err(),
            EstimateError::LengthMismatch { len_1: 4, len_2: 3 }
        );
        assert_eq!(
            RayPairs::new(&b, &b, &cam[..2], &centres).unwrap_err(),
            EstimateError::LengthMismatch { len_1: 4, len_2: 2 }
        );
        let rays = RayPairs::new(&b, &b, &cam, &centres[..2]).unwrap();
        assert_eq!(rays.len(), 4);
        assert_eq!(rays.centre(0), Some(Vector3::zeros()));
        assert_eq!(rays.centre(1), None, "non-finite centre");
        assert_eq!(rays.centre(2), None, "camera out of range");
        assert_eq!(rays.centre(9), None, "correspondence out of range");
        let mut buf = RayPairsBuf::default();
        buf.reset(&centres);
        buf.push(b[0], b[1], 2);
        assert_eq!(buf.view().centre(0), Some(Vector3::x()));
        assert_eq!(buf.view().len(), 1);
    }
}
