//! The covariance kernels: the Joseph-form update (as the product, less sensitive to
//! rounding than its expansion) and the block propagation Φ P Φᵀ, in place, allocation-free,
//! exactly symmetric results. Neither proves P definite on its own: the update that calls
//! them checks it ([`crate::UpdateError::Singular`]).
//!
//! Contract: the portable kernels and the AVX2 + FMA variants (feature `std`, chosen at run
//! time on x86-64) give bit-identical results: Rust never fuses a multiply and an add on
//! its own, so both do the same operations in the same order.

use nalgebra::{Matrix3, SMatrix};

use crate::state::idx::{ACCEL_BIAS, ATT, GYRO_BIAS, POS, VEL};
use crate::MatN;

/// The shape of a measurement Jacobian H, for the products with it.
#[derive(Debug, Clone, Copy)]
pub enum Jacobian<'a, const M: usize, const N: usize> {
    /// H = [0 I 0]: M consecutive error-state elements from `start`.
    Block { start: usize },
    /// Any H (most entries of the models' Jacobians are zero: only those are multiplied).
    Dense(&'a SMatrix<f64, M, N>),
}

impl<const M: usize, const N: usize> Jacobian<'_, M, N> {
    /// P Hᵀ for an N × N P.
    #[inline(always)]
    pub fn right_of(&self, a: &MatN<N>) -> SMatrix<f64, N, M> {
        match *self {
            Self::Block { start } => a.fixed_columns::<M>(start).into_owned(),
            Self::Dense(h) => {
                let mut out = SMatrix::<f64, N, M>::zeros();
                for m in 0..M {
                    for c in 0..N {
                        let hv = h[(m, c)];
                        if hv != 0.0 {
                            out.column_mut(m).axpy(hv, &a.column(c), 1.0);
                        }
                    }
                }
                out
            }
        }
    }

    /// H X for an N × C X, from H's non-zero entries.
    #[inline(always)]
    pub fn left_of<const C: usize>(&self, x: &SMatrix<f64, N, C>) -> SMatrix<f64, M, C> {
        match *self {
            Self::Block { start } => x.fixed_rows::<M>(start).into_owned(),
            Self::Dense(h) => {
                let mut out = SMatrix::<f64, M, C>::zeros();
                for m in 0..M {
                    for c in 0..N {
                        let hv = h[(m, c)];
                        if hv != 0.0 {
                            for k in 0..C {
                                out[(m, k)] += hv * x[(c, k)];
                            }
                        }
                    }
                }
                out
            }
        }
    }
}

/// The Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, for any gain K, as the product it is:
/// L = (I − KH) P = P − K Gᵀ (G = P Hᵀ), then L (I − KH)ᵀ + K R Kᵀ = L − (L Hᵀ − K R) Kᵀ
/// with L Hᵀ taken from L itself, so what rounding left in L along the measured directions
/// is multiplied by (I − KH)ᵀ, which removes it. The expanded form
/// P − K Gᵀ + (K S − G) Kᵀ is the same in exact arithmetic, but for the optimal gain its
/// second term is zero to rounding and it is the standard form (I − KH) P, which a
/// measurement far more precise than the state makes indefinite (a test in
/// `tests/invariants.rs` finds such sequences). The result is made exactly symmetric.
/// Two rank-M updates of P, as the expanded form, each over the whole matrix.
/// `A` (≤ N) is the dimension in use: rows and columns from `A` on must be uncorrelated
/// with the rest (zero off the diagonal) and are left as they are.
pub fn joseph<const M: usize, const N: usize, const A: usize>(
    p: &mut MatN<N>,
    k: &SMatrix<f64, N, M>,
    g: &SMatrix<f64, N, M>,
    rn: &SMatrix<f64, M, M>,
    h: Jacobian<'_, M, N>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::joseph::<M, N, A>(p, k, g, rn, h) };
        return;
    }
    joseph_kernel::<M, N, A>(p, k, g, rn, h);
}

/// The body of [`joseph`], inlined into each instruction-set variant.
#[inline(always)]
fn joseph_kernel<const M: usize, const N: usize, const A: usize>(
    p: &mut MatN<N>,
    k: &SMatrix<f64, N, M>,
    g: &SMatrix<f64, N, M>,
    rn: &SMatrix<f64, M, M>,
    h: Jacobian<'_, M, N>,
) {
    let n = if A < N { A } else { N };
    // L = P − K Gᵀ, in place.
    rank_update::<M, N, A>(p, k, g);
    // W = L Hᵀ − K R; then L − W Kᵀ.
    let w = h.right_of(p) - k * rn;
    rank_update::<M, N, A>(p, &w, k);
    // The two triangles differ by rounding: their mean.
    for j in 1..n {
        for i in 0..j {
            let v = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

/// Whether P (symmetric; its lower triangle is read) has a factor P = L D Lᵀ with a
/// positive diagonal D: positive definite in floating point (the pivots of its Cholesky
/// factor squared). On a copy, pivot by pivot, whole columns at a time; stops at the first
/// pivot that is not positive (or not a number). (Measured against the dot-product form
/// this replaced, 2026-12-25: 10 % fewer instructions per BROAD sample, the live 1 kHz cycle
/// 9.8 → 8.6 µs; against nalgebra's factorisation and a right-looking form over the ragged
/// triangle, both slower.) Only the leading `A` × `A` block is read: the rest must be
/// uncorrelated with it and positive on its diagonal (the legged filter's unused feet).
pub fn has_cholesky_factor<const N: usize, const A: usize>(p: &MatN<N>) -> bool {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        return unsafe { simd::has_cholesky_factor::<N, A>(p) };
    }
    has_cholesky_factor_kernel::<N, A>(p)
}

/// The body of [`has_cholesky_factor`], inlined into each instruction-set variant.
/// Right-looking (outer-product) LDLᵀ without square roots: each pivot's column, scaled,
/// is subtracted from every later column (whole columns: only their rows from the diagonal
/// down are read again, the rows above hold what the subtraction left and are never read);
/// the updates of one column are independent of each other (no chain of dependent adds,
/// unlike a dot product), so they run in wide registers. P is positive definite exactly
/// when every pivot is positive.
#[inline(always)]
fn has_cholesky_factor_kernel<const N: usize, const A: usize>(p: &MatN<N>) -> bool {
    let n = if A < N { A } else { N };
    // a[j] is column j of P; its rows from j on become the trailing block's. Whole columns
    // are updated (the rows above are never read again): fixed-length loops the compiler
    // turns into wide operations without remainders to branch on.
    let mut a = [[0.0f64; A]; A];
    for (j, col) in a.iter_mut().enumerate().take(n) {
        for (i, v) in col.iter_mut().enumerate().take(n) {
            *v = p[(i, j)];
        }
    }
    for k in 0..n {
        let d = a[k][k];
        if !(d > 0.0) {
            return false;
        }
        let inv = 1.0 / d;
        let pivot = a[k];
        for (j, col) in a.iter_mut().enumerate().take(n).skip(k + 1) {
            let f = pivot[j] * inv;
            for (c, l) in col.iter_mut().zip(&pivot) {
                *c -= f * l;
            }
        }
    }
    true
}

/// A −= U Vᵀ for N × M factors on the leading `A` × `A` block, column by column (the sum in
/// the order m = 0, 1, …).
#[inline(always)]
fn rank_update<const M: usize, const N: usize, const A: usize>(
    a: &mut MatN<N>,
    u: &SMatrix<f64, N, M>,
    v: &SMatrix<f64, N, M>,
) {
    let n = if A < N { A } else { N };
    let (us, vs) = (u.as_slice(), v.as_slice());
    for (j, col) in a.as_mut_slice().chunks_exact_mut(N).take(n).enumerate() {
        for (um, vm) in us.chunks_exact(N).zip(vs.chunks_exact(N)) {
            let vj = vm[j];
            for (c, ui) in col[..n].iter_mut().zip(&um[..n]) {
                *c -= ui * vj;
            }
        }
    }
}

/// Copies the upper triangle of `p` onto the lower: exactly symmetric afterwards.
pub(crate) fn mirror_upper<const N: usize, const A: usize>(p: &mut MatN<N>) {
    for j in 1..(if A < N { A } else { N }) {
        for i in 0..j {
            p[(j, i)] = p[(i, j)];
        }
    }
}

/// Copies the upper triangle of `p`'s leading B × B block onto its lower triangle.
#[inline]
pub(crate) fn mirror_upper_block<const B: usize, const N: usize>(p: &mut MatN<N>) {
    for j in 1..B {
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
/// Columns and rows from `A` (≤ N) on must be uncorrelated with the base state; Φ leaves
/// them alone (the feet do not move), so they are not visited.
pub fn propagate_covariance<const N: usize, const A: usize>(
    p: &mut MatN<N>,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::propagate_covariance::<N, A>(p, w_skew, v_th, v_ba, dt) };
        return;
    }
    propagate_covariance_kernel::<N, A>(p, w_skew, v_th, v_ba, dt);
}

/// The body of [`propagate_covariance`], inlined into each instruction-set variant.
#[inline(always)]
fn propagate_covariance_kernel<const N: usize, const A: usize>(
    p: &mut MatN<N>,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    let n = if A < N { A } else { N };
    let ws = w_skew * dt;
    let vt = v_th * dt;
    let vb = v_ba * dt;
    let a = p;
    for c in 0..n {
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
    mirror_upper_block::<9, N>(out);
    for r in GYRO_BIAS..n {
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
    use super::{MatN, Matrix3, SMatrix};

    /// Whether this CPU has AVX2 and FMA (detected once, then a cached load).
    pub(super) fn wide() -> bool {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn joseph<const M: usize, const N: usize, const A: usize>(
        p: &mut MatN<N>,
        k: &SMatrix<f64, N, M>,
        g: &SMatrix<f64, N, M>,
        rn: &SMatrix<f64, M, M>,
        h: super::Jacobian<'_, M, N>,
    ) {
        super::joseph_kernel::<M, N, A>(p, k, g, rn, h);
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn has_cholesky_factor<const N: usize, const A: usize>(p: &MatN<N>) -> bool {
        super::has_cholesky_factor_kernel::<N, A>(p)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn propagate_covariance<const N: usize, const A: usize>(
        p: &mut MatN<N>,
        w_skew: &Matrix3<f64>,
        v_th: &Matrix3<f64>,
        v_ba: &Matrix3<f64>,
        dt: f64,
    ) {
        super::propagate_covariance_kernel::<N, A>(p, w_skew, v_th, v_ba, dt);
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
        propagate_covariance::<15, 15>(&mut blocks, &w_att, &(-r * skew(&a)), &(-r), dt);
        assert!(
            (dense - blocks).abs().max() < 1e-12,
            "{}",
            (dense - blocks).abs().max()
        );
    }

    /// A random symmetric matrix, positive definite, or indefinite (negative along a random
    /// direction) when `indefinite`.
    fn random_covariance<const N: usize>(
        rnd: &mut impl FnMut() -> f64,
        indefinite: bool,
    ) -> MatN<N> {
        let m = MatN::<N>::from_fn(|_, _| rnd());
        let mut p = m * m.transpose() + MatN::<N>::identity() * 1e-9;
        if indefinite {
            let v = nalgebra::SVector::<f64, N>::from_fn(|_, _| rnd()).normalize();
            // vᵀ P v − c < 0 afterwards: P is then indefinite along v.
            let along = (v.transpose() * p * v)[(0, 0)];
            p -= v * v.transpose() * (along + 1.0 + 10.0 * rnd().abs());
            p = (p + p.transpose()) * 0.5;
        }
        p
    }

    #[test]
    fn the_definiteness_check_agrees_with_a_cholesky_factorisation() {
        let mut rnd = uniform(5);
        for k in 0..200 {
            // Every fourth one indefinite.
            let p = random_covariance::<15>(&mut rnd, k % 4 == 0);
            assert_eq!(
                has_cholesky_factor::<15, 15>(&p),
                p.cholesky().is_some(),
                "case {k}"
            );
        }
        assert!(!has_cholesky_factor::<15, 15>(
            &(Mat15::identity() * f64::NAN)
        ));
    }

    /// The legged filter's sizes: all 19 states in use, and only the leading 15 (the rest
    /// then never read: NaN there changes nothing), positive definite and indefinite cases
    /// against nalgebra's factorisation of the block in use; both instruction-set variants.
    #[test]
    fn the_definiteness_check_of_the_legged_sizes_agrees_with_a_cholesky_factorisation() {
        let mut rnd = uniform(9);
        for k in 0..200 {
            let p = random_covariance::<19>(&mut rnd, k % 3 == 0);
            assert_eq!(
                has_cholesky_factor::<19, 19>(&p),
                p.cholesky().is_some(),
                "19 of 19, case {k}"
            );
            // The leading 15 alone, the feet's rows and columns poisoned.
            let base: Mat15 = p.fixed_view::<15, 15>(0, 0).into_owned();
            let mut poisoned = p;
            for i in 15..19 {
                for j in 0..19 {
                    poisoned[(i, j)] = f64::NAN;
                    poisoned[(j, i)] = f64::NAN;
                }
            }
            assert_eq!(
                has_cholesky_factor::<19, 15>(&poisoned),
                base.cholesky().is_some(),
                "15 of 19, case {k}"
            );
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            if simd::wide() {
                // SAFETY: `simd::wide` returned true.
                unsafe {
                    assert_eq!(
                        simd::has_cholesky_factor::<19, 15>(&poisoned),
                        has_cholesky_factor_kernel::<19, 15>(&poisoned)
                    );
                    assert_eq!(
                        simd::has_cholesky_factor::<19, 19>(&p),
                        has_cholesky_factor_kernel::<19, 19>(&p)
                    );
                }
            }
        }
    }

    /// The same for the legged filter, all 19 states in use and only the base's 15.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn the_wide_kernels_match_the_portable_ones_for_the_legged_filter_too() {
        if !simd::wide() {
            return;
        }
        let mut rnd = uniform(12);
        let m = MatN::<19>::from_fn(|_, _| rnd());
        let p = m * m.transpose();
        let w = Matrix3::from_fn(|_, _| rnd());
        let k = SMatrix::<f64, 19, 2>::from_fn(|_, _| rnd());
        let g = SMatrix::<f64, 19, 2>::from_fn(|_, _| rnd());
        let rn = SMatrix::<f64, 2, 2>::from_fn(|_, _| rnd());
        let h = SMatrix::<f64, 2, 19>::from_fn(|_, _| rnd());
        let (mut portable, mut wide) = (p, p);
        propagate_covariance_kernel::<19, 19>(&mut portable, &w, &w, &w, 0.001);
        // SAFETY: `simd::wide` returned true above.
        unsafe { simd::propagate_covariance::<19, 19>(&mut wide, &w, &w, &w, 0.001) };
        assert_eq!(portable, wide);
        let (mut portable, mut wide) = (p, p);
        joseph_kernel::<2, 19, 15>(&mut portable, &k, &g, &rn, Jacobian::Dense(&h));
        // SAFETY: as above.
        unsafe { simd::joseph::<2, 19, 15>(&mut wide, &k, &g, &rn, Jacobian::Dense(&h)) };
        assert_eq!(portable, wide);
        // With 15 in use, rows and columns from 15 on are not touched.
        for i in 15..19 {
            for j in 0..19 {
                assert_eq!(portable[(i, j)], p[(i, j)]);
                assert_eq!(portable[(j, i)], p[(j, i)]);
            }
        }
        // SAFETY: as above.
        assert_eq!(has_cholesky_factor::<19, 19>(&p), unsafe {
            simd::has_cholesky_factor::<19, 19>(&p)
        });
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
            propagate_covariance_kernel::<15, 15>(&mut portable, &w, &v_th, &v_ba, 0.001);
            // SAFETY: `simd::wide` returned true above.
            unsafe { simd::propagate_covariance::<15, 15>(&mut wide, &w, &v_th, &v_ba, 0.001) };
            assert_eq!(portable, wide);
            let k = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
            let g = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
            let rn = SMatrix::<f64, 6, 6>::from_fn(|_, _| rnd());
            let h = SMatrix::<f64, 6, 15>::from_fn(|_, _| rnd());
            for jac in [Jacobian::Block { start: 3 }, Jacobian::Dense(&h)] {
                let (mut portable, mut wide) = (p, p);
                joseph_kernel::<6, 15, 15>(&mut portable, &k, &g, &rn, jac);
                // SAFETY: as above.
                unsafe { simd::joseph::<6, 15, 15>(&mut wide, &k, &g, &rn, jac) };
                assert_eq!(portable, wide);
            }
        }
    }
}
