//! Gyro scale factors as the second stage of a two-stage filter beside the error-state filter.
//!
//! Contract: the filter's states stay as they are; the stage is told of every prediction
//! ([`GyroScale::predict`]) and every update the filter applied ([`GyroScale::update`] when
//! the update may teach the scale, [`GyroScale::pass`] when it may not), and the filter then
//! runs on the rates [`unscaled`] by the current estimate. [`crate::Eskf`] does all of this
//! itself when `FilterParams::gyro_scale_sigma` is set: every filter that runs (the robot's,
//! recorded data's) has the stage by the same key.
//! Products with Φ and H use their sparsity (Φ's blocks, H's non-zero entries): the stage
//! costs a fraction of the filter's own prediction.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::kernels::Jacobian;

/// A measured rate with the scale factors `scale` taken out (to first order).
pub fn unscaled(gyro_radps: &Vector3<f64>, scale: &Vector3<f64>) -> Vector3<f64> {
    gyro_radps - gyro_radps.component_mul(scale)
}

/// Gyro scale factors s (ω_measured ≈ (1 + s)·ω + b), estimated beside the N-state filter
/// as the second stage of a two-stage filter (Friedland's separate-bias form): the filter
/// runs on the rates corrected by the current ŝ; `sens` is the sensitivity of its error
/// state to the remaining scale error (propagated with the filter's Φ, driven by the rate,
/// and passed through (I − KH) at each update); each update's innovation, which the filter
/// takes as its own, also updates ŝ through H·sens, and the state moves by sens·Δŝ. For a
/// constant s this is the augmented (N + 3)-state filter split in two, so the filter's own
/// states and code stay as they are.
#[derive(Debug, Clone)]
pub struct GyroScale<const N: usize = 15> {
    scale: Vector3<f64>,
    cov: Matrix3<f64>,
    sens: SMatrix<f64, N, 3>,
}

impl<const N: usize> GyroScale<N> {
    /// The scale factors learned so far.
    pub fn scale(&self) -> Vector3<f64> {
        self.scale
    }

    pub fn new(sigma: f64) -> Self {
        Self {
            scale: Vector3::zeros(),
            cov: Matrix3::identity() * (sigma * sigma),
            sens: SMatrix::zeros(),
        }
    }

    /// The sensitivity through one prediction of the filter: bias-corrected rate `w` and
    /// specific force `a` (body), the attitude `r` they were applied at (see
    /// [`crate::smoothing::transition`]), and the measured rate.
    pub fn predict(
        &mut self,
        w: &Vector3<f64>,
        a: &Vector3<f64>,
        r: &Matrix3<f64>,
        gyro_radps: &Vector3<f64>,
        dt_s: f64,
    ) {
        self.sens = crate::smoothing::transition_times(w, a, r, dt_s, &self.sens);
        // δθ̇ = … − diag(ω_m)·δs: the scale error enters the attitude as the bias does, ×ω.
        for i in 0..3 {
            self.sens[(i, i)] -= gyro_radps[i] * dt_s;
        }
    }

    /// The sensitivity through an update the filter applied with gain `k` (Jacobian `h`):
    /// sens ← (I − KH)·sens. Returns H·sens from before it.
    pub fn pass<const M: usize>(
        &mut self,
        k: &SMatrix<f64, N, M>,
        h: Jacobian<'_, M, N>,
    ) -> SMatrix<f64, M, 3> {
        let hs = h.left_of(&self.sens);
        self.sens -= k * hs;
        hs
    }

    /// An update the filter applied, with its residual `r`, innovation covariance `s` and
    /// gain `k` (see [`GyroScale::pass`]): its innovation also updates ŝ. Returns how far the
    /// filter's state moves with ŝ, sens·Δŝ (the caller shifts its nominal state by it).
    pub fn update<const M: usize>(
        &mut self,
        k: &SMatrix<f64, N, M>,
        r: &SVector<f64, M>,
        s: &SMatrix<f64, M, M>,
        h: Jacobian<'_, M, N>,
    ) -> Option<SVector<f64, N>> {
        let hs = self.pass(k, h);
        let ss_inv = (hs * self.cov * hs.transpose() + s).try_inverse()?;
        let ks = self.cov * hs.transpose() * ss_inv;
        let ds = ks * r;
        let ikh = Matrix3::identity() - ks * hs;
        self.cov = ikh * self.cov * ikh.transpose() + ks * s * ks.transpose();
        self.cov = (self.cov + self.cov.transpose()) * 0.5;
        self.scale += ds;
        Some(self.sens * ds)
    }

    /// The filter's error state in rows `start..start + len` was re-initialised (a reset):
    /// it no longer depends on the scale error.
    pub fn forget_rows(&mut self, start: usize, len: usize) {
        for i in start..(start + len).min(N) {
            for j in 0..3 {
                self.sens[(i, j)] = 0.0;
            }
        }
    }
}
