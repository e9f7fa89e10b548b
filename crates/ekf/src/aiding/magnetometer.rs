//! Heading from a magnetometer: the horizontal part of the field, seen in the world frame,
//! points to magnetic north (+y of an east-north-up world).
//!
//! Contract: only heading is corrected (the Jacobian is projected onto rotations about the
//! world vertical); the field's inclination and magnitude are not used, so a disturbed field
//! can tilt nothing. A (nearly) vertical field is not applicable. Records
//! [`AidSource::Magnetometer`].

use nalgebra::{SMatrix, SVector, Vector3};

use crate::state::idx::ATT;
use crate::{skew, AidSource, Eskf, UpdateError};

impl<const N: usize> Eskf<N> {
    /// Heading update from a magnetometer: the horizontal part of the field, seen in the world
    /// frame, points to magnetic north (+y of an east-north-up world). Only heading is
    /// corrected; the field's inclination and magnitude are not used, so a disturbed field can
    /// only tilt nothing. `sigma_rad` is the heading noise (1σ).
    pub fn update_heading_from_magnetometer(
        &mut self,
        mag_body: &Vector3<f64>,
        sigma_rad: f64,
    ) -> Result<f64, UpdateError> {
        let Some((r, h)) = self.magnetic_heading_measurement(mag_body) else {
            return self.recorded(
                AidSource::Magnetometer,
                &[],
                Err(UpdateError::NotApplicable),
            );
        };
        let rn = SMatrix::<f64, 1, 1>::new(sigma_rad * sigma_rad);
        let result = self.update(&r, &h, &rn, self.params.gate_chi2_1);
        self.recorded(AidSource::Magnetometer, r.as_slice(), result)
    }

    /// The residual and Jacobian [`Eskf::update_heading_from_magnetometer`] applies: the
    /// heading information only, the Jacobian projected onto rotations about the world
    /// vertical (in the body frame, Rᵀ e_z), so the field cannot tilt the estimate. `None`
    /// when the field is (nearly) vertical.
    pub fn magnetic_heading_measurement(
        &self,
        mag_body: &Vector3<f64>,
    ) -> Option<(SVector<f64, 1>, SMatrix<f64, 1, N>)> {
        let (psi, h) = self.magnetic_heading_model(mag_body)?;
        let up_body = self.x.world_from_body.inverse() * Vector3::z();
        let h_th = Vector3::new(h[(0, ATT)], h[(0, ATT + 1)], h[(0, ATT + 2)]);
        let h_yaw = up_body * h_th.dot(&up_body);
        let mut h = SMatrix::<f64, 1, N>::zeros();
        for j in 0..3 {
            h[(0, ATT + j)] = h_yaw[j];
        }
        Some((SVector::<f64, 1>::new(-psi), h))
    }

    /// The magnetic heading model: the angle of the field's horizontal part from north
    /// (`atan2(h_east, h_north)`) and its Jacobian; `None` when the field is (nearly) vertical.
    pub fn magnetic_heading_model(
        &self,
        mag_body: &Vector3<f64>,
    ) -> Option<(f64, SMatrix<f64, 1, N>)> {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let h = rot * mag_body;
        let n2 = h.x * h.x + h.y * h.y;
        if !(n2 > 1e-6 * mag_body.norm_squared().max(1e-30)) {
            return None;
        }
        let psi = libm::atan2(h.x, h.y);
        // dh = −R [m]× δθ; dψ = (h_y dh_x − h_x dh_y) / (h_x² + h_y²).
        let dh = -(rot * skew(mag_body));
        let mut jac = SMatrix::<f64, 1, N>::zeros();
        for j in 0..3 {
            jac[(0, ATT + j)] = (h.y * dh[(0, j)] - h.x * dh[(1, j)]) / n2;
        }
        Some((psi, jac))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn the_magnetic_heading_jacobian_matches_finite_differences() {
        let x = some_state();
        let mag = Vector3::new(20.0, 5.0, -40.0);
        let model_at = |s: &NominalState| {
            Eskf::new(FilterParams::default(), *s, &sigma0())
                .magnetic_heading_model(&mag)
                .unwrap()
        };
        let numeric = numeric_jacobian(&x, |s| SVector::<f64, 1>::new(model_at(s).0));
        let (_, analytic) = model_at(&x);
        assert!(
            (numeric - analytic).abs().max() < 1e-6,
            "{numeric} vs {analytic}"
        );
    }
}
