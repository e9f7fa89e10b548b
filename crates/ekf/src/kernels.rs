//! The covariance kernels: the Joseph-form update and the block propagation Φ P Φᵀ, in
//! place, allocation-free, exactly symmetric results.
//!
//! Contract: the portable kernels and the AVX2 + FMA variants (feature `std`, chosen at run
//! time on x86-64) give bit-identical results: Rust never fuses a multiply and an add on
//! its own, so both do the same operations in the same order.

use nalgebra::{Matrix3, SMatrix};

use crate::state::idx::{ACCEL_BIAS, ATT, GYRO_BIAS, POS, VEL};
use crate::Mat15;

/// The Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, for any gain K, from G = P Hᵀ and
/// S = H P Hᵀ + R: expanded, it is P − K Gᵀ − G Kᵀ + K S Kᵀ = P − K Gᵀ + (K S − G) Kᵀ.
/// Two rank-M updates of P instead of three dense 15×15 products; the upper triangle is
/// mirrored so the result is exactly symmetric.
/// In place: element (i, j) needs only P[i, j] besides K, G, S.
pub fn joseph<const M: usize>(
    p: &mut Mat15,
    k: &SMatrix<f64, 15, M>,
    g: &SMatrix<f64, 15, M>,
    s: &SMatrix<f64, M, M>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::joseph(p, k, g, s) };
        return;
    }
    joseph_kernel(p, k, g, s);
}

/// The body of [`joseph`], inlined into each instruction-set variant.
#[inline(always)]
fn joseph_kernel<const M: usize>(
    p: &mut Mat15,
    k: &SMatrix<f64, 15, M>,
    g: &SMatrix<f64, 15, M>,
    s: &SMatrix<f64, M, M>,
) {
    // W = K S − G: zero for the optimal gain up to rounding, kept so the form holds for any K.
    let w = k * s - g;
    // The upper triangle, column j from row 0 down to the diagonal rounded up to whole
    // 4-row blocks (141 of 225 elements): fixed lengths vectorise, where the triangle's exact
    // ragged columns measured slower than whole ones. What falls below the diagonal is
    // overwritten by the mirror.
    let (ks, gs, ws) = (k.as_slice(), g.as_slice(), w.as_slice());
    for (j, col) in p.as_mut_slice().chunks_exact_mut(15).enumerate() {
        match j {
            0..=3 => joseph_column::<4, M>(col, j, ws, ks, gs),
            4..=7 => joseph_column::<8, M>(col, j, ws, ks, gs),
            8..=11 => joseph_column::<12, M>(col, j, ws, ks, gs),
            _ => joseph_column::<15, M>(col, j, ws, ks, gs),
        }
    }
    mirror_upper(p);
}

/// Rows 0..N of column j of the Joseph update: P[i, j] += Σ_m W[i, m] K[j, m] − K[i, m] G[j, m]
/// (the sum in the order m = 0, 1, …), from the column-major slices of W, K and G.
#[inline(always)]
fn joseph_column<const N: usize, const M: usize>(
    col: &mut [f64],
    j: usize,
    ws: &[f64],
    ks: &[f64],
    gs: &[f64],
) {
    let col = &mut col[..N];
    for ((wm, km), gm) in ws
        .chunks_exact(15)
        .zip(ks.chunks_exact(15))
        .zip(gs.chunks_exact(15))
    {
        let (kj, gj) = (km[j], gm[j]);
        for ((c, wi), ki) in col.iter_mut().zip(&wm[..N]).zip(&km[..N]) {
            *c += wi * kj - ki * gj;
        }
    }
}

/// Copies the upper triangle of `p` onto the lower: exactly symmetric afterwards.
pub(crate) fn mirror_upper(p: &mut Mat15) {
    mirror_upper_block::<15>(p);
}

/// Copies the upper triangle of `p`'s leading N × N block onto its lower triangle.
#[inline]
pub(crate) fn mirror_upper_block<const N: usize>(p: &mut Mat15) {
    for j in 1..N {
        for i in 0..j {
            p[(j, i)] = p[(i, j)];
        }
    }
}

/// Φ P Φᵀ for Φ = I + F·dt with the error-state F of this filter:
/// F[θ,θ] = −`w_skew` (−[ω]× to first order; any 3×3, see [`crate::attitude_rate_matrix`]), F[θ,b_g] = −I, F[p,v] = I, F[v,θ] = `v_th` (−R[a]×), F[v,b_a] = `v_ba` (−R).
/// Only the blocks F touches are computed: first the rows θ, p, v of A = Φ P (column by
/// column), then the upper 3×3 blocks of (θ, p, v) × (θ, p, v) of A Φᵀ (row by row); the
/// rest of that block and the bias rows of its columns are mirrored (the result is exactly
/// symmetric for a symmetric P), everything else is copied.
/// In place: each column (then row) is read before it is written, so no copy is made.
pub fn propagate_covariance(
    p: &mut Mat15,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::propagate_covariance(p, w_skew, v_th, v_ba, dt) };
        return;
    }
    propagate_covariance_kernel(p, w_skew, v_th, v_ba, dt);
}

/// The body of [`propagate_covariance`], inlined into each instruction-set variant.
#[inline(always)]
fn propagate_covariance_kernel(
    p: &mut Mat15,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    let ws = w_skew * dt;
    let vt = v_th * dt;
    let vb = v_ba * dt;
    let a = p;
    for c in 0..15 {
        let pt = [a[(ATT, c)], a[(ATT + 1, c)], a[(ATT + 2, c)]];
        let pv = [a[(VEL, c)], a[(VEL + 1, c)], a[(VEL + 2, c)]];
        let pbg = [
            a[(GYRO_BIAS, c)],
            a[(GYRO_BIAS + 1, c)],
            a[(GYRO_BIAS + 2, c)],
        ];
        let pba = [
            a[(ACCEL_BIAS, c)],
            a[(ACCEL_BIAS + 1, c)],
            a[(ACCEL_BIAS + 2, c)],
        ];
        for r in 0..3 {
            let wp = ws[(r, 0)] * pt[0] + ws[(r, 1)] * pt[1] + ws[(r, 2)] * pt[2];
            a[(ATT + r, c)] = pt[r] - wp - dt * pbg[r];
            a[(POS + r, c)] += dt * pv[r];
            a[(VEL + r, c)] = pv[r]
                + vt[(r, 0)] * pt[0]
                + vt[(r, 1)] * pt[1]
                + vt[(r, 2)] * pt[2]
                + vb[(r, 0)] * pba[0]
                + vb[(r, 1)] * pba[1]
                + vb[(r, 2)] * pba[2];
        }
    }
    let out = a;
    // Rows θ, p, v only: the bias rows of columns θ, p, v are the bias columns of rows θ, p,
    // v (P' symmetric, and Φ leaves the bias rows alone), copied after; and of the block
    // (θ, p, v) × (θ, p, v) its upper part by 3×3 blocks, the rest mirrored.
    for r in 0..9 {
        let at = [out[(r, ATT)], out[(r, ATT + 1)], out[(r, ATT + 2)]];
        let av = [out[(r, VEL)], out[(r, VEL + 1)], out[(r, VEL + 2)]];
        let abg = [
            out[(r, GYRO_BIAS)],
            out[(r, GYRO_BIAS + 1)],
            out[(r, GYRO_BIAS + 2)],
        ];
        let aba = [
            out[(r, ACCEL_BIAS)],
            out[(r, ACCEL_BIAS + 1)],
            out[(r, ACCEL_BIAS + 2)],
        ];
        let block_row = r / 3;
        for j in 0..3 {
            if block_row == 0 {
                // (A Φᵀ)[r, θ_j] = a_θ[j] − Σ_i a_θ[i]·W[j,i]·dt − a_bg[j]·dt (W = `w_skew`)
                let wa = ws[(j, 0)] * at[0] + ws[(j, 1)] * at[1] + ws[(j, 2)] * at[2];
                out[(r, ATT + j)] = at[j] - wa - dt * abg[j];
            }
            if block_row <= 1 {
                out[(r, POS + j)] += dt * av[j];
            }
            out[(r, VEL + j)] = av[j]
                + vt[(j, 0)] * at[0]
                + vt[(j, 1)] * at[1]
                + vt[(j, 2)] * at[2]
                + vb[(j, 0)] * aba[0]
                + vb[(j, 1)] * aba[1]
                + vb[(j, 2)] * aba[2];
        }
    }
    mirror_upper_block::<9>(out);
    for r in GYRO_BIAS..15 {
        for c in 0..9 {
            out[(r, c)] = out[(c, r)];
        }
    }
}

/// The covariance kernels compiled a second time for AVX2 + FMA, chosen at run time: the
/// release build targets every x86-64 (a robot's computer may be an Atom without AVX), and
/// the wide registers make the whole cycle about 15 % cheaper where they exist. Rust never
/// fuses a multiply and an add on its own, so both variants do the same operations in the
/// same order and give bit-identical results.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod simd {
    use super::{Mat15, Matrix3, SMatrix};

    /// Whether this CPU has AVX2 and FMA (detected once, then a cached load).
    pub(super) fn wide() -> bool {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn joseph<const M: usize>(
        p: &mut Mat15,
        k: &SMatrix<f64, 15, M>,
        g: &SMatrix<f64, 15, M>,
        s: &SMatrix<f64, M, M>,
    ) {
        super::joseph_kernel(p, k, g, s);
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn propagate_covariance(
        p: &mut Mat15,
        w_skew: &Matrix3<f64>,
        v_th: &Matrix3<f64>,
        v_ba: &Matrix3<f64>,
        dt: f64,
    ) {
        super::propagate_covariance_kernel(p, w_skew, v_th, v_ba, dt);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn the_block_covariance_propagation_equals_the_dense_product() {
        let mut rnd = uniform(7);
        let m = Mat15::from_fn(|_, _| rnd());
        let p = m * m.transpose();
        let w = Vector3::new(rnd(), rnd(), rnd());
        let a = Vector3::new(rnd(), rnd(), 9.8 + rnd());
        let r = UnitQuaternion::from_euler_angles(rnd(), rnd(), rnd())
            .to_rotation_matrix()
            .into_inner();
        // BROAD's step, and the attitude block as the filter passes it (not skew-symmetric).
        let dt = 0.0035;
        let w_att = crate::attitude_rate_matrix(&(w * 10.0), dt);
        let mut phi = Mat15::identity();
        phi.fixed_view_mut::<3, 3>(ATT, ATT)
            .copy_from(&(Matrix3::identity() - w_att * dt));
        phi.fixed_view_mut::<3, 3>(ATT, GYRO_BIAS)
            .copy_from(&(-Matrix3::identity() * dt));
        phi.fixed_view_mut::<3, 3>(POS, VEL)
            .copy_from(&(Matrix3::identity() * dt));
        phi.fixed_view_mut::<3, 3>(VEL, ATT)
            .copy_from(&(-r * skew(&a) * dt));
        phi.fixed_view_mut::<3, 3>(VEL, ACCEL_BIAS)
            .copy_from(&(-r * dt));
        let dense = phi * p * phi.transpose();
        let mut blocks = p;
        propagate_covariance(&mut blocks, &w_att, &(-r * skew(&a)), &(-r), dt);
        assert!(
            (dense - blocks).abs().max() < 1e-12,
            "{}",
            (dense - blocks).abs().max()
        );
    }

    /// Both instruction-set variants of the covariance kernels give bit-identical results (no
    /// fused multiply-add is introduced), so a log's estimate does not depend on the CPU.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn the_wide_kernels_give_the_portable_kernels_results_bit_for_bit() {
        if !simd::wide() {
            eprintln!("this CPU has no AVX2 + FMA: only the portable kernels run here");
            return;
        }
        let mut rnd = uniform(11);
        for _ in 0..20 {
            let m = Mat15::from_fn(|_, _| rnd());
            let p = m * m.transpose();
            // Any 3×3, as `attitude_rate_matrix` gives (not only a skew-symmetric one).
            let w = Matrix3::from_fn(|_, _| rnd());
            let v_th = Matrix3::from_fn(|_, _| rnd());
            let v_ba = Matrix3::from_fn(|_, _| rnd());
            let (mut portable, mut wide) = (p, p);
            propagate_covariance_kernel(&mut portable, &w, &v_th, &v_ba, 0.001);
            // SAFETY: `simd::wide` returned true above.
            unsafe { simd::propagate_covariance(&mut wide, &w, &v_th, &v_ba, 0.001) };
            assert_eq!(portable, wide);
            let k = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
            let g = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
            let s = SMatrix::<f64, 6, 6>::from_fn(|_, _| rnd());
            let (mut portable, mut wide) = (p, p);
            joseph_kernel(&mut portable, &k, &g, &s);
            // SAFETY: as above.
            unsafe { simd::joseph(&mut wide, &k, &g, &s) };
            assert_eq!(portable, wide);
        }
    }
}
