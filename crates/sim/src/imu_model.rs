//! The ADIS16354 sensor model: white noise, bias (initial offset plus random walk), scale
//! error, mounting misalignment, saturation at the range, quantisation to 14-bit
//! two's-complement words, sample-time jitter. Seeded.

use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

/// Sensor-model parameters (config section `[sim.imu]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuModelParams {
    pub gyro_noise_radps_rthz: f64,
    pub accel_noise_mps2_rthz: f64,
    /// 1σ of the turn-on bias, rad/s and m/s².
    pub gyro_bias_sigma_radps: f64,
    pub accel_bias_sigma_mps2: f64,
    /// Bias random walk, rad/s²/√Hz and m/s³/√Hz.
    pub gyro_bias_walk_radps2_rthz: f64,
    pub accel_bias_walk_mps3_rthz: f64,
    /// 1σ of the per-axis scale-factor error (fraction).
    pub scale_error_sigma: f64,
    /// 1σ of the mounting misalignment per axis, rad.
    pub misalignment_sigma_rad: f64,
    /// Range and LSB of the 14-bit words.
    pub gyro_range_dps: f64,
    pub gyro_lsb_dps: f64,
    pub accel_range_g: f64,
    pub accel_lsb_mg: f64,
    /// 1σ of the sample-time jitter, s.
    pub jitter_sigma_s: f64,
}

impl Default for ImuModelParams {
    fn default() -> Self {
        Self {
            gyro_noise_radps_rthz: 0.00087, // 0.05 °/s/√Hz
            accel_noise_mps2_rthz: 0.0019,  // ≈0.2 mg/√Hz
            gyro_bias_sigma_radps: 0.003,
            accel_bias_sigma_mps2: 0.02,
            gyro_bias_walk_radps2_rthz: 1e-5,
            accel_bias_walk_mps3_rthz: 1e-4,
            scale_error_sigma: 0.001,
            misalignment_sigma_rad: 0.0005,
            gyro_range_dps: 300.0,
            gyro_lsb_dps: 0.07326,
            accel_range_g: 1.7,
            accel_lsb_mg: 0.4672,
            jitter_sigma_s: 2e-6,
        }
    }
}

/// One modelled reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    pub gyro_radps: Vector3<f64>,
    pub accel_mps2: Vector3<f64>,
    /// The raw 14-bit words (two's complement in the low 14 bits).
    pub gyro_words: [u16; 3],
    pub accel_words: [u16; 3],
    pub saturated: bool,
    /// Offset of the actual sampling instant from the nominal one, s.
    pub jitter_s: f64,
}

/// The ADIS16354 model.
#[derive(Debug, Clone)]
pub struct ImuModel {
    p: ImuModelParams,
    rng: ChaCha8Rng,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    gyro_scale: Vector3<f64>,
    accel_scale: Vector3<f64>,
    imu_from_body: UnitQuaternion<f64>,
}

fn normal(rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
    match Normal::new(0.0, sigma.max(0.0)) {
        Ok(n) => n.sample(rng),
        Err(_) => 0.0,
    }
}

fn normal3(rng: &mut ChaCha8Rng, sigma: f64) -> Vector3<f64> {
    Vector3::new(normal(rng, sigma), normal(rng, sigma), normal(rng, sigma))
}

/// Encodes `value` as a 14-bit two's-complement word of `lsb` units, saturating at the
/// representable range.
pub fn to_word14(value: f64, lsb: f64) -> u16 {
    let counts = (value / lsb).round().clamp(-8192.0, 8191.0) as i32;
    (counts as u16) & 0x3FFF
}

/// Decodes a 14-bit two's-complement word (flags in the top bits are ignored).
pub fn from_word14(word: u16, lsb: f64) -> f64 {
    let raw = (word & 0x3FFF) as i32;
    let signed = if raw & 0x2000 != 0 { raw - 0x4000 } else { raw };
    signed as f64 * lsb
}

impl ImuModel {
    pub fn new(p: ImuModelParams, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a2b_3c4d);
        let gyro_bias = normal3(&mut rng, p.gyro_bias_sigma_radps);
        let accel_bias = normal3(&mut rng, p.accel_bias_sigma_mps2);
        let gyro_scale = Vector3::repeat(1.0) + normal3(&mut rng, p.scale_error_sigma);
        let accel_scale = Vector3::repeat(1.0) + normal3(&mut rng, p.scale_error_sigma);
        let imu_from_body =
            UnitQuaternion::from_scaled_axis(normal3(&mut rng, p.misalignment_sigma_rad));
        Self {
            p,
            rng,
            gyro_bias,
            accel_bias,
            gyro_scale,
            accel_scale,
            imu_from_body,
        }
    }

    pub fn gyro_bias(&self) -> Vector3<f64> {
        self.gyro_bias
    }

    /// One reading from the true body rate and specific force, sampled at `rate_hz`.
    pub fn read(
        &mut self,
        gyro_body_radps: &Vector3<f64>,
        specific_force_body_mps2: &Vector3<f64>,
        rate_hz: f64,
    ) -> ImuReading {
        let p = self.p;
        let dt = 1.0 / rate_hz;
        self.gyro_bias += normal3(&mut self.rng, p.gyro_bias_walk_radps2_rthz * dt.sqrt());
        self.accel_bias += normal3(&mut self.rng, p.accel_bias_walk_mps3_rthz * dt.sqrt());
        // White noise of density σ at sample rate f: per-sample σ·√f.
        let gyro_white = normal3(&mut self.rng, p.gyro_noise_radps_rthz * rate_hz.sqrt());
        let accel_white = normal3(&mut self.rng, p.accel_noise_mps2_rthz * rate_hz.sqrt());
        let g = self.imu_from_body * gyro_body_radps;
        let a = self.imu_from_body * specific_force_body_mps2;
        let g = g.component_mul(&self.gyro_scale) + self.gyro_bias + gyro_white;
        let a = a.component_mul(&self.accel_scale) + self.accel_bias + accel_white;
        let g_range = p.gyro_range_dps.to_radians();
        let a_range = p.accel_range_g * quadstate_messages::GRAVITY_MPS2;
        let mut saturated = false;
        let g_lsb = p.gyro_lsb_dps.to_radians();
        let a_lsb = p.accel_lsb_mg * 1e-3 * quadstate_messages::GRAVITY_MPS2;
        let mut gyro_words = [0u16; 3];
        let mut accel_words = [0u16; 3];
        let mut gyro = Vector3::zeros();
        let mut accel = Vector3::zeros();
        for i in 0..3 {
            if g[i].abs() >= g_range || a[i].abs() >= a_range {
                saturated = true;
            }
            gyro_words[i] = to_word14(g[i].clamp(-g_range, g_range), g_lsb);
            accel_words[i] = to_word14(a[i].clamp(-a_range, a_range), a_lsb);
            gyro[i] = from_word14(gyro_words[i], g_lsb);
            accel[i] = from_word14(accel_words[i], a_lsb);
        }
        ImuReading {
            gyro_radps: gyro,
            accel_mps2: accel,
            gyro_words,
            accel_words,
            saturated,
            jitter_s: normal(&mut self.rng, p.jitter_sigma_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> ImuModelParams {
        ImuModelParams {
            gyro_bias_sigma_radps: 0.0,
            accel_bias_sigma_mps2: 0.0,
            gyro_bias_walk_radps2_rthz: 0.0,
            accel_bias_walk_mps3_rthz: 0.0,
            scale_error_sigma: 0.0,
            misalignment_sigma_rad: 0.0,
            ..ImuModelParams::default()
        }
    }

    #[test]
    fn fourteen_bit_words_round_trip_and_saturate() {
        assert_eq!(to_word14(0.0, 1.0), 0);
        assert_eq!(from_word14(to_word14(-1.0, 1.0), 1.0), -1.0);
        assert_eq!(to_word14(-1.0, 1.0), 0x3FFF);
        assert_eq!(from_word14(to_word14(1e9, 1.0), 1.0), 8191.0);
        assert_eq!(from_word14(to_word14(-1e9, 1.0), 1.0), -8192.0);
        // Flag bits above bit 13 do not change the value.
        assert_eq!(from_word14(0x8000 | 5, 1.0), 5.0);
    }

    #[test]
    fn readings_are_quantised_to_the_configured_lsb() {
        let p = quiet();
        let mut m = ImuModel::new(p, 1);
        let r = m.read(
            &Vector3::new(0.1, 0.2, 0.3),
            &Vector3::new(0.0, 0.0, 9.8),
            1000.0,
        );
        let g_lsb = p.gyro_lsb_dps.to_radians();
        let a_lsb = p.accel_lsb_mg * 1e-3 * 9.80665;
        for i in 0..3 {
            let kg = r.gyro_radps[i] / g_lsb;
            let ka = r.accel_mps2[i] / a_lsb;
            assert!((kg - kg.round()).abs() < 1e-9 && (ka - ka.round()).abs() < 1e-9);
        }
    }

    #[test]
    fn white_noise_has_the_configured_density() {
        let p = quiet();
        let mut m = ImuModel::new(p, 2);
        let n = 20000;
        let rate = 1000.0;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let r = m.read(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 9.80665), rate);
            s += r.gyro_radps.x;
            s2 += r.gyro_radps.x * r.gyro_radps.x;
        }
        let mean = s / n as f64;
        let sd = (s2 / n as f64 - mean * mean).sqrt();
        let expected = p.gyro_noise_radps_rthz * rate.sqrt();
        // Quantisation adds lsb²/12 of variance.
        let lsb = p.gyro_lsb_dps.to_radians();
        let expected = (expected * expected + lsb * lsb / 12.0).sqrt();
        assert!((sd / expected - 1.0).abs() < 0.03, "sd {sd} vs {expected}");
        assert!(mean.abs() < 4.0 * expected / (n as f64).sqrt());
    }

    #[test]
    fn readings_beyond_the_range_saturate_and_are_flagged() {
        let mut m = ImuModel::new(quiet(), 3);
        let r = m.read(
            &Vector3::zeros(),
            &Vector3::new(0.0, 0.0, 3.0 * 9.80665),
            1000.0,
        );
        assert!(r.saturated);
        assert!((r.accel_mps2.z - 1.7 * 9.80665).abs() < 0.01);
    }

    #[test]
    fn the_same_seed_gives_the_same_readings() {
        let mut a = ImuModel::new(ImuModelParams::default(), 9);
        let mut b = ImuModel::new(ImuModelParams::default(), 9);
        for _ in 0..100 {
            let w = Vector3::new(0.1, 0.0, 0.0);
            let f = Vector3::new(0.0, 0.0, 9.8);
            assert_eq!(a.read(&w, &f, 1000.0), b.read(&w, &f, 1000.0));
        }
    }
}
