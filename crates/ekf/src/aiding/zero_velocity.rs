//! A velocity pseudo-measurement in the world frame, e.g. zero velocity for a body that does
//! not travel.
//!
//! Contract: it bounds the integrated specific force, so persistent tilt errors (which
//! integrate into velocity) are corrected while short translational accelerations average
//! out; it is not gated (the caller decides when it holds). Records
//! [`AidSource::ZeroVelocity`].

use nalgebra::{Matrix3, Vector3};

use crate::state::idx::VEL;
use crate::{AidSource, Eskf, UpdateError};

impl<const N: usize> Eskf<N> {
    /// Velocity update (world frame) with noise `sigma_mps` (1σ) on each axis.
    pub fn update_velocity(
        &mut self,
        vel_world_mps: &Vector3<f64>,
        sigma_mps: f64,
    ) -> Result<f64, UpdateError> {
        let r = vel_world_mps - self.x.vel_world_mps;
        let rn = Matrix3::identity() * (sigma_mps * sigma_mps);
        let result = self.update_block3(VEL, &r, &rn, f64::INFINITY);
        self.recorded(AidSource::ZeroVelocity, r.as_slice(), result)
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn a_zero_velocity_measurement_pulls_the_velocity_by_the_kalman_gain_and_is_recorded() {
        let mut x = at_rest();
        x.vel_world_mps = Vector3::new(0.3, 0.0, 0.0);
        let mut f = Eskf::new(FilterParams::default(), x, &sigma0());
        f.set_time_ns(7);
        let p_vel = f.p[(VEL, VEL)];
        let sigma = 0.01;
        f.update_velocity(&Vector3::zeros(), sigma).unwrap();
        // One scalar axis, uncorrelated: v ← v − K v with K = P / (P + R).
        let expected = 0.3 * (1.0 - p_vel / (p_vel + sigma * sigma));
        assert!(
            (f.x.vel_world_mps.x - expected).abs() < 1e-12,
            "{}",
            f.x.vel_world_mps.x
        );
        let z = f.status.get(AidSource::ZeroVelocity);
        assert_eq!(
            (z.fused, z.last_fused_ns, z.innovation_dim),
            (1, Some(7), 3)
        );
        assert!((z.innovation[0] + 0.3).abs() < 1e-15);
    }
}
