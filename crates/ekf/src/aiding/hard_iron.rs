//! A magnetometer's hard-iron offset, learned on line: a magnet that travels with the sensor
//! adds a field fixed in the body frame, so a reading is m = Rᵀ·f + b (f the field in the
//! world frame, b the offset in the body frame, R the attitude, world_from_body).
//!
//! Contract:
//! - [`HardIron::step`] takes each reading with the filter's attitude and updates a
//!   recursive least-squares estimate of (f, b), six unknowns that the reading is linear in
//!   for a known attitude, forgetting over `forget_s` (an offset that changes, a field that
//!   differs from place to place).
//! - b is separable from f only once the sensor has turned: [`HardIron::offset`] is `Some`
//!   only when every axis of b is known to within `max_sigma_ut`, and b is at least
//!   `min_offset_ut` (a magnet, not what a field that differs from place to place fits). The
//!   heading update then reads m − b ([`crate::orientation`]).
//! - The attitude's own error enters as reading noise (`noise_ut` covers it: 1° of a 45 µT
//!   field is 0.8 µT). Every reading given is learned from, a disturbed one too (the
//!   disturbance detector judges the reading with the offset taken out, so it comes after).
//!   Forgetting stops once P reaches the prior. Pure math, `no_std`, no clock.

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

/// Settings of [`HardIron`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HardIronParams {
    /// What is forgotten: the estimate's information decays with this time constant, s.
    pub forget_s: f64,
    /// The offset is used once its 1σ on every axis is below this, µT.
    pub max_sigma_ut: f64,
    /// 1σ of a reading about the model, µT (the sensor's noise and the attitude's error).
    pub noise_ut: f64,
    /// Prior 1σ of the offset, µT (a magnet 3 cm away adds hundreds).
    pub prior_sigma_ut: f64,
    /// An offset smaller than this is not taken out, µT: a field that differs from place to
    /// place and the attitude's errors fit a few µT of offset where there is no magnet (on
    /// BROAD's eight trials, 0.1–2.7 µT).
    pub min_offset_ut: f64,
}

impl Default for HardIronParams {
    fn default() -> Self {
        Self {
            forget_s: 60.0,
            max_sigma_ut: 1.0,
            noise_ut: 1.0,
            prior_sigma_ut: 100.0,
            min_offset_ut: 5.0,
        }
    }
}

/// The on-line estimate of the world field and the body-fixed offset.
#[derive(Debug, Clone, PartialEq)]
pub struct HardIron {
    params: HardIronParams,
    /// (f, b), µT.
    x: SVector<f64, 6>,
    p: SMatrix<f64, 6, 6>,
    started: bool,
}

impl HardIron {
    pub fn new(params: HardIronParams) -> Self {
        Self {
            params,
            x: SVector::zeros(),
            p: SMatrix::identity() * (params.prior_sigma_ut * params.prior_sigma_ut),
            started: false,
        }
    }

    /// One reading `mag_body_ut` at attitude `world_from_body`, `dt_s` after the one before.
    /// A reading that is not finite is not used.
    pub fn step(
        &mut self,
        mag_body_ut: &Vector3<f64>,
        world_from_body: &UnitQuaternion<f64>,
        dt_s: f64,
    ) {
        if !mag_body_ut.iter().all(|v| v.is_finite()) {
            return;
        }
        let body_from_world = world_from_body.inverse().to_rotation_matrix().into_inner();
        if !self.started {
            // The field starts as the first reading seen in the world frame, no offset.
            let f0 = world_from_body * mag_body_ut;
            self.x.fixed_rows_mut::<3>(0).copy_from(&f0);
            self.started = true;
        }
        // Forgetting inflates P, also in the directions a still or level sensor cannot
        // see: it stops at the prior, so a long stillness neither overflows P nor leaves it
        // more uncertain than at the start.
        let prior = self.params.prior_sigma_ut * self.params.prior_sigma_ut;
        if dt_s > 0.0 && self.params.forget_s > 0.0 && self.p.diagonal().max() < prior {
            self.p *= libm::exp(dt_s / self.params.forget_s);
        }
        let mut h = SMatrix::<f64, 3, 6>::zeros();
        h.fixed_view_mut::<3, 3>(0, 0).copy_from(&body_from_world);
        h.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&Matrix3::identity());
        let r = mag_body_ut - h * self.x;
        let ph = self.p * h.transpose();
        let s = h * ph + Matrix3::identity() * (self.params.noise_ut * self.params.noise_ut);
        let Some(s_chol) = s.cholesky() else {
            return;
        };
        let k = ph * s_chol.inverse();
        self.x += k * r;
        // Joseph form: P stays symmetric positive definite.
        let ikh = SMatrix::<f64, 6, 6>::identity() - k * h;
        let rn = Matrix3::identity() * (self.params.noise_ut * self.params.noise_ut);
        self.p = ikh * self.p * ikh.transpose() + k * rn * k.transpose();
    }

    /// The offset, once known to within `max_sigma_ut` on every axis and at least
    /// `min_offset_ut` in size.
    pub fn offset(&self) -> Option<Vector3<f64>> {
        let known = (3..6).all(|i| libm::sqrt(self.p[(i, i)]) < self.params.max_sigma_ut);
        let b = self.x.fixed_rows::<3>(3).into_owned();
        (self.started && known && b.norm() >= self.params.min_offset_ut).then_some(b)
    }

    /// The world field learned, µT.
    pub fn field_world_ut(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(0).into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::uniform;

    #[test]
    fn a_magnet_that_travels_with_the_sensor_is_learned_once_the_sensor_has_turned() {
        let field = Vector3::new(0.0, 15.0, -42.0);
        let magnet = Vector3::new(60.0, -25.0, 40.0);
        let mut noise = uniform(9);
        // No floor on the offset's size: what is tested is the σ criterion.
        let mut cal = HardIron::new(HardIronParams {
            min_offset_ut: 0.0,
            ..HardIronParams::default()
        });
        let dt = 0.01;
        // Still for 2 s: the offset cannot be told from the field yet.
        for _ in 0..200 {
            let m = field + magnet + Vector3::new(noise(), noise(), noise()) * 0.5;
            cal.step(&m, &UnitQuaternion::identity(), dt);
        }
        assert_eq!(cal.offset(), None);
        // Then 20 s of turning about a wandering axis.
        let mut q = UnitQuaternion::identity();
        for k in 0..2000 {
            let t = k as f64 * dt;
            let w = Vector3::new(libm::sin(0.7 * t), libm::cos(0.5 * t), 0.6) * 1.5;
            q *= UnitQuaternion::from_scaled_axis(w * dt);
            let m = q.inverse() * field + magnet + Vector3::new(noise(), noise(), noise()) * 0.5;
            cal.step(&m, &q, dt);
        }
        let b = cal.offset().expect("known after turning");
        assert!((b - magnet).amax() < 0.3, "{b:?} against {magnet:?}");
        assert!((cal.field_world_ut() - field).amax() < 0.3);
        // Ten minutes still after it: the forgetting stops at the prior, P stays finite.
        for _ in 0..60_000 {
            cal.step(&(q.inverse() * field + magnet), &q, dt);
        }
        assert!(cal.p.iter().all(|v| v.is_finite()));
        assert!(cal.p.diagonal().max() < 1.01 * 100.0 * 100.0 * libm::exp(dt / 60.0));
        // A reading that is not finite changes nothing.
        let before = cal.clone();
        cal.step(&Vector3::new(f64::NAN, 0.0, 0.0), &q, dt);
        assert_eq!(cal, before);
    }
}
