//! The records' real time stamps: what the IMU's show (gaps, duplicates, jitter) and the
//! camera's clock against the host's.
//!
//! Contract:
//! - [`median_period_s`]: the nominal period, the median spacing of the stamps.
//! - [`imu_time_quality`]: a gap is a spacing over [`GAP_FACTOR`] × the period (its missing
//!   samples counted), jitter the RMS deviation of the other spacings from their mean;
//!   duplicates are counted where the record is read.
//! - [`camera_clock`]: with each frame's receive time on the host and its capture time on the
//!   camera's clock, the delay `receive − capture` is the clock offset plus a transport
//!   latency that is never negative; the offset and the drift are the line under the delays
//!   (fitted by least squares to the smallest delay of each of [`CLOCK_WINDOWS`] windows,
//!   then lowered until none of them is under it), so the receive jitter does not enter. The offset therefore includes the smallest transport
//!   latency (the two cannot be told apart from one stream), which is what re-stamping the
//!   frames by their capture time needs.

/// A spacing over this many periods is a gap.
pub const GAP_FACTOR: f64 = 1.5;
/// Windows of the camera-clock fit.
pub const CLOCK_WINDOWS: usize = 24;

pub fn median_period_s(t_s: &[f64]) -> f64 {
    let mut d: Vec<f64> = t_s
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    d.sort_by(|a, b| a.total_cmp(b));
    d[d.len() / 2]
}

/// What an IMU's stamps show.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TimeQuality {
    pub period_s: f64,
    pub gaps: usize,
    /// Samples the gaps are missing (spacing / period − 1, rounded, summed).
    pub missing_samples: usize,
    pub longest_gap_s: f64,
    pub duplicates: usize,
    /// RMS deviation of the spacings (gaps aside) from their mean, s (white jitter of the
    /// stamps themselves shows here √2 larger).
    pub jitter_s: f64,
}

pub fn imu_time_quality(t_s: &[f64], duplicates: usize) -> TimeQuality {
    let period = median_period_s(t_s);
    let mut q = TimeQuality {
        period_s: period,
        duplicates,
        ..TimeQuality::default()
    };
    if period <= 0.0 {
        return q;
    }
    let mut regular = Vec::with_capacity(t_s.len());
    for w in t_s.windows(2) {
        let d = w[1] - w[0];
        if d > GAP_FACTOR * period {
            q.gaps += 1;
            q.missing_samples += ((d / period).round() as usize).saturating_sub(1);
            q.longest_gap_s = q.longest_gap_s.max(d);
        } else {
            regular.push(d);
        }
    }
    if !regular.is_empty() {
        let n = regular.len() as f64;
        let mean = regular.iter().sum::<f64>() / n;
        q.jitter_s = (regular.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    }
    q
}

/// The camera's clock against the host's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraClock {
    /// Host time − camera time at the middle of the record (the smallest transport latency
    /// included), s.
    pub offset_s: f64,
    /// How much faster the camera's clock runs than the host's, ppm.
    pub drift_ppm: f64,
    /// The middle of the record, camera time, s.
    pub mid_capture_s: f64,
    /// The receive delay above the line: median and 95th percentile, s.
    pub delay_median_s: f64,
    pub delay_p95_s: f64,
}

impl CameraClock {
    /// A capture time on the host's clock.
    pub fn to_host(&self, capture_s: f64) -> f64 {
        // host = capture + offset + slope·(capture − mid), slope = 1/(1+drift) − 1 ≈ −drift.
        let slope = 1.0 / (1.0 + self.drift_ppm * 1e-6) - 1.0;
        capture_s + self.offset_s + slope * (capture_s - self.mid_capture_s)
    }
}

pub fn camera_clock(receive_s: &[f64], capture_s: &[f64]) -> Option<CameraClock> {
    let n = receive_s.len().min(capture_s.len());
    if n < CLOCK_WINDOWS * 4 {
        return None;
    }
    let delay: Vec<f64> = (0..n).map(|k| receive_s[k] - capture_s[k]).collect();
    let finite: Vec<usize> = (0..n).filter(|&k| delay[k].is_finite()).collect();
    if finite.len() < CLOCK_WINDOWS * 4 {
        return None;
    }
    let per = n / CLOCK_WINDOWS;
    let floor: Vec<(f64, f64)> = (0..CLOCK_WINDOWS)
        .filter_map(|w| {
            (w * per..(w + 1) * per)
                .filter(|&k| delay[k].is_finite() && capture_s[k].is_finite())
                .min_by(|&a, &b| delay[a].total_cmp(&delay[b]))
                .map(|k| (capture_s[k], delay[k]))
        })
        .collect();
    let m = floor.len() as f64;
    let mx = floor.iter().map(|p| p.0).sum::<f64>() / m;
    let my = floor.iter().map(|p| p.1).sum::<f64>() / m;
    let sxx: f64 = floor.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = floor.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let slope = sxy / sxx;
    let mid = 0.5 * (capture_s[finite[0]] + capture_s[finite[finite.len() - 1]]);
    // Lowered until no window's smallest delay is under it: the line under the delays.
    let below = floor
        .iter()
        .map(|p| p.1 - (my + slope * (p.0 - mx)))
        .fold(0.0, f64::min);
    let offset = my + below + slope * (mid - mx);
    let mut above: Vec<f64> = (0..n)
        .map(|k| delay[k] - (offset + slope * (capture_s[k] - mid)))
        .filter(|v| v.is_finite())
        .collect();
    if above.is_empty() {
        return None;
    }
    above.sort_by(|a, b| a.total_cmp(b));
    let pct = |q: f64| above[((above.len() - 1) as f64 * q) as usize];
    Some(CameraClock {
        offset_s: offset,
        drift_ppm: (1.0 / (1.0 + slope) - 1.0) * 1e6,
        mid_capture_s: mid,
        delay_median_s: pct(0.5),
        delay_p95_s: pct(0.95),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_their_missing_samples_and_the_jitter_are_counted() {
        let mut t: Vec<f64> = (0..1000).map(|k| k as f64 * 0.005).collect();
        t.drain(100..112); // a burst of 12 lost
        t.drain(500..503); // and 3
        for (k, v) in t.iter_mut().enumerate() {
            *v += if k % 2 == 0 { 20e-6 } else { -20e-6 };
        }
        let q = imu_time_quality(&t, 2);
        assert!((q.period_s - 0.005).abs() < 1e-4, "{q:?}");
        assert_eq!((q.gaps, q.missing_samples, q.duplicates), (2, 15, 2));
        assert!((q.longest_gap_s - 13.0 * 0.005).abs() < 1e-4);
        assert!((q.jitter_s - 40e-6).abs() < 5e-6, "{q:?}");
    }

    #[test]
    fn the_camera_clock_is_found_under_the_receive_jitter() {
        // Camera clock 50 ppm fast and 12.3 s ahead; 4 ms transport, up to 20 ms jitter.
        let (mut rx, mut cap) = (vec![], vec![]);
        let mut s = 99u64;
        for k in 0..36_000 {
            let t = k as f64 / 120.0; // 5 minutes at 120 Hz
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let u = (s >> 11) as f64 / (1u64 << 53) as f64;
            cap.push(t * (1.0 + 50e-6) + 12.3);
            rx.push(t + 0.004 - 0.005 * (1.0 - u).ln().min(4.0));
        }
        let c = camera_clock(&rx, &cap).unwrap();
        assert!((c.drift_ppm - 50.0).abs() < 2.0, "{c:?}");
        let mid_true = 150.0;
        let host_mid = c.to_host(mid_true * (1.0 + 50e-6) + 12.3);
        assert!(
            (host_mid - (mid_true + 0.004)).abs() < 0.5e-3,
            "{c:?} {host_mid}"
        );
        assert!(c.delay_median_s > 0.002 && c.delay_p95_s < 0.03, "{c:?}");
    }
}
