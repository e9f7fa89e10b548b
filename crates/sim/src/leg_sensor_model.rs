//! The leg sensors as a robot has them: an angle encoder per leg pair (white noise, and a
//! resolution), a leg-length sensor (noise, a resolution and a fixed offset), and the rates
//! either from the plant (the ideal scenarios) or differenced from those readings through a
//! first-order low-pass filter, as a leg driver computes them. Contact is not a sensor here:
//! the gait controller detects it from these signals (`quadstate_gait::contact`).
//!
//! Contract: one [`LegSensors::read`] per gait cycle; the angle noise draws from the same
//! stream as before this model existed (so the ideal scenarios are unchanged to the bit), and
//! the length noise from a stream of its own. With every key at its default the readings are
//! the plant's joints plus the angle noise, the rates the plant's.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

use quadstate_messages::SimTruth;

/// Where the leg rates come from (`sim.legs.rates`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum LegRates {
    /// The plant's own joint rates (no sensor).
    #[serde(rename = "plant")]
    Plant,
    /// Differences of successive readings, low-pass filtered with
    /// `rate_filter_time_constant_s`.
    #[serde(rename = "differenced")]
    Differenced,
}

/// Leg sensor parameters (config section `[sim.legs]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LegSensorParams {
    /// The angle encoder's step (0 = continuous), rad.
    pub angle_resolution_rad: f64,
    /// 1σ of the leg-length sensor's white noise, m.
    pub length_noise_m: f64,
    /// The leg-length sensor's step (0 = continuous), m.
    pub length_resolution_m: f64,
    /// The leg-length sensor's fixed offset (reading − true length), m.
    pub length_offset_m: f64,
    pub rates: LegRates,
    /// With `rates = "differenced"`: the rate filter's time constant, s.
    pub rate_filter_time_constant_s: f64,
}

impl Default for LegSensorParams {
    fn default() -> Self {
        Self {
            angle_resolution_rad: 0.0,
            length_noise_m: 0.0,
            length_resolution_m: 0.0,
            length_offset_m: 0.0,
            rates: LegRates::Plant,
            rate_filter_time_constant_s: 0.004,
        }
    }
}

/// One leg pair's sensor readings.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LegSensorReading {
    pub angle_body_rad: f64,
    pub angle_rate_body_radps: f64,
    pub length_m: f64,
    pub length_rate_mps: f64,
}

/// The leg sensors of both pairs.
#[derive(Debug, Clone)]
pub struct LegSensors {
    p: LegSensorParams,
    angle_noise: Option<Normal<f64>>,
    angle_rng: ChaCha8Rng,
    length_noise: Option<Normal<f64>>,
    length_rng: ChaCha8Rng,
    /// The previous readings (time, angle, length) and the filtered rates.
    last: Option<(f64, [LegSensorReading; 2])>,
}

fn quantise(x: f64, step: f64) -> f64 {
    if step > 0.0 {
        (x / step).round() * step
    } else {
        x
    }
}

impl LegSensors {
    /// `angle_noise_rad` is `gait.encoder_noise_rad` (1σ).
    pub fn new(p: LegSensorParams, angle_noise_rad: f64, seed: u64) -> Self {
        Self {
            p,
            angle_noise: Normal::new(0.0, angle_noise_rad.max(0.0)).ok(),
            angle_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6a17),
            length_noise: (p.length_noise_m > 0.0)
                .then(|| Normal::new(0.0, p.length_noise_m).ok())
                .flatten(),
            length_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x1e65_0f75),
            last: None,
        }
    }

    /// Both pairs' readings of the plant's joints in `truth`.
    pub fn read(&mut self, truth: &SimTruth) -> [LegSensorReading; 2] {
        let t_s = truth.header.stamp_ns as f64 * 1e-9;
        let mut out = [LegSensorReading::default(); 2];
        for (i, o) in out.iter_mut().enumerate() {
            let angle_noise = self
                .angle_noise
                .map_or(0.0, |n| n.sample(&mut self.angle_rng));
            let length_noise = self
                .length_noise
                .map_or(0.0, |n| n.sample(&mut self.length_rng));
            o.angle_body_rad = quantise(
                truth.leg_angle_body_rad[i] + angle_noise,
                self.p.angle_resolution_rad,
            );
            o.length_m = quantise(
                truth.leg_length_m[i] + self.p.length_offset_m + length_noise,
                self.p.length_resolution_m,
            );
            o.angle_rate_body_radps = truth.leg_angle_rate_body_radps[i];
            o.length_rate_mps = truth.leg_length_rate_mps[i];
        }
        if self.p.rates == LegRates::Differenced {
            match self.last {
                Some((t0, prev)) if t_s > t0 => {
                    let dt = t_s - t0;
                    let a = dt / (self.p.rate_filter_time_constant_s.max(0.0) + dt);
                    for (o, p) in out.iter_mut().zip(prev) {
                        let angle_rate = (o.angle_body_rad - p.angle_body_rad) / dt;
                        let length_rate = (o.length_m - p.length_m) / dt;
                        o.angle_rate_body_radps =
                            p.angle_rate_body_radps + a * (angle_rate - p.angle_rate_body_radps);
                        o.length_rate_mps =
                            p.length_rate_mps + a * (length_rate - p.length_rate_mps);
                    }
                }
                // The first reading (or a clock that did not advance): no difference yet.
                Some((_, prev)) => {
                    for (o, p) in out.iter_mut().zip(prev) {
                        o.angle_rate_body_radps = p.angle_rate_body_radps;
                        o.length_rate_mps = p.length_rate_mps;
                    }
                }
                None => {
                    for o in &mut out {
                        o.angle_rate_body_radps = 0.0;
                        o.length_rate_mps = 0.0;
                    }
                }
            }
        }
        self.last = Some((t_s, out));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth_at(t_s: f64, angle: f64, length: f64) -> SimTruth {
        let mut t = SimTruth::default();
        t.header.stamp_ns = (t_s * 1e9).round() as u64;
        t.leg_angle_body_rad = [angle; 2];
        t.leg_length_m = [length; 2];
        t.leg_angle_rate_body_radps = [99.0; 2];
        t.leg_length_rate_mps = [99.0; 2];
        t
    }

    #[test]
    fn with_defaults_the_readings_are_the_plants_joints_plus_the_angle_noise() {
        let mut s = LegSensors::new(LegSensorParams::default(), 0.0, 1);
        let r = s.read(&truth_at(1.0, 0.1, 0.31));
        assert_eq!(r[0].angle_body_rad, 0.1);
        assert_eq!(r[1].length_m, 0.31);
        assert_eq!(r[0].angle_rate_body_radps, 99.0, "the plant's rate");
    }

    #[test]
    fn the_length_sensor_has_its_offset_and_resolution() {
        let p = LegSensorParams {
            length_offset_m: 0.002,
            length_resolution_m: 0.001,
            ..LegSensorParams::default()
        };
        let mut s = LegSensors::new(p, 0.0, 1);
        let r = s.read(&truth_at(1.0, 0.0, 0.3104));
        assert!((r[0].length_m - 0.312).abs() < 1e-12, "{}", r[0].length_m);
    }

    #[test]
    fn differenced_rates_follow_a_ramp_after_the_filter_settles() {
        let p = LegSensorParams {
            rates: LegRates::Differenced,
            rate_filter_time_constant_s: 0.004,
            ..LegSensorParams::default()
        };
        let mut s = LegSensors::new(p, 0.0, 1);
        let first = s.read(&truth_at(1.0, 0.0, 0.30));
        assert_eq!(
            first[0].length_rate_mps, 0.0,
            "no difference on the first reading"
        );
        let mut last = first;
        for k in 1..=50 {
            let t = 1.0 + k as f64 * 0.001;
            last = s.read(&truth_at(t, 0.5 * (t - 1.0), 0.30 - 0.2 * (t - 1.0)));
        }
        assert!(
            (last[0].length_rate_mps + 0.2).abs() < 1e-4,
            "{}",
            last[0].length_rate_mps
        );
        assert!((last[1].angle_rate_body_radps - 0.5).abs() < 1e-4);
    }

    #[test]
    fn the_same_seed_gives_the_same_noisy_readings() {
        let p = LegSensorParams {
            length_noise_m: 0.001,
            ..LegSensorParams::default()
        };
        let run = |seed| {
            let mut s = LegSensors::new(p, 0.0005, seed);
            (0..10)
                .map(|k| s.read(&truth_at(k as f64 * 0.001, 0.0, 0.3)))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }
}
