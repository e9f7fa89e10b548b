//! Rest detection for the zero-velocity update of a body on no leg and the zero-rate update.
//!
//! Contract: [`RestDetector::step`] takes each IMU sample (in order, with its interval) and
//! says whether the body has been still for `estimator.rest_s`: the rate and the specific
//! force low-passed over a quarter of that time, the rate's norm below `rest_gyro_radps` and
//! the force's norm within `rest_accel_dev_mps2` of gravity, and no sample saturated, on
//! every sample of the stretch. Low-passed because a single 1 kHz sample of the ADIS16354's
//! rate is noisy by 0.02 rad/s per axis (0.03–0.1 in norm at rest), which a threshold on the
//! sample alone would read as motion; the rate is as read, not bias-corrected, because
//! after a fall the filter's bias estimate may be off by more than the threshold while the
//! gyro's own bias is far below it. An interval longer than the low-pass's time constant
//! (an IMU gap) starts the stillness over: what was not seen is not rest. The estimator
//! starts it over too wherever it forgets its history. No clock: time is the samples'
//! intervals.

use nalgebra::Vector3;
use quadstate_messages::{imu_flags, ImuSample, GRAVITY_MPS2};

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct RestDetector {
    rate_lp_radps: Option<Vector3<f64>>,
    accel_lp_mps2: Vector3<f64>,
    still_for_s: f64,
}

impl RestDetector {
    /// One sample `dt_s` after the last; true while the body has been still for `rest_s`.
    pub(crate) fn step(
        &mut self,
        cfg: &quadstate_config::EstimatorSection,
        imu: &ImuSample,
        dt_s: f64,
    ) -> bool {
        let rate = Vector3::from(imu.gyro_radps);
        let accel = Vector3::from(imu.accel_mps2);
        let tau_s = cfg.rest_s / 4.0;
        // A gap longer than the low-pass's memory was not seen: stillness starts over, from
        // this sample, and the gap is not counted as still.
        let seen_s = if (0.0..=tau_s).contains(&dt_s) {
            dt_s
        } else {
            *self = Self::default();
            0.0
        };
        let a = seen_s / (tau_s + seen_s);
        let rate_lp = match self.rate_lp_radps.as_mut() {
            Some(lp) => {
                *lp += (rate - *lp) * a;
                self.accel_lp_mps2 += (accel - self.accel_lp_mps2) * a;
                *lp
            }
            None => {
                self.accel_lp_mps2 = accel;
                *self.rate_lp_radps.insert(rate)
            }
        };
        let still = imu.flags & imu_flags::SATURATED == 0
            && rate_lp.norm() < cfg.rest_gyro_radps
            && (self.accel_lp_mps2.norm() - GRAVITY_MPS2).abs() < cfg.rest_accel_dev_mps2;
        self.still_for_s = if still {
            self.still_for_s + seen_s
        } else {
            0.0
        };
        self.still_for_s >= cfg.rest_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(gyro_radps: [f64; 3], accel_mps2: [f64; 3]) -> ImuSample {
        ImuSample {
            gyro_radps,
            accel_mps2,
            ..Default::default()
        }
    }

    /// Samples at 1 kHz until the detector says rest: how long it took, s (None: never
    /// within `limit_s`).
    fn time_to_rest(
        d: &mut RestDetector,
        limit_s: f64,
        mut sample_at: impl FnMut(u32) -> ImuSample,
    ) -> Option<f64> {
        let cfg = quadstate_config::EstimatorSection::default();
        (0..(limit_s * 1000.0) as u32)
            .find(|&k| d.step(&cfg, &sample_at(k), 0.001))
            .map(|k| f64::from(k + 1) * 1e-3)
    }

    #[test]
    fn a_noisy_still_imu_is_at_rest_after_rest_s_and_a_turning_or_shaken_one_never() {
        // 0.02 rad/s of noise per axis on each sample, ±2 σ: a sample's norm alone often
        // exceeds the 0.05 rad/s threshold.
        let noise = |k: u32| 0.04 * (f64::from(k % 7) / 3.0 - 1.0);
        let mut d = RestDetector::default();
        let t = time_to_rest(&mut d, 1.0, |k| {
            sample(
                [noise(k), -noise(k + 3), noise(k + 5)],
                [0.0, 0.0, GRAVITY_MPS2],
            )
        });
        let t = t.expect("never at rest");
        assert!((0.2..0.25).contains(&t), "at rest after {t} s");
        // Turning at 0.1 rad/s, or shaken by ±3 m/s² at 5 Hz, is not rest.
        let mut d = RestDetector::default();
        assert_eq!(
            time_to_rest(&mut d, 2.0, |_| sample(
                [0.0, 0.0, 0.1],
                [0.0, 0.0, GRAVITY_MPS2]
            )),
            None
        );
        let mut d = RestDetector::default();
        let shaken = |k: u32| 3.0 * (f64::from(k) * 1e-3 * 5.0 * core::f64::consts::TAU).sin();
        assert_eq!(
            time_to_rest(&mut d, 2.0, |k| sample(
                [0.0; 3],
                [0.0, 0.0, GRAVITY_MPS2 + shaken(k)]
            )),
            None
        );
    }

    #[test]
    fn an_imu_gap_longer_than_the_low_pass_starts_the_rest_over() {
        let cfg = quadstate_config::EstimatorSection::default();
        let mut d = RestDetector::default();
        let still = sample([0.0; 3], [0.0, 0.0, GRAVITY_MPS2]);
        for _ in 0..150 {
            assert!(!d.step(&cfg, &still, 0.001));
        }
        // 0.1 s unseen (under rest_s, over its low-pass's 50 ms): not counted as still.
        assert!(!d.step(&cfg, &still, 0.1));
        let again = (0..400).position(|_| d.step(&cfg, &still, 0.001));
        assert!(matches!(again, Some(198..=200)), "{again:?}");
    }

    #[test]
    fn a_saturated_sample_starts_the_rest_over() {
        let cfg = quadstate_config::EstimatorSection::default();
        let mut d = RestDetector::default();
        let still = sample([0.0; 3], [0.0, 0.0, GRAVITY_MPS2]);
        for _ in 0..300 {
            d.step(&cfg, &still, 0.001);
        }
        assert!(d.step(&cfg, &still, 0.001));
        let mut clipped = still;
        clipped.flags = imu_flags::SATURATED;
        assert!(!d.step(&cfg, &clipped, 0.001));
        let again = (0..400).position(|_| d.step(&cfg, &still, 0.001));
        // rest_s (0.2 s) of still samples again (the 200th, give or take the sum's rounding).
        assert!(matches!(again, Some(198..=200)), "{again:?}");
    }
}
