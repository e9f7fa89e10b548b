//! Gyro scale factors as the second stage of a two-stage filter beside the error-state filter.
//!
//! Contract: the filter's states and code stay as they are; the stage is told of every
//! prediction ([`GyroScale::predict`]) and every update the filter applied
//! ([`GyroScale::update`] when the update may teach the scale, [`GyroScale::pass`] when it
//! may not), and the filter then runs on the rates [`unscaled`] by the current estimate.
//! Products with Φ and H use their sparsity (Φ's blocks, H's non-zero entries): the stage
//! costs a fraction of the filter's own prediction.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::kernels::Jacobian;
use crate::{Eskf, MatN};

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

    /// The sensitivity through an update the filter applied (Jacobian `h`, noise `rn`, its
    /// covariance before the update `p`): sens ← (I − KH)·sens. Returns the update's S and
    /// H·sens from before it, or `None` when S is singular (the filter then applied nothing).
    pub fn pass<const M: usize>(
        &mut self,
        p: &MatN<N>,
        h: Jacobian<'_, M, N>,
        rn: &SMatrix<f64, M, M>,
    ) -> Option<(SMatrix<f64, M, M>, SMatrix<f64, M, 3>)> {
        let g = h.right_of(p);
        let s = h.left_of(&g) + rn;
        let hs = h.left_of(&self.sens);
        self.sens -= g * (s.try_inverse()? * hs);
        Some((s, hs))
    }

    /// One update the filter `f` applied, with its residual `r` (see [`GyroScale::pass`] for
    /// the rest): its innovation also updates ŝ, and the state moves by sens·Δŝ.
    pub fn update<const M: usize>(
        &mut self,
        f: &mut Eskf<N>,
        p: &MatN<N>,
        r: &SVector<f64, M>,
        h: Jacobian<'_, M, N>,
        rn: &SMatrix<f64, M, M>,
    ) {
        let Some((s, hs)) = self.pass(p, h, rn) else {
            return;
        };
        let Some(ss_inv) = (hs * self.cov * hs.transpose() + s).try_inverse() else {
            return;
        };
        let ks = self.cov * hs.transpose() * ss_inv;
        let ds = ks * r;
        let ikh = Matrix3::identity() - ks * hs;
        self.cov = ikh * self.cov * ikh.transpose() + ks * s * ks.transpose();
        self.cov = (self.cov + self.cov.transpose()) * 0.5;
        self.scale += ds;
        f.shift_nominal(&(self.sens * ds));
    }
}
