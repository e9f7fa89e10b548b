//! Time offset and clock drift between two records, from the angular-rate magnitude (the
//! gyro's |ω| against the |ω| of the differentiated reference orientation: a magnitude needs
//! no frame alignment).
//!
//! Contract: [`time_offset`] returns `offset_s` such that reference time `t_ref = t_imu +
//! offset_s` describes the same instant (a reference that lags the IMU has a positive
//! offset). The coarse offset is the peak of the normalised cross-correlation over whole
//! IMU samples within ±`max_lag_s`; it is refined to a fraction of a sample by maximising the
//! correlation over a continuous lag (the reference linearly interpolated), by golden-section
//! search. [`clock_drift`] fits the offsets of consecutive windows with a line: its slope is
//! the drift (reference clock rate − 1), in ppm.

/// A uniformly sampled signal: value k at `t0_s + k · dt_s`.
#[derive(Debug, Clone)]
pub struct Uniform {
    pub t0_s: f64,
    pub dt_s: f64,
    pub v: Vec<f64>,
}

impl Uniform {
    /// Linear interpolation; `None` outside the samples.
    pub fn at(&self, t_s: f64) -> Option<f64> {
        let x = (t_s - self.t0_s) / self.dt_s;
        if x < 0.0 || x > (self.v.len() - 1) as f64 || self.v.len() < 2 {
            return None;
        }
        let i = (x.floor() as usize).min(self.v.len() - 2);
        let f = x - i as f64;
        Some(self.v[i] * (1.0 - f) + self.v[i + 1] * f)
    }
}

/// Resamples (t, v) pairs (t increasing, NaN values dropped) on a grid; across a gap of more
/// than three times the median spacing the grid holds NaN (a gap is not bridged).
pub fn resample(t_s: &[f64], v: &[f64], dt_s: f64) -> Uniform {
    let pts: Vec<(f64, f64)> = t_s
        .iter()
        .zip(v)
        .filter(|(_, x)| x.is_finite())
        .map(|(t, x)| (*t, *x))
        .collect();
    if pts.len() < 2 {
        return Uniform {
            t0_s: 0.0,
            dt_s,
            v: Vec::new(),
        };
    }
    let mut spacing: Vec<f64> = pts.windows(2).map(|w| w[1].0 - w[0].0).collect();
    spacing.sort_by(|a, b| a.total_cmp(b));
    let gap_s = 3.0 * spacing[spacing.len() / 2];
    let (t0, t1) = (pts[0].0, pts[pts.len() - 1].0);
    let n = ((t1 - t0) / dt_s).floor() as usize + 1;
    let mut out = Vec::with_capacity(n);
    let mut j = 0;
    for k in 0..n {
        let t = t0 + k as f64 * dt_s;
        while j + 2 < pts.len() && pts[j + 1].0 < t {
            j += 1;
        }
        let (a, b) = (pts[j], pts[(j + 1).min(pts.len() - 1)]);
        if b.0 - a.0 > gap_s {
            out.push(f64::NAN);
            continue;
        }
        let f = if b.0 > a.0 {
            ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        out.push(a.1 + (b.1 - a.1) * f);
    }
    Uniform {
        t0_s: t0,
        dt_s,
        v: out,
    }
}

/// Pearson correlation of `imu[k]` against `reference(t_k + lag)` over the overlap.
fn correlation(
    imu: &Uniform,
    reference: &Uniform,
    lag_s: f64,
    range: (usize, usize),
    stride: usize,
) -> f64 {
    let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for k in (range.0..range.1).step_by(stride.max(1)) {
        let t = imu.t0_s + k as f64 * imu.dt_s;
        // A gap (NaN) in either signal is left out, never bridged.
        if let Some(b) = reference.at(t + lag_s).filter(|b| b.is_finite()) {
            let a = imu.v[k];
            if !a.is_finite() {
                continue;
            }
            n += 1.0;
            sa += a;
            sb += b;
            saa += a * a;
            sbb += b * b;
            sab += a * b;
        }
    }
    if n < 10.0 {
        return f64::NEG_INFINITY;
    }
    let cov = sab - sa * sb / n;
    let va = saa - sa * sa / n;
    let vb = sbb - sb * sb / n;
    if va <= 0.0 || vb <= 0.0 {
        return f64::NEG_INFINITY;
    }
    cov / (va * vb).sqrt()
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Offset {
    pub offset_s: f64,
    /// Correlation at the offset (1 = identical shapes).
    pub correlation: f64,
}

/// The offset within `center_s ± max_lag_s` over IMU samples `range` (both signals on
/// grids; the IMU's is the lag grid).
pub fn time_offset_in(
    imu: &Uniform,
    reference: &Uniform,
    center_s: f64,
    max_lag_s: f64,
    range: (usize, usize),
) -> Offset {
    // Coarse: both signals averaged over blocks of `d` samples, every lag of one block;
    // then every lag of one sample around the best block; then a continuous refinement.
    let d = 8usize;
    let block = |u: &Uniform| Uniform {
        t0_s: u.t0_s + 0.5 * (d - 1) as f64 * u.dt_s,
        dt_s: u.dt_s * d as f64,
        v: u.v
            .chunks_exact(d)
            .map(|c| c.iter().sum::<f64>() / d as f64)
            .collect(),
    };
    let (imu_d, ref_d) = (block(imu), block(reference));
    let range_d = (range.0 / d, range.1 / d);
    let steps_d = (max_lag_s / imu_d.dt_s).ceil() as i64;
    let mut best_d = (0i64, f64::NEG_INFINITY);
    for s in -steps_d..=steps_d {
        let c = correlation(&imu_d, &ref_d, center_s + s as f64 * imu_d.dt_s, range_d, 1);
        if c > best_d.1 {
            best_d = (s, c);
        }
    }
    let center = center_s + best_d.0 as f64 * imu_d.dt_s;
    let mut best = (0i64, f64::NEG_INFINITY);
    for s in -(d as i64)..=(d as i64) {
        let c = correlation(imu, reference, center + s as f64 * imu.dt_s, range, 4);
        if c > best.1 {
            best = (s, c);
        }
    }
    // Fine: golden-section search on the continuous lag around the peak.
    let (mut lo, mut hi) = (
        center + (best.0 as f64 - 1.0) * imu.dt_s,
        center + (best.0 as f64 + 1.0) * imu.dt_s,
    );
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let mut x1 = hi - g * (hi - lo);
    let mut x2 = lo + g * (hi - lo);
    let mut f1 = correlation(imu, reference, x1, range, 1);
    let mut f2 = correlation(imu, reference, x2, range, 1);
    for _ in 0..22 {
        if f1 < f2 {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + g * (hi - lo);
            f2 = correlation(imu, reference, x2, range, 1);
        } else {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - g * (hi - lo);
            f1 = correlation(imu, reference, x1, range, 1);
        }
    }
    let offset_s = 0.5 * (lo + hi);
    Offset {
        offset_s,
        correlation: correlation(imu, reference, offset_s, range, 1),
    }
}

/// The correlation against the lag, `points` lags evenly over `center_s ± half_span_s`
/// (for the report's plot; every 4th sample).
pub fn correlation_curve(
    imu: &Uniform,
    reference: &Uniform,
    center_s: f64,
    half_span_s: f64,
    points: usize,
) -> Vec<(f64, f64)> {
    (0..points)
        .map(|i| {
            let lag =
                center_s - half_span_s + 2.0 * half_span_s * i as f64 / (points - 1).max(1) as f64;
            (lag, correlation(imu, reference, lag, (0, imu.v.len()), 4))
        })
        .filter(|p| p.1.is_finite())
        .collect()
}

/// The offset over the whole IMU record.
pub fn time_offset(imu: &Uniform, reference: &Uniform, max_lag_s: f64) -> Offset {
    time_offset_in(imu, reference, 0.0, max_lag_s, (0, imu.v.len()))
}

#[derive(Debug, Clone, PartialEq)]
pub struct Drift {
    /// Reference clock rate − 1, parts per million (positive: the reference clock runs fast).
    pub drift_ppm: f64,
    /// The window offsets the line was fitted to: (IMU time at the window centre, offset).
    pub windows: Vec<(f64, f64)>,
}

/// Offsets of `n_windows` consecutive windows, and the line through them.
pub fn clock_drift(
    imu: &Uniform,
    reference: &Uniform,
    around_s: f64,
    n_windows: usize,
) -> Option<Drift> {
    let len = imu.v.len();
    if n_windows < 2 || len < n_windows * 100 {
        return None;
    }
    let w = len / n_windows;
    let mut windows = Vec::new();
    for i in 0..n_windows {
        let range = (i * w, (i + 1) * w);
        // Search near the global offset: the drift is small within a record.
        let o = time_offset_in(imu, reference, around_s, 0.05, range);
        if o.correlation > 0.5 {
            let t = imu.t0_s + (range.0 + range.1) as f64 * 0.5 * imu.dt_s;
            windows.push((t, o.offset_s));
        }
    }
    if windows.len() < 2 {
        return None;
    }
    let n = windows.len() as f64;
    let mt = windows.iter().map(|w| w.0).sum::<f64>() / n;
    let mo = windows.iter().map(|w| w.1).sum::<f64>() / n;
    let stt: f64 = windows.iter().map(|w| (w.0 - mt).powi(2)).sum();
    let sto: f64 = windows.iter().map(|w| (w.0 - mt) * (w.1 - mo)).sum();
    let slope = if stt > 0.0 { sto / stt } else { 0.0 };
    Some(Drift {
        drift_ppm: slope * 1e6,
        windows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rich, smooth |ω|-like signal.
    fn signal(t: f64) -> f64 {
        1.0 + 0.6 * (1.3 * t).sin()
            + 0.3 * (3.7 * t + 0.4).sin()
            + 0.2 * (0.31 * t).cos()
            + 0.15 * (7.9 * t).sin()
    }

    #[test]
    fn a_known_offset_is_recovered_to_a_fraction_of_a_sample() {
        let dt = 1.0 / 285.714;
        let offset = 0.1375;
        let n = 30_000;
        let imu = Uniform {
            t0_s: 0.0,
            dt_s: dt,
            v: (0..n).map(|k| signal(k as f64 * dt)).collect(),
        };
        // The reference shows the same motion `offset` later on its clock.
        let reference = Uniform {
            t0_s: 0.0,
            dt_s: dt,
            v: (0..n).map(|k| signal(k as f64 * dt - offset)).collect(),
        };
        let o = time_offset(&imu, &reference, 1.0);
        assert!((o.offset_s - offset).abs() < 2e-4, "{o:?}");
        assert!(o.correlation > 0.999);
    }

    #[test]
    fn a_clock_running_fast_shows_as_drift() {
        let dt = 0.005;
        let n = 60_000; // 300 s
        let ppm = 200.0;
        let imu = Uniform {
            t0_s: 0.0,
            dt_s: dt,
            v: (0..n).map(|k| signal(k as f64 * dt)).collect(),
        };
        // Reference clock: t_ref = t·(1 + ppm·1e-6) + 0.02.
        let reference = Uniform {
            t0_s: 0.0,
            dt_s: dt,
            v: (0..n)
                .map(|k| {
                    let tr = k as f64 * dt;
                    signal((tr - 0.02) / (1.0 + ppm * 1e-6))
                })
                .collect(),
        };
        let o = time_offset(&imu, &reference, 0.5);
        let d = clock_drift(&imu, &reference, o.offset_s, 8).unwrap();
        assert!((d.drift_ppm - ppm).abs() < 10.0, "{d:?}");
    }

    #[test]
    fn resampling_bridges_gaps_and_keeps_the_values() {
        let t: Vec<f64> = (0..100).map(|k| k as f64 * 0.01).collect();
        let mut v: Vec<f64> = t.iter().map(|t| 2.0 * t).collect();
        v[50] = f64::NAN;
        let u = resample(&t, &v, 0.005);
        assert!((u.at(0.5).unwrap() - 1.0).abs() < 1e-9);
        assert!((u.at(0.255).unwrap() - 0.51).abs() < 1e-9);
    }
}
