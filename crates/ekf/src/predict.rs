//! Prediction: one IMU sample propagates the nominal state and the covariance.
//!
//! Contract: the nominal state is integrated over the sample's interval (see
//! [`ImuSampling`]); the covariance by Φ P Φᵀ + Q with Φ = I + F·dt (first order, but the
//! attitude block to second order: [`crate::attitude_rate_matrix`]), exactly symmetric
//! afterwards; a clipped gyro or accelerometer axis makes the
//! state along it uncertain by the configured excess; with instantaneous samples a change of
//! specific force between them makes the velocity along it uncertain by the share the
//! trapezoid may miss (`accel_step_fraction`); with `linear_accel_velocity_noise_rts` the
//! velocity's noise grows with the linear acceleration; with the gyro scale stage
//! ([`crate::gyro_scale`]) the filter runs on the rates its scale corrects and the stage's
//! sensitivity is propagated with the same Φ; a step outside (0, 1) s is ignored.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::kernels::propagate_covariance;
use crate::state::idx::{
    ACCEL_BIAS, ATT, DIM, FOOT_BACK, FOOT_FRONT, GYRO_BIAS, LEGGED_DIM, POS, VEL,
};
use crate::{attitude_rate_matrix, skew, Eskf, ImuSampling, GRAVITY_MPS2};

impl<const N: usize> Eskf<N> {
    /// Propagates by `dt_s` with one IMU sample (body-frame rate and specific force).
    pub fn predict(&mut self, gyro_radps: &Vector3<f64>, accel_mps2: &Vector3<f64>, dt_s: f64) {
        self.predict_with(gyro_radps, accel_mps2, dt_s, false);
    }

    /// The measured rate and the specific force over the interval the next prediction with
    /// this sample integrates (see [`ImuSampling`]): the sample's, or with instantaneous
    /// samples the mean with the one before.
    fn interval_means(
        &self,
        gyro_radps: &Vector3<f64>,
        accel_mps2: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        match (self.params.imu_sampling, self.last_input) {
            (ImuSampling::Instantaneous, Some((g0, a0))) => {
                ((g0 + gyro_radps) * 0.5, (a0 + accel_mps2) * 0.5)
            }
            _ => (*gyro_radps, *accel_mps2),
        }
    }

    /// A measured rate with the scale stage's current estimate taken out (itself without
    /// the stage).
    pub fn corrected_rate(&self, gyro_radps: &Vector3<f64>) -> Vector3<f64> {
        self.gyro_scale()
            .map_or(*gyro_radps, |s| crate::gyro_scale::unscaled(gyro_radps, &s))
    }

    /// The body rate and specific force the next prediction with this sample integrates and
    /// propagates the covariance with (Φ's ω and a, [`crate::smoothing::transition`]): over
    /// the interval, the rate corrected by the scale stage, both less their biases. What a
    /// smoother needs to rebuild the Φ the filter applied.
    pub fn interval_inputs(
        &self,
        gyro_radps: &Vector3<f64>,
        accel_mps2: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (g, a) = self.interval_means(gyro_radps, accel_mps2);
        // (Linear in the rate: the corrected mean is the mean of the corrected rates.)
        (
            self.corrected_rate(&g) - self.x.gyro_bias_radps,
            a - self.x.accel_bias_mps2,
        )
    }

    /// As [`Eskf::predict`]; `accel_saturated` marks a sample the sensor flagged as clipped:
    /// along each accelerometer axis at the end of its range (`accel_range_mps2`) the true
    /// specific force is unknown, so the velocity uncertainty along that axis grows by
    /// `saturated_accel_sigma_mps2` for that sample; the axes within range are still
    /// measured. A flagged sample with no axis at either range (a range misconfigured) gets
    /// it along all three.
    pub fn predict_with(
        &mut self,
        gyro_radps: &Vector3<f64>,
        accel_mps2: &Vector3<f64>,
        dt_s: f64,
        accel_saturated: bool,
    ) {
        if !(dt_s > 0.0 && dt_s < 1.0) {
            return;
        }
        // The rate and specific force over the interval (see [`ImuSampling`]).
        // With instantaneous samples also the change of specific force since the last
        // sample, for the trapezoid's noise.
        let (gyro_mean, _) = self.interval_means(gyro_radps, accel_mps2);
        let step = match (self.params.imu_sampling, self.last_input) {
            (ImuSampling::Instantaneous, Some((_, a0))) => {
                (self.params.accel_step_fraction > 0.0).then(|| accel_mps2 - a0)
            }
            _ => None,
        };
        let (w, a) = self.interval_inputs(gyro_radps, accel_mps2);
        self.last_gyro_body_radps = self.corrected_rate(gyro_radps) - self.x.gyro_bias_radps;
        self.last_input = Some((*gyro_radps, *accel_mps2));
        self.last_gyro_measured_radps = *gyro_radps;
        let r = self.x.world_from_body.to_rotation_matrix().into_inner();
        if let Some(s) = self.gyro_scale.as_mut() {
            s.predict(&w, &a, &r, &gyro_mean, dt_s);
        }
        let g = Vector3::new(0.0, 0.0, -GRAVITY_MPS2);
        let acc_world = r * a + g;
        self.x.pos_world_m += self.x.vel_world_mps * dt_s + acc_world * (0.5 * dt_s * dt_s);
        self.x.vel_world_mps += acc_world * dt_s;
        self.x.world_from_body = UnitQuaternion::new_normalize(
            *(self.x.world_from_body * UnitQuaternion::from_scaled_axis(w * dt_s)).quaternion(),
        );

        // Φ = I + F·dt, its attitude block to second order (`attitude_rate_matrix`); Φ P Φᵀ
        // by blocks, F being sparse.
        let (w_skew, v_th, v_ba) = (attitude_rate_matrix(&w, dt_s), -r * skew(&a), -r);
        if self.dim < N {
            propagate_covariance::<N, { DIM }>(&mut self.p, &w_skew, &v_th, &v_ba, dt_s);
        } else {
            propagate_covariance::<N, N>(&mut self.p, &w_skew, &v_th, &v_ba, dt_s);
        }

        let pr = &self.params;
        let qg = pr.gyro_noise_radps_rthz * pr.gyro_noise_radps_rthz * dt_s;
        let qa = pr.accel_noise_mps2_rthz * pr.accel_noise_mps2_rthz * dt_s;
        let qbg = pr.gyro_bias_walk_radps2_rthz * pr.gyro_bias_walk_radps2_rthz * dt_s;
        let qba = pr.accel_bias_walk_mps3_rthz * pr.accel_bias_walk_mps3_rthz * dt_s;
        // A clipped gyro axis: the angle about it is uncertain by (unknown excess rate)·dt.
        let clip = 0.999 * pr.gyro_range_radps;
        let mut gyro_clipped = false;
        for i in 0..3 {
            if libm::fabs(gyro_radps[i]) >= clip {
                let q = pr.saturated_gyro_sigma_radps * dt_s;
                self.p[(ATT + i, ATT + i)] += q * q;
                gyro_clipped = true;
            }
        }
        // A clipped accelerometer axis: the velocity along it (world: R eᵢ) is uncertain by
        // (unknown excess specific force)·dt.
        let mut impulse = Matrix3::zeros();
        if accel_saturated {
            let clip = 0.999 * pr.accel_range_mps2;
            let at_range = |i: usize| libm::fabs(accel_mps2[i]) >= clip;
            let none_at_range = !(at_range(0) || at_range(1) || at_range(2));
            let qs = pr.saturated_accel_sigma_mps2 * pr.saturated_accel_sigma_mps2 * dt_s * dt_s;
            for i in 0..3 {
                if at_range(i) || (none_at_range && !gyro_clipped) {
                    let col = r.column(i).into_owned();
                    impulse += col * col.transpose() * qs;
                }
            }
        }
        // A specific force that changed between the samples may have stepped anywhere in
        // the interval, the trapezoid integrating it as a ramp: up to half the change is
        // missed (world: R Δa), as velocity noise along it.
        if let Some(da) = step {
            let dw = r * da * (pr.accel_step_fraction * dt_s);
            impulse += dw * dw.transpose();
        }
        if impulse != Matrix3::zeros() {
            add_velocity_impulse(&mut self.p, &impulse, dt_s);
        }
        // (Only when set: 0 · a non-finite force would be NaN.)
        let ql = if pr.linear_accel_velocity_noise_rts > 0.0 {
            let sd = pr.linear_accel_velocity_noise_rts * acc_world.norm();
            sd * sd * dt_s
        } else {
            0.0
        };
        for i in 0..3 {
            self.p[(ATT + i, ATT + i)] += qg;
            self.p[(VEL + i, VEL + i)] += qa + ql;
            self.p[(POS + i, POS + i)] += qa * dt_s * dt_s * 0.25;
            self.p[(GYRO_BIAS + i, GYRO_BIAS + i)] += qbg;
            self.p[(ACCEL_BIAS + i, ACCEL_BIAS + i)] += qba;
        }
        // The legged filter's stance feet may wander (a slow slip).
        if self.dim >= LEGGED_DIM {
            let qf = pr.foot_walk_m_rthz * pr.foot_walk_m_rthz * dt_s;
            for (i, start) in [FOOT_BACK, FOOT_FRONT].into_iter().enumerate() {
                if self.feet.stance[i] {
                    // Carried by a treadmill's belt.
                    self.feet.pos_world_m[i][0] -= pr.belt_speed_mps * dt_s;
                    self.p[(start, start)] += qf;
                    self.p[(start + 1, start + 1)] += qf;
                }
            }
        }
        self.clamp_diagonal();
    }
}

/// Adds the covariance of a velocity impulse spread over the interval (`cov_world`, world
/// frame): velocity by it, position by it · dt²/4, and their cross-covariance by it · dt/2.
/// Made exactly symmetric first, so P stays exactly symmetric.
fn add_velocity_impulse<const N: usize>(
    p: &mut crate::MatN<N>,
    cov_world: &Matrix3<f64>,
    dt_s: f64,
) {
    let mut c = *cov_world;
    for a in 0..3 {
        for b in a + 1..3 {
            c[(b, a)] = c[(a, b)];
        }
    }
    let (half, quarter) = (dt_s * 0.5, dt_s * dt_s * 0.25);
    for a in 0..3 {
        for b in 0..3 {
            let v = c[(a, b)];
            p[(VEL + a, VEL + b)] += v;
            p[(POS + a, POS + b)] += v * quarter;
            p[(POS + a, VEL + b)] += v * half;
            p[(VEL + b, POS + a)] += v * half;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn a_fast_rotation_adds_only_the_gyro_noise_to_the_attitude_variance() {
        // 14 rad/s about a tilted axis at 285 Hz for 2 s, no update: the attitude variance
        // is the initial one plus the gyro's noise (its trace: 3·σ₀² + 3·q_g·t). The first
        // order transition made the trace about 3× (the two axes across the rate grow by
        // (1 + |ω·dt|²) per step).
        let params = FilterParams {
            gyro_range_radps: 30.0,
            ..FilterParams::default()
        };
        let mut f = Eskf::new(params, at_rest(), &sigma0());
        // No bias uncertainty: its coupling into the attitude is not what is checked.
        for i in 0..3 {
            for j in 0..15 {
                f.p[(GYRO_BIAS + i, j)] = 0.0;
                f.p[(j, GYRO_BIAS + i)] = 0.0;
            }
        }
        f.params.gyro_bias_walk_radps2_rthz = 0.0;
        let trace0: f64 = (0..3).map(|i| f.p[(ATT + i, ATT + i)]).sum();
        let (dt, w) = (1.0 / 285.0, Vector3::new(8.0, -6.0, 9.7));
        let n = 570;
        for _ in 0..n {
            f.predict(&w, &Vector3::new(0.0, 0.0, GRAVITY_MPS2), dt);
        }
        let trace: f64 = (0..3).map(|i| f.p[(ATT + i, ATT + i)]).sum();
        let q = params.gyro_noise_radps_rthz.powi(2) * dt * n as f64;
        let expected = trace0 + 3.0 * q;
        assert!(
            (trace / expected - 1.0).abs() < 0.01,
            "{trace} vs {expected} (σ₀² trace {trace0})"
        );
    }

    /// The Φ `smoothing::transition` builds for one prediction from `x`.
    fn transition_at(
        x: &NominalState,
        gyro: &Vector3<f64>,
        accel: &Vector3<f64>,
        dt: f64,
    ) -> Mat15 {
        let r = x.world_from_body.to_rotation_matrix().into_inner();
        crate::smoothing::transition(
            &(gyro - x.gyro_bias_radps),
            &(accel - x.accel_bias_mps2),
            &r,
            dt,
        )
    }

    #[test]
    fn the_error_state_transition_is_the_numerical_linearisation_of_the_nominal_propagation() {
        // Φ[:, j] = ∂(f(x ⊞ ε eⱼ) ⊟ f(x)) / ∂ε by central differences, f one prediction.
        let x = some_state();
        let (gyro, accel, dt) = (
            Vector3::new(1.5, -2.0, 0.8),
            Vector3::new(1.0, 2.0, 9.5),
            0.001,
        );
        let propagate = |s: &NominalState| {
            let mut f = Eskf::new(FilterParams::default(), *s, &sigma0());
            f.predict(&gyro, &accel, dt);
            f.x
        };
        let after = propagate(&x);
        let numeric = numeric_jacobian::<15>(&x, |s| {
            crate::smoothing::error_between(&propagate(s), &after)
        });
        let phi = transition_at(&x, &gyro, &accel, dt);
        // Φ leaves out the position's second-order terms (½ |a| dt² ≈ 5e-6 through the
        // attitude, ½ dt² through the accelerometer bias) and the gyro bias's rotation over
        // the step (½ |ω| dt² ≈ 1.3e-6); the entries it has are dt (1e-3) and |a| dt (1e-2),
        // so a wrong sign or a missing first-order term shows far above 2e-5. (The attitude
        // block's second-order part, ~3e-6 here, is below this test's resolution:
        // `attitude_rate_matrix` has its own.)
        let worst = (numeric - phi).abs().max();
        assert!(
            worst < 2e-5,
            "Φ differs from the numerical linearisation by {worst}\n{}",
            numeric - phi
        );
        assert!(
            (numeric - Mat15::identity()).abs().max() > 5e-3,
            "the step moved nothing"
        );
    }

    #[test]
    fn the_prediction_propagates_the_covariance_by_the_transition_the_smoothers_use() {
        // The smoothers (RTS, fixed lag) and the gyro scale stage rebuild Φ with
        // `smoothing::transition`: it must be the Φ the prediction applied.
        let x = NominalState {
            world_from_body: UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0),
            vel_world_mps: Vector3::new(0.5, -0.1, 0.2),
            gyro_bias_radps: Vector3::new(0.01, -0.02, 0.005),
            accel_bias_mps2: Vector3::new(0.05, 0.0, -0.03),
            ..at_rest()
        };
        let params = FilterParams {
            gyro_range_radps: 30.0,
            ..FilterParams::default()
        };
        let mut f = Eskf::new(params, x, &sigma0());
        let p0 = f.p;
        let (gyro, accel, dt) = (
            Vector3::new(6.0, -9.0, 4.0),
            Vector3::new(1.0, 2.0, 9.0),
            0.0035,
        );
        f.predict(&gyro, &accel, dt);
        let phi = transition_at(&x, &gyro, &accel, dt);
        let mut expected = phi * p0 * phi.transpose();
        let q = |sigma: f64| sigma * sigma * dt;
        for i in 0..3 {
            expected[(ATT + i, ATT + i)] += q(params.gyro_noise_radps_rthz);
            expected[(VEL + i, VEL + i)] += q(params.accel_noise_mps2_rthz);
            expected[(POS + i, POS + i)] += q(params.accel_noise_mps2_rthz) * dt * dt * 0.25;
            expected[(GYRO_BIAS + i, GYRO_BIAS + i)] += q(params.gyro_bias_walk_radps2_rthz);
            expected[(ACCEL_BIAS + i, ACCEL_BIAS + i)] += q(params.accel_bias_walk_mps3_rthz);
        }
        let worst = (f.p - expected).abs().max();
        assert!(worst < 1e-12, "{worst}");
    }

    #[test]
    fn a_step_of_specific_force_between_instant_samples_makes_the_velocity_along_it_uncertain() {
        let x = NominalState {
            world_from_body: UnitQuaternion::from_euler_angles(0.1, 0.4, -0.3),
            ..at_rest()
        };
        let params = |fraction: f64| FilterParams {
            imu_sampling: ImuSampling::Instantaneous,
            accel_step_fraction: fraction,
            ..FilterParams::default()
        };
        let (dt, gravity) = (0.001, Vector3::new(0.0, 0.0, GRAVITY_MPS2));
        let step = Vector3::new(4.0, 0.0, -2.0);
        // The same two samples' covariance with the fraction and without it.
        let after = |fraction: f64, second: Vector3<f64>| {
            let mut f = Eskf::new(params(fraction), x, &sigma0());
            f.predict(&Vector3::zeros(), &gravity, dt);
            f.predict(&Vector3::zeros(), &second, dt);
            f.p
        };
        let added = after(0.5, gravity + step) - after(0.0, gravity + step);
        // Half the change over the interval, in the world frame (the attitude before the
        // sample: the rate is zero), along the change only.
        let dv = x.world_from_body * step * (0.5 * dt);
        let vel = dv * dv.transpose();
        let block = |m: &Mat15, r: usize, c: usize| m.fixed_view::<3, 3>(r, c).into_owned();
        // Relative to the expected blocks (the difference of two covariances rounds).
        let close = |got: Matrix3<f64>, want: Matrix3<f64>| {
            let err = (got - want).abs().max() / want.abs().max();
            assert!(err < 1e-6, "{got} vs {want}: relative {err}");
        };
        close(block(&added, VEL, VEL), vel);
        close(block(&added, POS, POS), vel * (dt * dt * 0.25));
        close(block(&added, POS, VEL), vel * (dt * 0.5));
        assert!(block(&added, ATT, ATT).abs().max() == 0.0);
        let p = after(0.5, gravity + step);
        assert_eq!(p, p.transpose(), "P must stay exactly symmetric");
        // A constant specific force adds nothing: the trapezoid is exact for it.
        assert_eq!(after(0.5, gravity), after(0.0, gravity));
        // Nor do samples that are interval means, whatever the fraction.
        let mean = |fraction: f64| {
            let mut f = Eskf::new(
                FilterParams {
                    imu_sampling: ImuSampling::IntervalMean,
                    ..params(fraction)
                },
                x,
                &sigma0(),
            );
            f.predict(&Vector3::zeros(), &gravity, dt);
            f.predict(&Vector3::zeros(), &(gravity + step), dt);
            f.p
        };
        assert_eq!(mean(0.5), mean(0.0));
    }

    #[test]
    fn a_clipped_gyro_axis_makes_the_angle_about_it_uncertain() {
        let mut clipped = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        let mut normal = clipped.clone();
        let range = clipped.params.gyro_range_radps;
        let accel = Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        for _ in 0..100 {
            clipped.predict(&Vector3::new(0.0, range, 0.0), &accel, 0.001);
            normal.predict(&Vector3::new(0.0, 0.9 * range, 0.0), &accel, 0.001);
        }
        // About y: 100 samples of 5 rad/s · 1 ms of unknown rate add (0.005 rad)² each.
        let extra = clipped.p[(ATT + 1, ATT + 1)] - normal.p[(ATT + 1, ATT + 1)];
        assert!(
            (extra / (100.0 * 0.005f64.powi(2)) - 1.0).abs() < 0.2,
            "{extra}"
        );
        // About x and z: nothing clipped, nothing added beyond the coupling of the motion.
        assert!((clipped.p[(ATT, ATT)] - normal.p[(ATT, ATT)]).abs() < 0.1 * extra);
        assert!((clipped.p[(ATT + 2, ATT + 2)] - normal.p[(ATT + 2, ATT + 2)]).abs() < 0.1 * extra);
    }

    #[test]
    fn a_clipped_accelerometer_axis_makes_the_velocity_along_it_uncertain_and_no_other() {
        // Pitched by 0.5 rad: the body z axis is not the world's, so the added velocity
        // uncertainty must follow it.
        let x = NominalState {
            world_from_body: UnitQuaternion::from_euler_angles(0.0, 0.5, 0.0),
            ..at_rest()
        };
        let base = Eskf::new(FilterParams::default(), x, &sigma0());
        let range = base.params.accel_range_mps2;
        let after = |az: f64, flagged: bool| {
            let mut f = base.clone();
            f.predict_with(
                &Vector3::zeros(),
                &Vector3::new(0.1, 0.0, az),
                0.001,
                flagged,
            );
            f.cov_of(Block::Vel)
        };
        let per_axis = (500.0f64 * 0.001).powi(2);
        // z at the end of its range, flagged: the velocity along the body z axis only.
        let added = after(range, true) - after(range, false);
        let body_z = x.world_from_body * Vector3::z();
        let expected = body_z * body_z.transpose() * per_axis;
        assert!(
            (added - expected).abs().max() < 1e-12,
            "{added}\nvs\n{expected}"
        );
        // Flagged with no axis at either range (a range misconfigured): all three axes.
        let added = after(0.5 * range, true) - after(0.5 * range, false);
        let expected = Matrix3::identity() * per_axis;
        assert!(
            (added - expected).abs().max() < 1e-12,
            "{added}\nvs\n{expected}"
        );
    }
}
