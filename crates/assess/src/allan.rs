//! Overlapping Allan deviation and what is read off it.
//!
//! Contract: [`allan_deviation`] of a rate signal (gyro rad/s, accelerometer m/s²) sampled at
//! `dt_s`, at cluster times τ = m·dt on a grid of ~10 per decade up to a ninth of the record
//! (fewer clusters are not worth plotting). [`read_off`]:
//! - white noise density N (angle / velocity random walk, unit/√Hz): σ(τ)·√τ on the short-τ
//!   part of the curve where its slope is −½ (median over those points);
//! - bias instability B = σ_min / 0.664 (the flicker floor), and the τ of the minimum;
//! - rate random walk K (unit/s/√Hz) from the rising +½ part after the minimum, σ(τ)·√(3/τ),
//!   when the record is long enough to show it (`None` otherwise).

#[derive(Debug, Clone, PartialEq)]
pub struct AllanCurve {
    pub tau_s: Vec<f64>,
    pub sigma: Vec<f64>,
}

pub fn allan_deviation(rate: &[f64], dt_s: f64) -> AllanCurve {
    let n = rate.len();
    let mut theta = Vec::with_capacity(n + 1);
    theta.push(0.0);
    let mut acc = 0.0;
    for r in rate {
        acc += r * dt_s;
        theta.push(acc);
    }
    let mut ms: Vec<usize> = Vec::new();
    let mut m = 1.0f64;
    while (m as usize) * 9 <= n {
        let mi = m as usize;
        if ms.last() != Some(&mi) {
            ms.push(mi);
        }
        m *= 10f64.powf(0.1);
    }
    let mut curve = AllanCurve {
        tau_s: Vec::with_capacity(ms.len()),
        sigma: Vec::with_capacity(ms.len()),
    };
    for m in ms {
        let tau = m as f64 * dt_s;
        let count = theta.len() - 2 * m;
        let mut s = 0.0;
        for k in 0..count {
            let d = theta[k + 2 * m] - 2.0 * theta[k + m] + theta[k];
            s += d * d;
        }
        curve.tau_s.push(tau);
        curve
            .sigma
            .push((s / (2.0 * tau * tau * count as f64)).sqrt());
    }
    curve
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseFigures {
    pub white_density_rthz: f64,
    pub bias_instability: f64,
    pub bias_instability_tau_s: f64,
    pub rate_random_walk: Option<f64>,
}

pub fn read_off(c: &AllanCurve) -> Option<NoiseFigures> {
    if c.tau_s.len() < 5 {
        return None;
    }
    let (i_min, sigma_min) = c
        .sigma
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, s)| (i, *s))?;
    // Slope −½ points: log-log slope between neighbours within [−0.65, −0.35], before the min.
    let slope = |i: usize| (c.sigma[i + 1] / c.sigma[i]).ln() / (c.tau_s[i + 1] / c.tau_s[i]).ln();
    let mut white: Vec<f64> = (0..i_min.max(1).min(c.tau_s.len() - 1))
        .filter(|&i| (-0.65..=-0.35).contains(&slope(i)))
        .map(|i| c.sigma[i] * c.tau_s[i].sqrt())
        .collect();
    if white.is_empty() {
        white.push(c.sigma[0] * c.tau_s[0].sqrt());
    }
    white.sort_by(|a, b| a.total_cmp(b));
    let white_density_rthz = white[white.len() / 2];
    let last = c.tau_s.len() - 1;
    let rising = last > i_min + 2 && slope(last - 1) > 0.3;
    let rate_random_walk = rising.then(|| c.sigma[last] * (3.0 / c.tau_s[last]).sqrt());
    Some(NoiseFigures {
        white_density_rthz,
        bias_instability: sigma_min / 0.664,
        bias_instability_tau_s: c.tau_s[i_min],
        rate_random_walk,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Rng(u64);
    impl Rng {
        fn gauss(&mut self) -> f64 {
            // Box–Muller on xorshift uniforms.
            let mut u = || {
                self.0 ^= self.0 << 13;
                self.0 ^= self.0 >> 7;
                self.0 ^= self.0 << 17;
                ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
        }
    }

    #[test]
    fn white_noise_and_a_random_walk_are_read_off_at_their_known_levels() {
        let dt: f64 = 0.005;
        let n = 400_000; // 2000 s
        let density = 0.0009; // rad/s/√Hz
        let k_rrw = 2e-5; // rad/s²/√Hz
        let mut rng = Rng(0x1234_5678_9abc);
        let mut bias = 0.0;
        let rate: Vec<f64> = (0..n)
            .map(|_| {
                bias += k_rrw * dt.sqrt() * rng.gauss();
                density / dt.sqrt() * rng.gauss() + bias
            })
            .collect();
        let c = allan_deviation(&rate, dt);
        let f = read_off(&c).unwrap();
        assert!((f.white_density_rthz / density - 1.0).abs() < 0.05, "{f:?}");
        let k = f.rate_random_walk.expect("the random walk shows at long τ");
        assert!((k / k_rrw - 1.0).abs() < 0.35, "{f:?}");
    }

    #[test]
    fn a_gauss_markov_bias_gives_its_bias_instability_floor() {
        // White noise plus a first-order Gauss–Markov bias (σ_b, T_c): the Allan deviation
        // peaks at ≈ 0.618 σ_b near τ ≈ 1.9 T_c; below that bump the floor read off as bias
        // instability is of the order of 0.618 σ_b / 0.664.
        let dt: f64 = 0.01;
        let n = 300_000;
        let (sigma_b, tc): (f64, f64) = (0.002, 20.0);
        let mut rng = Rng(0xfeed_beef_1234);
        let phi = (-dt / tc).exp();
        let mut b = 0.0;
        let rate: Vec<f64> = (0..n)
            .map(|_| {
                b = phi * b + sigma_b * (1.0 - phi * phi).sqrt() * rng.gauss();
                0.0002 / dt.sqrt() * rng.gauss() + b
            })
            .collect();
        let c = allan_deviation(&rate, dt);
        // The bump (beyond where the white noise dominates).
        let peak = c
            .tau_s
            .iter()
            .zip(&c.sigma)
            .filter(|(t, _)| **t > 5.0)
            .map(|(_, s)| *s)
            .fold(0.0, f64::max);
        assert!((peak / (0.618 * sigma_b) - 1.0).abs() < 0.3, "peak {peak}");
        let f = read_off(&c).unwrap();
        assert!((f.white_density_rthz / 0.0002 - 1.0).abs() < 0.1, "{f:?}");
        assert!(
            f.bias_instability > 0.0 && f.bias_instability < peak / 0.664 * 1.01,
            "{f:?}"
        );
    }
}
