//! Synthetic test images with exact ground truth for the front end.
//!
//! [`BlobTexture`] is a sum of isotropic Gaussian blobs at several scales (fine 2 px detail up
//! to 32 px shading), `I(u) = 128 + sum_i a_i exp(-|u - c_i|^2 / (2 s_i^2))`, evaluated
//! analytically at every pixel centre. An image of the texture seen through a motion is rendered
//! by evaluating `I(M^-1(x))` at each pixel `x`, so a point `p` of the first image is exactly at
//! `M(p)` in the second: the ground truth needs no interpolation. [`RigidMotion`] is such an `M`
//! (rotation about a centre followed by a translation); [`checkerboard`] gives known corners.
//!
//! Deterministic from a seed (a SplitMix64 generator, so the module needs no `rand`).

use super::GrayImage;

/// SplitMix64: a tiny deterministic generator for test textures.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

/// A rigid image motion `M(p) = c + R(angle) (p - c) + t` (pixel coordinates, y down, so a
/// positive angle turns clockwise on screen).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidMotion {
    /// Rotation angle in radians.
    pub angle_rad: f64,
    /// Centre of rotation in pixels.
    pub center: [f64; 2],
    /// Translation in pixels, applied after the rotation.
    pub translation: [f64; 2],
}

impl RigidMotion {
    /// A pure translation.
    pub fn translation(tx: f64, ty: f64) -> Self {
        Self {
            angle_rad: 0.0,
            center: [0.0, 0.0],
            translation: [tx, ty],
        }
    }

    /// Where point `p` of the first image lands in the second.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle_rad.sin_cos();
        let d = [p[0] - self.center[0], p[1] - self.center[1]];
        [
            self.center[0] + c * d[0] - s * d[1] + self.translation[0],
            self.center[1] + s * d[0] + c * d[1] + self.translation[1],
        ]
    }

    /// The inverse map: which point of the first image lands on `q`.
    pub fn inverse(&self, q: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle_rad.sin_cos();
        let d = [
            q[0] - self.translation[0] - self.center[0],
            q[1] - self.translation[1] - self.center[1],
        ];
        [
            self.center[0] + c * d[0] + s * d[1],
            self.center[1] - s * d[0] + c * d[1],
        ]
    }
}

#[derive(Clone, Copy, Debug)]
struct Blob {
    cx: f64,
    cy: f64,
    inv_two_sigma2: f64,
    radius2: f64,
    amplitude: f64,
}

/// A band-limited random texture: Gaussian blobs at several scales, evaluated analytically.
#[derive(Clone, Debug)]
pub struct BlobTexture {
    blobs: Vec<Blob>,
    origin: [f64; 2],
    cell: f64,
    cols: usize,
    rows: usize,
    cell_start: Vec<u32>,
    cell_blobs: Vec<u32>,
}

impl BlobTexture {
    /// Blob scales (standard deviations in pixels) used by [`BlobTexture::new`].
    pub const SIGMAS: [f64; 6] = [2.0, 3.5, 6.0, 10.0, 18.0, 32.0];

    /// A texture covering `[-margin, width + margin] x [-margin, height + margin]`, with one blob
    /// per `(4 sigma)^2` at every scale of [`BlobTexture::SIGMAS`] and amplitudes uniform in
    /// `+-50` grey levels.
    pub fn new(seed: u64, width: usize, height: usize, margin: f64) -> Self {
        Self::with_scales(seed, width, height, margin, &Self::SIGMAS, 50.0)
    }

    /// Like [`BlobTexture::new`] with chosen scales and amplitude.
    pub fn with_scales(
        seed: u64,
        width: usize,
        height: usize,
        margin: f64,
        sigmas: &[f64],
        amplitude: f64,
    ) -> Self {
        let mut rng = SplitMix64::new(seed);
        let x0 = -margin;
        let y0 = -margin;
        let w = width as f64 + 2.0 * margin;
        let h = height as f64 + 2.0 * margin;
        let mut blobs = Vec::new();
        for &sigma in sigmas {
            let sigma = sigma.max(0.3);
            let count = ((w * h) / (16.0 * sigma * sigma)).ceil() as usize;
            for _ in 0..count {
                let r = 3.5 * sigma;
                blobs.push(Blob {
                    cx: rng.range(x0 - r, x0 + w + r),
                    cy: rng.range(y0 - r, y0 + h + r),
                    inv_two_sigma2: 1.0 / (2.0 * sigma * sigma),
                    radius2: r * r,
                    amplitude: rng.range(-amplitude, amplitude),
                });
            }
        }
        // Spatial hash: every blob is listed in each cell its support square touches.
        let cell = 16.0;
        let cols = (w / cell).ceil() as usize + 1;
        let rows = (h / cell).ceil() as usize + 1;
        let cell_range = |b: &Blob| {
            let r = b.radius2.sqrt();
            let lo = |v: f64, o: f64| (((v - r - o) / cell).floor().max(0.0)) as usize;
            let hi = |v: f64, o: f64, n: usize| {
                ((((v + r - o) / cell).floor()).max(-1.0) as isize).min(n as isize - 1)
            };
            (
                lo(b.cx, x0),
                hi(b.cx, x0, cols),
                lo(b.cy, y0),
                hi(b.cy, y0, rows),
            )
        };
        let mut counts = vec![0u32; cols * rows + 1];
        for b in &blobs {
            let (cx0, cx1, cy0, cy1) = cell_range(b);
            for cy in cy0 as isize..=cy1 {
                for cx in cx0 as isize..=cx1 {
                    counts[cy as usize * cols + cx as usize + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut cell_blobs = vec![0u32; counts[cols * rows] as usize];
        for (i, b) in blobs.iter().enumerate() {
            let (cx0, cx1, cy0, cy1) = cell_range(b);
            for cy in cy0 as isize..=cy1 {
                for cx in cx0 as isize..=cx1 {
                    let c = cy as usize * cols + cx as usize;
                    cell_blobs[fill[c] as usize] = i as u32;
                    fill[c] += 1;
                }
            }
        }
        Self {
            blobs,
            origin: [x0, y0],
            cell,
            cols,
            rows,
            cell_start: counts,
            cell_blobs,
        }
    }

    /// The texture's grey value at the real point `(u, v)` (unclamped).
    pub fn value(&self, u: f64, v: f64) -> f64 {
        let cx = ((u - self.origin[0]) / self.cell).floor();
        let cy = ((v - self.origin[1]) / self.cell).floor();
        if !(cx >= 0.0 && cy >= 0.0 && (cx as usize) < self.cols && (cy as usize) < self.rows) {
            return 128.0;
        }
        let c = cy as usize * self.cols + cx as usize;
        let (a, b) = (self.cell_start[c] as usize, self.cell_start[c + 1] as usize);
        let mut sum = 128.0;
        for &i in &self.cell_blobs[a..b] {
            let blob = &self.blobs[i as usize];
            let d2 = (u - blob.cx).powi(2) + (v - blob.cy).powi(2);
            if d2 < blob.radius2 {
                sum += blob.amplitude * (-d2 * blob.inv_two_sigma2).exp();
            }
        }
        sum
    }

    /// Renders `width x height`, pixel `x` showing the texture at `inverse_map(x)`, rounded to u8.
    pub fn render(
        &self,
        width: usize,
        height: usize,
        inverse_map: impl Fn([f64; 2]) -> [f64; 2],
    ) -> GrayImage {
        GrayImage::from_fn(width, height, |x, y| {
            let [u, v] = inverse_map([x as f64, y as f64]);
            self.value(u, v).round().clamp(0.0, 255.0) as u8
        })
    }

    /// The pair (first image, second image seen through `motion`).
    pub fn render_pair(
        &self,
        width: usize,
        height: usize,
        motion: &RigidMotion,
    ) -> (GrayImage, GrayImage) {
        (
            self.render(width, height, |p| p),
            self.render(width, height, |q| motion.inverse(q)),
        )
    }
}

/// A checkerboard of `square`-pixel squares starting dark at the origin; its inner corners are at
/// `(i * square - 0.5, j * square - 0.5)`.
pub fn checkerboard(width: usize, height: usize, square: usize, dark: u8, light: u8) -> GrayImage {
    let s = square.max(1);
    GrayImage::from_fn(width, height, |x, y| {
        if (x / s + y / s).is_multiple_of(2) {
            dark
        } else {
            light
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_inverse_round_trips() {
        let m = RigidMotion {
            angle_rad: 0.05,
            center: [320.0, 240.0],
            translation: [3.25, -7.5],
        };
        let p = [100.0, 37.0];
        let q = m.apply(p);
        let back = m.inverse(q);
        assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
        assert!((q[0] - p[0]).abs() > 1.0);
    }

    #[test]
    fn texture_is_textured_and_shift_exact() {
        let tex = BlobTexture::new(7, 64, 48, 20.0);
        let (a, b) = tex.render_pair(64, 48, &RigidMotion::translation(3.0, 2.0));
        // Integer shift: b(x + 3, y + 2) == a(x, y) exactly.
        for y in 0..40 {
            for x in 0..60 {
                assert_eq!(a.get(x, y), b.get(x + 3, y + 2));
            }
        }
        let mean = a.data().iter().map(|&v| v as f64).sum::<f64>() / a.data().len() as f64;
        let var = a
            .data()
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / a.data().len() as f64;
        assert!(var.sqrt() > 15.0, "texture contrast {}", var.sqrt());
    }
}
