//! The state at an IMU sample's stamp when the sensor's output lags the motion it measures
//! (its own filtering's group delay, or an offset between its clock and the stamp's).
//!
//! Contract: the filter runs on the samples as they come, so its state is the body's of τ
//! before the stamp. [`ahead`] carries a state forward by τ with the body rate and the
//! velocity it holds: the attitude turned by the rate, the position moved by the velocity;
//! the velocity and the biases as they are. It is for what is published, not for the
//! filter, whose state stays where its measurements are. τ = 0 returns the state as it is.

use nalgebra::{UnitQuaternion, Vector3};

use crate::NominalState;

/// `x` carried forward by `tau_s` with the bias-corrected body rate `body_rate_radps`.
pub fn ahead(x: &NominalState, body_rate_radps: &Vector3<f64>, tau_s: f64) -> NominalState {
    if tau_s == 0.0 {
        return *x;
    }
    NominalState {
        world_from_body: x.world_from_body
            * UnitQuaternion::from_scaled_axis(body_rate_radps * tau_s),
        pos_world_m: x.pos_world_m + x.vel_world_mps * tau_s,
        ..*x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn a_state_carried_ahead_has_turned_by_the_rate_and_moved_by_the_velocity_and_no_more() {
        let x = some_state();
        let rate = Vector3::new(0.5, -2.0, 8.0);
        let tau = 0.002;
        let y = ahead(&x, &rate, tau);
        // The body turned by rate·τ about its own axes.
        let turned = x.world_from_body.inverse() * y.world_from_body;
        assert!((turned.scaled_axis() - rate * tau).norm() < 1e-15);
        assert!((y.pos_world_m - (x.pos_world_m + x.vel_world_mps * tau)).norm() < 1e-15);
        assert_eq!(
            (y.vel_world_mps, y.gyro_bias_radps, y.accel_bias_mps2),
            (x.vel_world_mps, x.gyro_bias_radps, x.accel_bias_mps2)
        );
        assert_eq!(ahead(&x, &rate, 0.0), x);
    }
}
