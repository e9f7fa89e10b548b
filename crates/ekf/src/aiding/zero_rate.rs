//! Zero rate: a body at rest does not turn, so its gyro reads the bias (and its noise).
//!
//! Contract: the caller decides when the body is at rest. The rate as the filter takes it
//! (corrected by the gyro scale stage's estimate, [`Eskf::corrected_rate`]) is then a
//! measurement of the gyro bias state, with noise σ on each axis: the gyro's own white
//! noise per sample is the honest σ. It is not gated: the caller's rest detector is the
//! judge, and a slow turn it lets through goes into the bias (on BROAD a stricter stillness
//! scored worse at every σ tried: docs/results.md, "The gyro bias read at rest"). In the
//! orientation filter it is what makes the bias about the vertical, which gravity cannot
//! see, observable without a magnetometer, and it holds the whole bias through each rest.
//! The gyro scale stage learns from it through its sensitivity (the bias state's to the
//! scale error), as the augmented filter would; the direct term a model that reads the
//! corrected rate adds, H_bg·diag(ω_m), is left out: at rest ω_m is the bias, ≤ 0.01 rad/s,
//! so it is below 1e-5 rad/s per 0.1 % of scale error. Records [`AidSource::ZeroRate`].

use nalgebra::{Matrix3, Vector3};

use crate::state::idx::GYRO_BIAS;
use crate::{AidSource, Eskf, UpdateError};

impl<const N: usize> Eskf<N> {
    /// Zero-rate update at rest: the measured rate `gyro_radps` is the gyro bias, with noise
    /// `sigma_radps` (1σ) on each axis.
    pub fn update_zero_rate(
        &mut self,
        gyro_radps: &Vector3<f64>,
        sigma_radps: f64,
    ) -> Result<f64, UpdateError> {
        let r = self.corrected_rate(gyro_radps) - self.x.gyro_bias_radps;
        let rn = Matrix3::identity() * (sigma_radps * sigma_radps);
        let result = self.update_block3(GYRO_BIAS, &r, &rn, f64::INFINITY);
        self.recorded(AidSource::ZeroRate, r.as_slice(), result)
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;
    use crate::AidSource;

    #[test]
    fn a_still_gyro_teaches_the_filter_its_bias_about_every_axis_and_is_recorded() {
        // At rest and level the gravity update sees the bias about x and y only through the
        // tilt it builds; about z, nothing but the zero-rate update sees it.
        let bias = Vector3::new(0.004, -0.002, 0.008);
        let dt = 1.0 / 285.7;
        let mut noise = uniform(5);
        let run = |zero_rate: bool, noise: &mut dyn FnMut() -> f64| {
            let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
            f.set_time_ns(3);
            let accel = Vector3::new(0.0, 0.0, crate::GRAVITY_MPS2);
            for _ in 0..(10.0 / dt) as usize {
                let gyro = bias + Vector3::new(noise(), noise(), noise()) * 0.002;
                f.predict(&gyro, &accel, dt);
                let _ = f.update_gravity_with_sigma(&accel, 0.03);
                if zero_rate {
                    f.update_zero_rate(&gyro, 0.002).unwrap();
                }
            }
            f
        };
        let with = run(true, &mut noise);
        let without = run(false, &mut noise);
        let err = |f: &Eskf| (f.x.gyro_bias_radps - bias).amax();
        // 2 850 samples of 0.002 rad/s noise (a uniform draw of that half-width: σ 0.0012)
        // average to about 2e-5 rad/s.
        assert!(err(&with) < 1e-4, "{} with the update", err(&with));
        assert!(
            (without.x.gyro_bias_radps.z - bias.z).abs() > 0.5 * bias.z,
            "{:?} without it: z should stay unlearned",
            without.x.gyro_bias_radps
        );
        let z = with.status.get(AidSource::ZeroRate);
        assert_eq!((z.fused, z.innovation_dim), ((10.0 / dt) as u64, 3));
        assert_eq!(z.last_fused_ns, Some(3));
        assert_eq!(without.status.get(AidSource::ZeroRate).fused, 0);
    }
}
