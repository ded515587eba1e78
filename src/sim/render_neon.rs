//! The renderer's ray stage with NEON intrinsics (aarch64, where NEON is
//! baseline: no run-time check).
//!
//! Eight pixels are two `float32x4_t` halves. The operations are those of
//! the portable lane code (`render::PortableRays`) in the same order: no
//! fused multiply-add, a true division for the reciprocal, comparisons and
//! bit selects instead of `vminq` (whose NaN and signed-zero rules differ),
//! so the images are the same bytes as on every other CPU
//! (`render`'s `dispatched_and_portable_paths_render_the_same_bytes`, and
//! the test below on the ray stage alone).

use core::arch::aarch64::{
    float32x4_t, uint32x4_t, vabsq_f32, vaddq_f32, vandq_u32, vbicq_u32, vbslq_f32, vcgtq_f32,
    vcltq_f32, vdivq_f32, vdupq_n_f32, vdupq_n_u32, vld1q_f32, vmulq_f32, vmvnq_u32, vorrq_u32,
    vst1q_f32, vst1q_u32,
};

use super::render::{RayLanes, RayStage, SubPose, MAX_OBLIQUITY};
use super::texture::SAMPLE_LANES as LANES;

/// Half of the lanes per NEON register.
const H: usize = 4;
const _: () = assert!(LANES == 2 * H);

/// The ray stage of the renderer with NEON intrinsics.
pub(super) struct NeonRays;

impl RayStage for NeonRays {
    #[inline(always)]
    fn rays(sp: &SubPose, half: &[f32; 3], b: &[[f32; LANES]; 4]) -> RayLanes {
        let mut out = RayLanes {
            face: [0; LANES],
            u: [0.0; LANES],
            v: [0.0; LANES],
            du: [0.0; LANES],
            dv: [0.0; LANES],
            minor: [0.0; LANES],
            major: [0.0; LANES],
        };
        for k in [0, H] {
            rays4(sp, half, b, k, &mut out);
        }
        out
    }
}

/// Four lanes of `b` starting at lane `k` into the same lanes of `out`.
#[inline(always)]
fn rays4(sp: &SubPose, h: &[f32; 3], b: &[[f32; LANES]; 4], k: usize, out: &mut RayLanes) {
    // SAFETY: NEON is part of the aarch64 base ISA (every CPU this target
    // runs on has it), the only requirement of the intrinsics; the loads and
    // stores are of four lanes inside fixed-size arrays (`lane` above each).
    unsafe {
        let (r, o) = (&sp.r, &sp.o);
        let ld = |a: &[f32; LANES]| -> float32x4_t {
            let lane: &[f32; H] = a[k..k + H].try_into().expect("four lanes");
            vld1q_f32(lane.as_ptr())
        };
        let (bx, by, bz, dth) = (ld(&b[0]), ld(&b[1]), ld(&b[2]), ld(&b[3]));
        let s = vdupq_n_f32;
        let (add, mul) = (vaddq_f32, vmulq_f32);
        let rot = |i: usize| {
            add(
                add(mul(s(r[i]), bx), mul(s(r[i + 1]), by)),
                mul(s(r[i + 2]), bz),
            )
        };
        let (dx, dy, dz) = (rot(0), rot(3), rot(6));
        let (ax, ay, az) = (vabsq_f32(dx), vabsq_f32(dy), vabsq_f32(dz));
        let zero = s(0.0);
        // Distance to the plane ahead along each axis (>= 0 from inside).
        let (px_, py_, pz_) = (
            vcgtq_f32(dx, zero),
            vcgtq_f32(dy, zero),
            vcgtq_f32(dz, zero),
        );
        let ahead = |m: uint32x4_t, a: usize| vbslq_f32(m, s(h[a] - o[a]), s(h[a] + o[a]));
        let (nx, ny, nz) = (ahead(px_, 0), ahead(py_, 1), ahead(pz_, 2));
        // Exit axis: smallest n_a / |d_a|, compared without dividing.
        let y_first = vcltq_f32(mul(ny, ax), mul(nx, ay));
        let n1 = vbslq_f32(y_first, ny, nx);
        let a1 = vbslq_f32(y_first, ay, ax);
        let z_first = vcltq_f32(mul(nz, a1), mul(n1, az));
        let ns = vbslq_f32(z_first, nz, n1);
        let inv = vdivq_f32(s(1.0), vbslq_f32(z_first, az, a1));
        let t = mul(ns, inv);
        let (px, py, pz) = (
            add(s(o[0]), mul(t, dx)),
            add(s(o[1]), mul(t, dy)),
            add(s(o[2]), mul(t, dz)),
        );
        // Surface axes: x faces (z, y), y faces (x, z), z faces (x, y).
        let x_face = vmvnq_u32(vorrq_u32(y_first, z_first));
        let y_face = vbicq_u32(y_first, z_first);
        let positive = vorrq_u32(
            vorrq_u32(vandq_u32(x_face, px_), vandq_u32(y_face, py_)),
            vandq_u32(z_first, pz_),
        );
        // face = 2 axis + positive
        let face = vorrq_u32(
            vorrq_u32(
                vandq_u32(y_face, vdupq_n_u32(2)),
                vandq_u32(z_first, vdupq_n_u32(4)),
            ),
            vandq_u32(positive, vdupq_n_u32(1)),
        );
        let u = vbslq_f32(x_face, add(pz, s(h[2])), add(px, s(h[0])));
        let v = vbslq_f32(y_face, add(pz, s(h[2])), add(py, s(h[1])));
        let du = vbslq_f32(x_face, dz, dx);
        let dv = vbslq_f32(y_face, dz, dy);
        let minor = mul(t, dth);
        // `min` as the portable code has it: `cap < inv ? cap : inv` (NaN stays).
        let cap = s(MAX_OBLIQUITY);
        let major = mul(minor, vbslq_f32(vcltq_f32(cap, inv), cap, inv));
        let st = |dst: &mut [f32; LANES], x: float32x4_t| {
            let lane: &mut [f32; H] = (&mut dst[k..k + H]).try_into().expect("four lanes");
            vst1q_f32(lane.as_mut_ptr(), x)
        };
        st(&mut out.u, u);
        st(&mut out.v, v);
        st(&mut out.du, du);
        st(&mut out.dv, dv);
        st(&mut out.minor, minor);
        st(&mut out.major, major);
        let lane: &mut [u32; H] = (&mut out.face[k..k + H]).try_into().expect("four lanes");
        vst1q_u32(lane.as_mut_ptr(), face)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::render::PortableRays;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn bits(r: &RayLanes) -> Vec<u32> {
        let f = [r.u, r.v, r.du, r.dv, r.minor, r.major];
        r.face
            .iter()
            .copied()
            .chain(f.iter().flatten().map(|x| x.to_bits()))
            .collect()
    }

    #[test]
    fn neon_rays_are_the_bits_of_the_portable_ones() {
        // Random poses inside a box and random bearings, plus the edge cases
        // of the selects: axis-aligned rays (zero components, ties), a
        // camera on a wall, and non-finite input.
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        let half = [4.0f32, 1.5, 1.25];
        let mut checked = 0;
        for trial in 0..2000 {
            let a = rng.gen_range(-3.2f32..3.2);
            let (c, s) = (a.cos(), a.sin());
            let mut sp = SubPose {
                r: [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0],
                o: std::array::from_fn(|i| rng.gen_range(-half[i]..half[i])),
                inside: true,
            };
            if trial % 50 == 0 {
                sp.o[0] = half[0];
            }
            let mut b = [[0f32; LANES]; 4];
            for j in 0..LANES {
                let mut d: [f32; 3] = std::array::from_fn(|_| rng.gen_range(-1.0f32..1.0));
                match (trial + j) % 11 {
                    0 => d = [1.0, 0.0, 0.0],
                    1 => d = [0.0, -1.0, 0.0],
                    2 => d = [0.0, 0.0, 0.0],
                    3 => d = [0.5, 0.5, 0.5],
                    4 if trial % 7 == 0 => d[1] = f32::NAN,
                    _ => {}
                }
                b[0][j] = d[0];
                b[1][j] = d[1];
                b[2][j] = d[2];
                b[3][j] = rng.gen_range(1e-4f32..1e-2);
            }
            let want = PortableRays::rays(&sp, &half, &b);
            let got = NeonRays::rays(&sp, &half, &b);
            assert_eq!(bits(&got), bits(&want), "trial {trial}");
            checked += 1;
        }
        assert_eq!(checked, 2000);
    }
}
