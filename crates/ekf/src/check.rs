//! The filter's own health: whether its state and covariance can still be used.
//!
//! Contract: [`Eskf::check`] refuses a nominal state with a non-finite element, a variance
//! (a diagonal element of P) that is not finite and positive, and a gyro scale stage whose
//! estimate is not finite or beyond ±[`MAX_GYRO_SCALE`]; allocation-free, about 50 (15
//! states) to 58 (19) comparisons, 12 more with the stage (it runs every cycle: reading all
//! of P measured 0.35 µs a cycle, a tenth of the cycle). A NaN or Inf off the diagonal is refused within a few predictions: Φ P Φᵀ
//! spreads it onto the diagonal (the variance floor leaves a NaN a NaN), and an update that
//! uses it spoils the state, which is refused at once. The owner decides what to do (the
//! estimator publishes INVALID and starts the filter again from its best measurement).

use crate::Eskf;

/// Why the filter's state is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NumericFault {
    /// An element of the nominal state (attitude, position, velocity, biases) is NaN or ±Inf.
    NonFiniteState,
    /// A variance (a diagonal element of P) is NaN or ±Inf.
    NonFiniteCovariance,
    /// A variance (a diagonal element of P) is zero or negative.
    NonPositiveVariance,
    /// The gyro scale stage's estimate is not finite or beyond ±[`MAX_GYRO_SCALE`], or its
    /// variance is not finite and positive.
    GyroScale,
}

/// The largest gyro scale error the stage's estimate may reach (a fraction): no MEMS gyro's
/// scale is off by a fifth; beyond it the stage has diverged.
pub const MAX_GYRO_SCALE: f64 = 0.2;

impl<const N: usize> Eskf<N> {
    /// Checks the state and the covariance (see the module's contract).
    pub fn check(&self) -> Result<(), NumericFault> {
        let x = &self.x;
        let q = x.world_from_body.quaternion();
        let state_finite = q.coords.iter().all(|v| v.is_finite())
            && x.pos_world_m
                .iter()
                .chain(x.vel_world_mps.iter())
                .chain(x.gyro_bias_radps.iter())
                .chain(x.accel_bias_mps2.iter())
                .chain(self.feet.pos_world_m.iter().flatten())
                .all(|v| v.is_finite());
        if !state_finite {
            return Err(NumericFault::NonFiniteState);
        }
        let diagonal = self.p.diagonal();
        if !diagonal.iter().all(|v| v.is_finite()) {
            return Err(NumericFault::NonFiniteCovariance);
        }
        if !diagonal.iter().all(|v| *v > 0.0) {
            return Err(NumericFault::NonPositiveVariance);
        }
        if let Some(s) = self.gyro_scale.as_ref() {
            if !s.is_plausible(MAX_GYRO_SCALE) {
                return Err(NumericFault::GyroScale);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn a_healthy_filter_passes_and_each_kind_of_damage_is_named() {
        let f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        assert_eq!(f.check(), Ok(()));
        let mut g = f.clone();
        g.x.vel_world_mps.y = f64::NAN;
        assert_eq!(g.check(), Err(NumericFault::NonFiniteState));
        let mut g = f.clone();
        g.x.world_from_body =
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        assert_eq!(g.check(), Err(NumericFault::NonFiniteState));
        let mut g = f.clone();
        g.p[(POS + 1, POS + 1)] = f64::NAN;
        assert_eq!(g.check(), Err(NumericFault::NonFiniteCovariance));
        let mut g = f.clone();
        g.p[(VEL, VEL)] = 0.0;
        assert_eq!(g.check(), Err(NumericFault::NonPositiveVariance));
    }

    #[test]
    fn a_nan_off_the_diagonal_reaches_the_diagonal_and_is_refused_within_four_predictions() {
        for (i, j) in [
            (POS, GYRO_BIAS + 2),
            (GYRO_BIAS, ACCEL_BIAS + 1),
            (ATT + 2, VEL),
        ] {
            let mut f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
            f.p[(i, j)] = f64::NAN;
            f.p[(j, i)] = f64::NAN;
            let refused = (1..=4).find(|_| {
                f.predict(
                    &Vector3::new(0.1, -0.2, 0.3),
                    &Vector3::new(0.5, 0.2, 9.0),
                    0.001,
                );
                f.check() == Err(NumericFault::NonFiniteCovariance)
            });
            assert!(refused.is_some(), "P[{i},{j}] = NaN passed 4 predictions");
        }
    }

    #[test]
    fn a_nan_measurement_is_refused_and_leaves_the_filter_healthy() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        assert!(f.update_gravity(&Vector3::new(f64::NAN, 0.0, 9.8)).is_err());
        let leg = StanceLeg {
            hip_body_m: Vector3::new(0.2, 0.0, 0.0),
            angle_body_rad: f64::NAN,
            angle_rate_body_radps: 0.0,
            length_m: 0.3,
            length_rate_mps: 0.0,
        };
        assert!(f.update_stance_leg(&leg).is_err());
        f.predict(
            &Vector3::zeros(),
            &Vector3::new(0.0, 0.0, GRAVITY_MPS2),
            0.001,
        );
        assert_eq!(f.check(), Ok(()));
    }
}
