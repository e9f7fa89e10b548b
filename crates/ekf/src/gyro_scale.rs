//! Gyro scale factors as the second stage of a two-stage filter beside the error-state filter.
//!
//! Contract: the filter's states stay as they are; the stage is told of every prediction
//! ([`GyroScale::predict`]) and every update the filter applied ([`GyroScale::update`] when
//! the update may teach the scale, [`GyroScale::pass`] when it may not), and the filter then
//! runs on the rates [`unscaled`] by the current estimate. [`crate::Eskf`] does all of this
//! itself when `FilterParams::gyro_scale_sigma` is set: every filter that runs (the robot's,
//! recorded data's) has the stage by the same key.
//! Products with Φ and H use their sparsity (Φ's blocks, H's non-zero entries): the stage
//! costs a fraction of the filter's own prediction. [`crate::Eskf`] also adds the scale's
//! direct term for a model that reads the corrected rate itself (the stance leg), counts
//! the stage's share of the innovation covariance in the gates and of the covariance it
//! reports, clears the rows a reset sets ([`GyroScale::forget_rows`]) and gives a placed
//! foot the kinematics' sensitivity ([`GyroScale::place_rows`]).

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::kernels::Jacobian;

/// The smallest prior 1σ that turns the stage on (see `FilterParams::gyro_scale_sigma`).
pub const MIN_SIGMA: f64 = 1e-6;

/// A measured rate with the scale factors `scale` taken out (to first order).
pub fn unscaled(gyro_radps: &Vector3<f64>, scale: &Vector3<f64>) -> Vector3<f64> {
    gyro_radps - gyro_radps.component_mul(scale)
}

/// Gyro scale factors s (ω_measured ≈ (1 + s)·ω + b), estimated beside the N-state filter
/// as the second stage of a two-stage filter (Friedland's separate-bias form): the filter
/// runs on the rates corrected by the current ŝ; `sens` is the sensitivity of its error
/// state to the remaining scale error (propagated with the filter's Φ, driven by the rate,
/// and passed through (I − KH) at each update); each update's innovation, which the filter
/// takes as its own, also updates ŝ through H·sens (plus the model's direct term, when it
/// reads the corrected rate), and the state moves by sens·Δŝ. For a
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

    /// A stage with no scale error learned yet and prior 1σ `sigma` per axis (a fraction).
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

    /// The measurement's sensitivity to the remaining scale error, H·sens (through the
    /// state), for Jacobian `h`; a model that reads the corrected rate itself adds its own
    /// direct term ([`crate::Eskf`] does).
    pub fn through_state<const M: usize>(&self, h: Jacobian<'_, M, N>) -> SMatrix<f64, M, 3> {
        h.left_of(&self.sens)
    }

    /// What the scale's own uncertainty adds to an innovation covariance whose measurement
    /// has sensitivity `hs` to it.
    pub fn innovation_cov<const M: usize>(&self, hs: &SMatrix<f64, M, 3>) -> SMatrix<f64, M, M> {
        hs * self.cov * hs.transpose()
    }

    /// The sensitivity through an update the filter applied with gain `k`, the
    /// measurement's sensitivity to the scale error being `hs` (from before the update):
    /// sens ← sens − K·hs ((I − KH)·sens when the scale reaches the measurement only
    /// through the state).
    pub fn pass<const M: usize>(&mut self, k: &SMatrix<f64, N, M>, hs: &SMatrix<f64, M, 3>) {
        self.sens -= k * hs;
    }

    /// An update the filter applied, with its residual `r`, innovation covariance `s`, gain
    /// `k` and the sensitivity `hs` (see [`GyroScale::pass`]): its innovation also updates
    /// ŝ. Returns how far the filter's state moves with ŝ, sens·Δŝ (the caller shifts its
    /// nominal state by it), or `None` when the stage's own innovation covariance is
    /// singular (the stage then only passed the update).
    pub fn update<const M: usize>(
        &mut self,
        k: &SMatrix<f64, N, M>,
        r: &SVector<f64, M>,
        s: &SMatrix<f64, M, M>,
        hs: &SMatrix<f64, M, 3>,
    ) -> Option<SVector<f64, N>> {
        self.pass(k, hs);
        let ss_inv = (self.innovation_cov(hs) + s).try_inverse()?;
        let ks = self.cov * hs.transpose() * ss_inv;
        let ds = ks * r;
        let ikh = Matrix3::identity() - ks * hs;
        self.cov = ikh * self.cov * ikh.transpose() + ks * s * ks.transpose();
        self.cov = (self.cov + self.cov.transpose()) * 0.5;
        self.scale += ds;
        Some(self.sens * ds)
    }

    /// What the scale's uncertainty adds to each error-state variance, diag(sens Σ sensᵀ).
    pub fn variances_added(&self) -> SVector<f64, N> {
        let ss = self.sens * self.cov;
        SVector::<f64, N>::from_fn(|i, _| ss.row(i).dot(&self.sens.row(i)))
    }

    /// What the scale's uncertainty adds to the 3 × 3 covariance block of the error state
    /// from `start`: the block of sens Σ sensᵀ.
    pub fn block_added(&self, start: usize) -> Matrix3<f64> {
        let rows = self.sens.fixed_rows::<3>(start);
        rows * self.cov * rows.transpose()
    }

    /// Whether the estimate is usable: finite, within ±`max` per axis, its variances finite
    /// and positive.
    pub fn is_plausible(&self, max: f64) -> bool {
        self.scale
            .iter()
            .all(|v| v.is_finite() && libm::fabs(*v) <= max)
            && (0..3).all(|i| self.cov[(i, i)].is_finite() && self.cov[(i, i)] > 0.0)
    }

    /// Rows `start..start + R` of the filter's error state were set to `jac` times the base state's
    /// error (a foot placed from the kinematics): their sensitivity is `jac` times the
    /// base state's.
    pub fn place_rows<const R: usize>(&mut self, start: usize, jac: &SMatrix<f64, R, N>) {
        let rows = jac * self.sens;
        for i in 0..R {
            for j in 0..3 {
                self.sens[(start + i, j)] = rows[(i, j)];
            }
        }
    }

    /// The sensitivity and the scale's covariance (what a test compares with the augmented
    /// filter).
    #[cfg(test)]
    pub(crate) fn parts(&self) -> (SMatrix<f64, N, 3>, Matrix3<f64>) {
        (self.sens, self.cov)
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

#[cfg(test)]
mod tests {
    use crate::testing::*;
    use crate::NumericFault;

    #[test]
    fn a_diverged_stage_is_a_numeric_fault_of_the_filter() {
        let f = Eskf::new(with_gyro_scale_stage(), some_state(), &sigma0());
        assert_eq!(f.check(), Ok(()));
        // At the bound it is still a scale; beyond it, or not a number, the stage diverged.
        let mut at_bound = f.clone();
        if let Some(s) = at_bound.gyro_scale.as_mut() {
            s.scale.y = -crate::check::MAX_GYRO_SCALE;
        }
        assert_eq!(at_bound.check(), Ok(()));
        for bad in [f64::NAN, 0.3, -0.25, 0.2000001] {
            let mut g = f.clone();
            if let Some(s) = g.gyro_scale.as_mut() {
                s.scale.y = bad;
            }
            assert_eq!(g.check(), Err(NumericFault::GyroScale), "{bad}");
        }
        // A prior too small to be a prior leaves the stage off.
        let tiny = FilterParams {
            gyro_scale_sigma: 1e-200,
            ..FilterParams::default()
        };
        assert!(Eskf::new(tiny, some_state(), &sigma0())
            .gyro_scale()
            .is_none());
    }
}
