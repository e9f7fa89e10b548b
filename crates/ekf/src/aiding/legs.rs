//! Stance legs: a foot in stance is on the ground (z = 0) and does not move (or moves with a
//! treadmill's belt, `belt_speed_mps`).
//!
//! Contract: one 3-D update per stance leg — the foot's height and its x, z velocity in the
//! world frame, predicted from the state, the encoders and the last body rate (bias- and,
//! with the gyro scale stage, scale-corrected at the prediction: the update then tells the
//! stage that it reads that rate) — with the configured height and velocity noise. Records
//! [`AidSource::StanceLeg`].

use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::state::idx::{ATT, GYRO_BIAS, POS, VEL};
use crate::{skew, AidSource, Eskf, UpdateError};

/// One stance leg as the encoders see it, body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StanceLeg {
    /// Hip position in the body frame, m.
    pub hip_body_m: Vector3<f64>,
    /// Leg angle relative to the body's −z axis, about +y, and its rate.
    pub angle_body_rad: f64,
    pub angle_rate_body_radps: f64,
    pub length_m: f64,
    pub length_rate_mps: f64,
}

impl StanceLeg {
    /// Hip→foot vector in the body frame.
    pub(crate) fn leg_body(&self) -> Vector3<f64> {
        let (s, c) = (
            libm::sin(self.angle_body_rad),
            libm::cos(self.angle_body_rad),
        );
        Vector3::new(-s, 0.0, -c) * self.length_m
    }

    /// The foot in the body frame, m.
    pub fn foot_body_m(&self) -> Vector3<f64> {
        self.hip_body_m + self.leg_body()
    }

    /// d/dt of the hip→foot vector in the body frame.
    fn leg_body_rate(&self) -> Vector3<f64> {
        let (s, c) = (
            libm::sin(self.angle_body_rad),
            libm::cos(self.angle_body_rad),
        );
        Vector3::new(-s, 0.0, -c) * self.length_rate_mps
            + Vector3::new(-c, 0.0, s) * (self.length_m * self.angle_rate_body_radps)
    }
}

impl<const N: usize> Eskf<N> {
    /// Stance-leg update: the foot is on the ground (z = 0) and does not move (x, z velocity).
    pub fn update_stance_leg(&mut self, leg: &StanceLeg) -> Result<f64, UpdateError> {
        let (predicted, h) = self.stance_leg_model(leg);
        // Measured: the foot on the ground (z = 0) and at rest (x, z velocity 0), or on a
        // treadmill moving with its belt (x velocity −belt).
        let r = Vector3::new(
            -predicted.x,
            -self.params.belt_speed_mps - predicted.y,
            -predicted.z,
        );
        let sh = self.params.leg_height_sigma_m * self.params.leg_height_sigma_m;
        let sv = self.params.leg_vel_sigma_mps * self.params.leg_vel_sigma_mps;
        let rn = Matrix3::from_diagonal(&Vector3::new(sh, sv, sv));
        // The model reads the corrected body rate: the scale stage's error reaches it
        // directly too.
        self.model_reads_rate = true;
        let result = self.update(&r, &h, &rn, self.params.gate_chi2_3);
        self.model_reads_rate = false;
        self.recorded(AidSource::StanceLeg, r.as_slice(), result)
    }

    /// The stance-leg measurement model at the current state: the predicted stance-foot
    /// height and x, z velocity (world frame), and its Jacobian with respect to the error
    /// state.
    pub fn stance_leg_model(&self, leg: &StanceLeg) -> (Vector3<f64>, SMatrix<f64, 3, N>) {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let r_foot_b = leg.hip_body_m + leg.leg_body();
        let u = self.last_gyro_body_radps.cross(&r_foot_b) + leg.leg_body_rate();
        let foot_z = self.x.pos_world_m.z + (rot * r_foot_b).z;
        let foot_v = self.x.vel_world_mps + rot * u;
        let mut h = SMatrix::<f64, 3, N>::zeros();
        // Height row: ∂/∂δp_z = 1, ∂/∂δθ = −e_zᵀ R [r]×.
        h[(0, POS + 2)] = 1.0;
        let hth = -(rot * skew(&r_foot_b));
        for j in 0..3 {
            h[(0, ATT + j)] = hth[(2, j)];
        }
        // Velocity rows (x, z): ∂/∂δv = I, ∂/∂δθ = −R [u]×, ∂/∂δb_g = R [r]×.
        let hvth = -(rot * skew(&u));
        let hvbg = rot * skew(&r_foot_b);
        for (row, axis) in [(1, 0), (2, 2)] {
            h[(row, VEL + axis)] = 1.0;
            for j in 0..3 {
                h[(row, ATT + j)] = hvth[(axis, j)];
                h[(row, GYRO_BIAS + j)] = hvbg[(axis, j)];
            }
        }
        (Vector3::new(foot_z, foot_v.x, foot_v.z), h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn the_stance_leg_jacobian_matches_finite_differences() {
        let x = some_state();
        let leg = moving_leg();
        let gyro_meas = Vector3::new(0.1, 1.5, -0.2);
        // The filter's own model, evaluated at perturbed states (the body rate it uses is the
        // measured rate minus the perturbed bias).
        let model_at = |s: &NominalState| {
            let mut f = Eskf::new(FilterParams::default(), *s, &sigma0());
            f.last_gyro_body_radps = gyro_meas - s.gyro_bias_radps;
            f.stance_leg_model(&leg)
        };
        let numeric = numeric_jacobian(&x, |s| model_at(s).0);
        let (_, analytic) = model_at(&x);
        assert!(
            (numeric - analytic).abs().max() < 1e-5,
            "{numeric}\nvs\n{analytic}"
        );
    }
}
