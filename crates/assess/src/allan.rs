//! Overlapping Allan deviation, its confidence intervals, and the noise terms read off it.
//!
//! Contract: [`allan_deviation`] of a rate signal (gyro rad/s, accelerometer m/s²) sampled at
//! `dt_s`, at cluster times τ = m·dt on a grid of ~10 per decade up to a ninth of the record,
//! each with a 95 % interval from the overlapping estimator's equivalent degrees of freedom
//! (the white-noise approximation, chi-square quantiles by Wilson–Hilferty). [`terms`]:
//! - white noise density N (angle / velocity random walk, unit/√Hz): a line of slope −½
//!   fitted (in log-log) over the longest run of points whose local slope is −½ (within
//!   ±0.15; the nearer τ = 1 s on a tie), read at τ = 1 s; its fit range is kept;
//! - rate random walk K (unit/s/√Hz): a line of slope +½ over the points after the minimum
//!   whose local slope is +½ (within ±0.15), read at τ = 3 s — only with three such points;
//! - bias instability B = σ_min / 0.664 at the curve's minimum — only when the minimum is
//!   inside the curve (two points or more after it, the curve rising again);
//! - the intervals use the white-noise degrees of freedom at every τ, which overstates them
//!   where a random walk dominates; the random walk's interval is therefore the widest of its
//!   fit range's points (a conservative stand-in, not an exact one);
//! - a term the record cannot show is **not observable**, with the record length it would
//!   need, never a number taken from the curve's end.

#[derive(Debug, Clone, PartialEq)]
pub struct AllanCurve {
    pub tau_s: Vec<f64>,
    pub sigma: Vec<f64>,
    /// 95 % interval of each σ: (low, high).
    pub ci95: Vec<(f64, f64)>,
    /// The record's length, s.
    pub record_s: f64,
}

/// Equivalent degrees of freedom of the overlapping Allan variance at cluster size `m` of
/// `n` rate samples (white noise; Howe, Allan & Barnes' approximation).
pub fn edf(n: usize, m: usize) -> f64 {
    let (n, m) = (n as f64 + 1.0, m as f64);
    ((3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * 4.0 * m * m / (4.0 * m * m + 5.0))
        .max(1.0)
}

/// The chi-square quantile with `nu` degrees of freedom at the normal quantile `z`
/// (Wilson–Hilferty).
fn chi2_quantile(nu: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * nu);
    nu * (1.0 - a + z * a.sqrt()).powi(3).max(1e-12)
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
        ci95: Vec::with_capacity(ms.len()),
        record_s: n as f64 * dt_s,
    };
    for m in ms {
        let tau = m as f64 * dt_s;
        let count = theta.len() - 2 * m;
        let mut s = 0.0;
        for k in 0..count {
            let d = theta[k + 2 * m] - 2.0 * theta[k + m] + theta[k];
            s += d * d;
        }
        let sigma = (s / (2.0 * tau * tau * count as f64)).sqrt();
        let nu = edf(n, m);
        curve.tau_s.push(tau);
        curve.sigma.push(sigma);
        curve.ci95.push((
            sigma * (nu / chi2_quantile(nu, 1.959_964)).sqrt(),
            sigma * (nu / chi2_quantile(nu, -1.959_964)).sqrt(),
        ));
    }
    curve
}

/// One noise term as read off a curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Term {
    /// The value (None: not observable in this record).
    pub value: Option<f64>,
    /// Its 95 % interval, from the intervals of the points it was read from.
    pub ci95: Option<(f64, f64)>,
    /// The τ range it was read from (a fit range, or the minimum's τ twice), s.
    pub tau_range_s: Option<(f64, f64)>,
    /// When not observable: how long a record would show it, s.
    pub needs_record_s: Option<f64>,
}

impl Term {
    fn unobservable(needs_record_s: f64) -> Self {
        Self {
            value: None,
            ci95: None,
            tau_range_s: None,
            needs_record_s: Some(needs_record_s),
        }
    }

    pub fn observable(&self) -> bool {
        self.value.is_some()
    }
}

/// The noise terms of one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseTerms {
    /// White noise density N, unit/√Hz (σ of the −½ line at τ = 1 s).
    pub white: Term,
    /// Bias instability B, unit (σ_min / 0.664).
    pub bias_instability: Term,
    /// Rate random walk K, unit/s/√Hz (σ of the +½ line at τ = 3 s).
    pub rate_random_walk: Term,
}

/// Local log-log slope between points i and i + 1.
fn slope(c: &AllanCurve, i: usize) -> f64 {
    (c.sigma[i + 1] / c.sigma[i]).ln() / (c.tau_s[i + 1] / c.tau_s[i]).ln()
}

/// A line of fixed slope `k` through points `idx` (log-log) of `sigma` (the curve, or the
/// curve with another term's variance taken out), read at `tau_at`. Its interval is the one
/// of the fit-range point nearest `tau_at` (the points are correlated, so averaging them
/// narrows nothing), scaled to the line.
fn fixed_slope_fit(c: &AllanCurve, sigma: &[f64], idx: &[usize], k: f64, tau_at: f64) -> Term {
    if idx.is_empty() {
        return Term {
            value: None,
            ci95: None,
            tau_range_s: None,
            needs_record_s: None,
        };
    }
    let mean = idx
        .iter()
        .map(|&i| sigma[i].ln() - k * (c.tau_s[i] / tau_at).ln())
        .sum::<f64>()
        / idx.len() as f64;
    let value = mean.exp();
    // For a +½ line the long-τ points weigh as much as the short ones but have far fewer
    // degrees of freedom (and the white-noise ones the interval uses understate them there):
    // the widest interval of the fit range, not the nearest point's.
    let nearest = if k > 0.0 {
        idx.iter()
            .copied()
            .max_by(|&a, &b| (c.ci95[a].1 / c.ci95[a].0).total_cmp(&(c.ci95[b].1 / c.ci95[b].0)))
            .unwrap_or(idx[0])
    } else {
        idx.iter()
            .copied()
            .min_by(|&a, &b| {
                (c.tau_s[a] / tau_at)
                    .ln()
                    .abs()
                    .total_cmp(&(c.tau_s[b] / tau_at).ln().abs())
            })
            .unwrap_or(idx[0])
    };
    let (lo, hi) = (
        c.ci95[nearest].0 / c.sigma[nearest],
        c.ci95[nearest].1 / c.sigma[nearest],
    );
    Term {
        value: Some(value),
        ci95: Some((value * lo, value * hi)),
        tau_range_s: Some((c.tau_s[idx[0]], c.tau_s[idx[idx.len() - 1]])),
        needs_record_s: None,
    }
}

/// The curve with a term's variance `f(τ)` taken out (floored at a tenth of the curve).
fn without(c: &AllanCurve, f: impl Fn(f64) -> f64) -> Vec<f64> {
    c.tau_s
        .iter()
        .zip(&c.sigma)
        .map(|(t, s)| (s * s - f(*t)).max(0.01 * s * s).sqrt())
        .collect()
}

pub fn terms(c: &AllanCurve) -> Option<NoiseTerms> {
    let n = c.tau_s.len();
    if n < 5 {
        return None;
    }
    let slopes: Vec<f64> = (0..n - 1).map(|i| slope(c, i)).collect();
    let near = |s: f64, k: f64| (s - k).abs() <= 0.15;
    // White: the longest run of −½ segments (a sensor's own filtering can bend the shortest
    // τ, so it need not be the leading one), both ends of each segment in the fit.
    let mut runs: Vec<Vec<usize>> = Vec::new();
    for i in 0..n - 1 {
        if near(slopes[i], -0.5) {
            match runs.last_mut() {
                Some(r) if r.last() == Some(&(i - 1)) => r.push(i),
                _ => runs.push(vec![i]),
            }
        }
    }
    let distance = |r: &Vec<usize>| {
        let (a, b) = (c.tau_s[r[0]], c.tau_s[r[r.len() - 1] + 1]);
        if a <= 1.0 && 1.0 <= b {
            0.0
        } else {
            a.ln().abs().min(b.ln().abs())
        }
    };
    // The longest run (most points: the best-determined line), the nearer 1 s on a tie.
    let white_idx: Vec<usize> = match runs.iter().max_by(|x, y| {
        x.len()
            .cmp(&y.len())
            .then(distance(y).total_cmp(&distance(x)))
    }) {
        Some(r) => {
            let mut idx = r.clone();
            idx.push(r[r.len() - 1] + 1);
            idx
        }
        None => vec![],
    };
    // No −½ stretch at all: the record does not show a white noise (say so, no number).
    let mut white = if white_idx.is_empty() {
        Term {
            value: None,
            ci95: None,
            tau_range_s: None,
            needs_record_s: None,
        }
    } else {
        fixed_slope_fit(c, &c.sigma, &white_idx, -0.5, 1.0)
    };
    let (i_min, sigma_min) = c
        .sigma
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, s)| (i, *s))?;
    // The record must reach well past a minimum to show it, and further to show the rise.
    let tau_max = c.tau_s[n - 1];
    let interior = i_min + 2 < n && slopes[i_min + 1..].iter().any(|s| *s > 0.15);
    let bias_instability = if interior {
        let (lo, hi) = c.ci95[i_min];
        Term {
            value: Some(sigma_min / 0.664),
            ci95: Some((lo / 0.664, hi / 0.664)),
            tau_range_s: Some((c.tau_s[i_min], c.tau_s[i_min])),
            needs_record_s: None,
        }
    } else {
        // The curve is still falling (or flat) at its end: the minimum lies beyond.
        Term::unobservable(10.0 * c.record_s)
    };
    let rising: Vec<usize> = (i_min..n - 1).filter(|&i| near(slopes[i], 0.5)).collect();
    let rate_random_walk = if interior && rising.len() >= 3 {
        let mut idx = rising.clone();
        idx.push(rising[rising.len() - 1] + 1);
        idx.dedup();
        // The white noise still adds N²/τ there: take it out before the +½ fit, then the
        // random walk's K²τ/3 out of the white noise's points and fit N again.
        let n0 = white.value.unwrap_or(0.0);
        let rrw = fixed_slope_fit(c, &without(c, |t| n0 * n0 / t), &idx, 0.5, 3.0);
        let k = rrw.value.unwrap_or(0.0);
        white = fixed_slope_fit(c, &without(c, |t| k * k * t / 3.0), &white_idx, -0.5, 1.0);
        let n1 = white.value.unwrap_or(0.0);
        fixed_slope_fit(c, &without(c, |t| n1 * n1 / t), &idx, 0.5, 3.0)
    } else {
        // A +½ stretch a decade long past the minimum: τ up to 10 τ_min (or beyond this
        // record's end), and the record nine times that.
        let tau_min = if interior { c.tau_s[i_min] } else { tau_max };
        Term::unobservable(9.0 * 10.0 * tau_min)
    };
    Some(NoiseTerms {
        white,
        bias_instability,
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

    /// A rate at rest: white noise of density `density` plus a random walk of `k_rrw`.
    fn white_and_walk(n: usize, dt: f64, density: f64, k_rrw: f64, seed: u64) -> Vec<f64> {
        let mut rng = Rng(seed);
        let mut bias = 0.0;
        (0..n)
            .map(|_| {
                bias += k_rrw * dt.sqrt() * rng.gauss();
                density / dt.sqrt() * rng.gauss() + bias
            })
            .collect()
    }

    #[test]
    fn an_hour_at_rest_of_known_noise_gives_its_terms_within_ten_percent() {
        // A simulated static hour at 100 Hz: white noise N and a rate random walk K.
        let dt: f64 = 0.01;
        let n = 360_000;
        let (density, k_rrw) = (0.0009, 1e-4);
        let rate = white_and_walk(n, dt, density, k_rrw, 0x0a11_a4de);
        let c = allan_deviation(&rate, dt);
        let f = terms(&c).unwrap();
        let nd = f.white.value.unwrap();
        let k = f
            .rate_random_walk
            .value
            .expect("an hour shows the random walk");
        eprintln!(
            "1 h at rest: N {nd:.4e} ({:+.1} %, 95 % {:?}), K {k:.4e} ({:+.1} %, 95 % {:?}, τ {:?} s)",
            (nd / density - 1.0) * 100.0,
            f.white.ci95,
            (k / k_rrw - 1.0) * 100.0,
            f.rate_random_walk.ci95,
            f.rate_random_walk.tau_range_s
        );
        assert!(
            (nd / density - 1.0).abs() < 0.1,
            "N {nd} vs {density}: {f:?}"
        );
        assert!((k / k_rrw - 1.0).abs() < 0.1, "K {k} vs {k_rrw}: {f:?}");
        // The intervals hold the truth, and the fit ranges are where the slopes are.
        let (lo, hi) = f.white.ci95.unwrap();
        assert!(lo < density && density < hi, "{f:?}");
        let (lo, hi) = f.rate_random_walk.ci95.unwrap();
        assert!(lo < k_rrw && k_rrw < hi, "{f:?}");
        let (a, b) = f.rate_random_walk.tau_range_s.unwrap();
        assert!(a > 10.0 && b <= 400.0, "{f:?}");
    }

    #[test]
    fn a_short_record_reports_what_it_cannot_show_instead_of_its_last_point() {
        // 20 s of white noise: the curve falls to its end; no minimum, no random walk.
        let dt: f64 = 0.005;
        let mut rng = Rng(0x5107_7e57);
        let rate: Vec<f64> = (0..4000).map(|_| 0.001 / dt.sqrt() * rng.gauss()).collect();
        let f = terms(&allan_deviation(&rate, dt)).unwrap();
        assert!(f.white.observable());
        assert!(
            !f.bias_instability.observable() && !f.rate_random_walk.observable(),
            "{f:?}"
        );
        assert!(f.bias_instability.needs_record_s.unwrap() >= 200.0, "{f:?}");
    }

    #[test]
    fn white_noise_and_a_random_walk_are_read_off_at_their_known_levels() {
        let dt: f64 = 0.005;
        let n = 400_000; // 2000 s
        let density = 0.0009; // rad/s/√Hz
        let k_rrw = 2e-5; // rad/s²/√Hz
        let rate = white_and_walk(n, dt, density, k_rrw, 0x1234_5678_9abc);
        let c = allan_deviation(&rate, dt);
        let f = terms(&c).unwrap();
        let nd = f.white.value.unwrap();
        assert!((nd / density - 1.0).abs() < 0.05, "{f:?}");
        let k = f
            .rate_random_walk
            .value
            .expect("the random walk shows at long τ");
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
        let f = terms(&c).unwrap();
        assert!((f.white.value.unwrap() / 0.0002 - 1.0).abs() < 0.1, "{f:?}");
        let b = f
            .bias_instability
            .value
            .expect("the minimum is inside the curve");
        assert!(b > 0.0 && b < peak / 0.664 * 1.01, "{f:?}");
    }
}
