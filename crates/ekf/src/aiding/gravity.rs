//! Gravity direction: at or near rest the accelerometer measures gravity (plus its bias) in
//! the body frame, which observes roll and pitch.
//!
//! Contract: the noise grows with how far the body is from quasi-static (|‖a‖ − g| and the
//! body rate); beyond `gravity_max_dev_mps2` the update is not applicable. Records
//! [`AidSource::Gravity`].

use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::state::idx::{ACCEL_BIAS, ATT};
use crate::{skew, AidSource, Eskf, UpdateError, GRAVITY_MPS2};

impl<const N: usize> Eskf<N> {
    /// Gravity-direction update from the accelerometer, weighted by how far the body is from
    /// quasi-static (|‖a‖ − g| and body rate); skipped far from it.
    pub fn update_gravity(&mut self, accel_mps2: &Vector3<f64>) -> Result<f64, UpdateError> {
        let dev = libm::fabs(accel_mps2.norm() - GRAVITY_MPS2);
        if dev > self.params.gravity_max_dev_mps2 {
            return self.recorded(AidSource::Gravity, &[], Err(UpdateError::NotApplicable));
        }
        let rate = self.last_gyro_body_radps.norm();
        let sigma = self.params.gravity_sigma_mps2
            + self.params.gravity_sigma_per_dev * dev
            + self.params.gravity_sigma_per_rate * rate;
        self.update_gravity_with_sigma(accel_mps2, sigma)
    }

    /// Gravity-direction update with a given noise (1σ, m/s²), e.g. at detected rest.
    pub fn update_gravity_with_sigma(
        &mut self,
        accel_mps2: &Vector3<f64>,
        sigma: f64,
    ) -> Result<f64, UpdateError> {
        let (predicted, h) = self.gravity_model();
        let r = accel_mps2 - predicted;
        let rn = Matrix3::identity() * (sigma * sigma);
        let result = self.update(&r, &h, &rn, self.params.gate_chi2_3);
        self.recorded(AidSource::Gravity, r.as_slice(), result)
    }

    /// The accelerometer-at-rest model: the predicted specific force (gravity seen in the
    /// body frame plus the bias) and its Jacobian with respect to the error state.
    pub fn gravity_model(&self) -> (Vector3<f64>, SMatrix<f64, 3, N>) {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let up_body = rot.transpose() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let mut h = SMatrix::<f64, 3, N>::zeros();
        h.fixed_view_mut::<3, 3>(0, ATT).copy_from(&skew(&up_body));
        h.fixed_view_mut::<3, 3>(0, ACCEL_BIAS)
            .copy_from(&Matrix3::identity());
        (up_body + self.x.accel_bias_mps2, h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn the_gravity_update_jacobian_matches_finite_differences() {
        let x = some_state();
        let model_at =
            |s: &NominalState| Eskf::new(FilterParams::default(), *s, &sigma0()).gravity_model();
        let numeric = numeric_jacobian(&x, |s| model_at(s).0);
        let (_, analytic) = model_at(&x);
        assert!(
            (numeric - analytic).abs().max() < 1e-6,
            "{numeric} vs {analytic}"
        );
    }

    #[test]
    fn far_from_quasi_static_the_update_is_not_applicable_recorded_and_changes_nothing() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        let before = (f.x, f.p);
        // 2 g: an impact, not gravity.
        let r = f.update_gravity(&Vector3::new(0.0, 0.0, 2.0 * GRAVITY_MPS2));
        assert_eq!(r, Err(UpdateError::NotApplicable));
        assert_eq!((f.x, f.p), before);
        let g = f.status.get(AidSource::Gravity);
        assert_eq!((g.not_applicable, g.fused, g.innovation_dim), (1, 0, 0));
        assert!(g.nis.is_nan() && g.last_fused_ns.is_none());
    }

    #[test]
    fn a_still_accelerometer_is_fused_with_its_innovation_recorded() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        f.set_time_ns(5);
        let a = Vector3::new(0.1, 0.0, GRAVITY_MPS2);
        let nis = f.update_gravity(&a).unwrap();
        let g = f.status.get(AidSource::Gravity);
        assert_eq!((g.fused, g.last_fused_ns, g.nis), (1, Some(5), nis));
        // At level with no bias the predicted specific force is (0, 0, g).
        assert!((g.innovation[0] - 0.1).abs() < 1e-12 && g.innovation[2].abs() < 1e-12);
    }
}
