//! Butterworth low-pass filter: order n as cascaded second-order sections (and one
//! first-order section for odd n), by the bilinear transform with a pre-warped cut-off;
//! applied forward and backward ([`filtfilt`]) so the comparison sees no phase delay (the
//! magnitude is then squared: −6 dB at the cut-off).

#[derive(Debug, Clone, Copy)]
struct Section {
    b: [f64; 3],
    a: [f64; 3],
}

#[derive(Debug, Clone)]
pub struct Butterworth {
    sections: Vec<Section>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ButterError {
    #[error("cut-off {cutoff_hz} Hz must be above 0 and below half the sample rate {fs_hz} Hz")]
    Cutoff { cutoff_hz: f64, fs_hz: f64 },
    #[error("order {0} must be 1 ..= 10")]
    Order(usize),
}

impl Butterworth {
    pub fn low_pass(order: usize, cutoff_hz: f64, fs_hz: f64) -> Result<Self, ButterError> {
        if !(1..=10).contains(&order) {
            return Err(ButterError::Order(order));
        }
        if !(cutoff_hz > 0.0 && cutoff_hz < fs_hz / 2.0) {
            return Err(ButterError::Cutoff { cutoff_hz, fs_hz });
        }
        // Pre-warped analogue cut-off for the bilinear transform s = 2 fs (z − 1)/(z + 1).
        let k = (core::f64::consts::PI * cutoff_hz / fs_hz).tan();
        let mut sections = Vec::new();
        for i in 0..order / 2 {
            // Pole pair angle of the analogue prototype.
            let theta = core::f64::consts::PI * (2 * i + 1) as f64 / (2 * order) as f64;
            let q2 = 2.0 * theta.sin(); // s² + q2·s + 1
            let norm = 1.0 + q2 * k + k * k;
            let b0 = k * k / norm;
            sections.push(Section {
                b: [b0, 2.0 * b0, b0],
                a: [
                    1.0,
                    2.0 * (k * k - 1.0) / norm,
                    (1.0 - q2 * k + k * k) / norm,
                ],
            });
        }
        if order % 2 == 1 {
            let norm = 1.0 + k;
            sections.push(Section {
                b: [k / norm, k / norm, 0.0],
                a: [1.0, (k - 1.0) / norm, 0.0],
            });
        }
        Ok(Self { sections })
    }

    /// Filters `x` forward (direct form II transposed, state from the first sample).
    pub fn filter(&self, x: &[f64]) -> Vec<f64> {
        let mut y = x.to_vec();
        for s in &self.sections {
            // Start in steady state for the first value, so there is no start-up transient.
            let x0 = y.first().copied().unwrap_or(0.0);
            let dc = (s.b[0] + s.b[1] + s.b[2]) / (s.a[0] + s.a[1] + s.a[2]);
            let y0 = x0 * dc;
            let mut z2 = s.b[2] * x0 - s.a[2] * y0;
            let mut z1 = s.b[1] * x0 - s.a[1] * y0 + z2;
            for v in y.iter_mut() {
                let input = *v;
                let out = s.b[0] * input + z1;
                z1 = s.b[1] * input - s.a[1] * out + z2;
                z2 = s.b[2] * input - s.a[2] * out;
                *v = out;
            }
        }
        y
    }
}

/// Zero-phase: forward, then backward.
pub fn filtfilt(f: &Butterworth, x: &[f64]) -> Vec<f64> {
    let mut y = f.filter(x);
    y.reverse();
    let mut z = f.filter(&y);
    z.reverse();
    z
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gain(f: &Butterworth, freq: f64, fs: f64) -> f64 {
        let n = (fs * 20.0) as usize;
        let x: Vec<f64> = (0..n)
            .map(|k| (2.0 * core::f64::consts::PI * freq * k as f64 / fs).sin())
            .collect();
        let y = f.filter(&x);
        let tail = &y[n / 2..];
        (tail.iter().map(|v| v * v).sum::<f64>() / tail.len() as f64 * 2.0).sqrt()
    }

    #[test]
    fn the_magnitude_is_flat_below_3_db_at_and_steep_above_the_cut_off() {
        let fs = 285.714;
        for order in [1, 2, 4, 5] {
            let f = Butterworth::low_pass(order, 10.0, fs).unwrap();
            assert!((gain(&f, 1.0, fs) - 1.0).abs() < 0.01, "order {order}");
            assert!(
                (gain(&f, 10.0, fs) - core::f64::consts::FRAC_1_SQRT_2).abs() < 0.01,
                "order {order}"
            );
            let expect = 1.0 / (1.0 + 4f64.powi(2 * order as i32)).sqrt();
            assert!(gain(&f, 40.0, fs) < expect * 1.5 + 1e-3, "order {order}");
        }
        // DC passes unchanged, with no start-up transient.
        let f = Butterworth::low_pass(4, 5.0, 100.0).unwrap();
        let y = filtfilt(&f, &[3.0; 500]);
        assert!(y.iter().all(|v| (v - 3.0).abs() < 1e-9));
        assert!(Butterworth::low_pass(4, 60.0, 100.0).is_err());
        assert!(Butterworth::low_pass(0, 5.0, 100.0).is_err());
    }
}
