//! Initialisation and re-initialisation: static alignment, and the resets from a trusted
//! measurement.
//!
//! Contract: a reset sets the state blocks it names and re-inflates their covariance,
//! decorrelated from the rest of the state (and, with the gyro scale stage, from the scale
//! error: their sensitivity rows are cleared); P stays exactly symmetric, its diagonal in
//! [floor, ceiling].

use nalgebra::{UnitQuaternion, Vector3};

use crate::state::idx::{ATT, POS, VEL};
use crate::Eskf;

impl<const N: usize> Eskf<N> {
    /// A reset moves the body, not the feet placed under the old one: they are placed again
    /// where the kinematics put them at their next stance cycle (not distrusted).
    fn unplace_feet(&mut self) {
        self.feet.stance = [false; 2];
    }

    /// Re-initialises the attitude from a trusted one (motion capture), with its covariance
    /// re-inflated and decorrelated from the rest of the state.
    pub fn reset_attitude(&mut self, world_from_body: &UnitQuaternion<f64>, att_sigma_rad: f64) {
        self.x.world_from_body = *world_from_body;
        self.unplace_feet();
        for i in ATT..ATT + 3 {
            for j in 0..N {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
            self.p[(i, i)] = att_sigma_rad * att_sigma_rad;
        }
        if let Some(s) = self.gyro_scale.as_mut() {
            s.forget_rows(ATT, 3);
        }
        self.condition();
    }

    /// Re-initialises position and velocity from a trusted position (the thesis's reset,
    /// done properly): the state jumps, and its covariance rows are re-inflated and
    /// decorrelated so the filter neither over-trusts the old velocity nor the new fix.
    pub fn reset_position(
        &mut self,
        pos_world_m: &Vector3<f64>,
        pos_sigma_m: f64,
        vel_sigma_mps: f64,
    ) {
        self.x.pos_world_m = *pos_world_m;
        self.unplace_feet();
        for i in POS..VEL + 3 {
            for j in 0..N {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
        }
        for i in 0..3 {
            self.p[(POS + i, POS + i)] = pos_sigma_m * pos_sigma_m;
            self.p[(VEL + i, VEL + i)] = vel_sigma_mps * vel_sigma_mps;
        }
        if let Some(s) = self.gyro_scale.as_mut() {
            s.forget_rows(POS, 6);
        }
        self.condition();
    }
}

/// Static alignment: attitude (roll, pitch) from the mean specific force, yaw given.
pub fn align_from_accel(mean_accel_mps2: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let a = mean_accel_mps2;
    let roll = libm::atan2(a.y, a.z);
    let pitch = libm::atan2(-a.x, libm::sqrt(a.y * a.y + a.z * a.z));
    UnitQuaternion::from_euler_angles(roll, pitch, yaw_rad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn static_alignment_recovers_roll_and_pitch_from_the_specific_force() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.25, 0.0);
        let f_body = q.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let est = align_from_accel(&f_body, 0.0);
        assert!(est.angle_to(&q) < 1e-12);
    }
}
