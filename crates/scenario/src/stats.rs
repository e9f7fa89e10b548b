//! Error statistics for scoring an estimate against the truth.

/// Running RMS and mean absolute value of a stream of errors (0 when empty).
#[derive(Debug, Clone, Copy, Default)]
pub struct ErrorStats {
    sum_sq: f64,
    sum_abs: f64,
    n: u64,
}

impl ErrorStats {
    pub fn add(&mut self, e: f64) {
        self.sum_sq += e * e;
        self.sum_abs += e.abs();
        self.n += 1;
    }

    pub fn rms(&self) -> f64 {
        (self.sum_sq / self.n.max(1) as f64).sqrt()
    }

    pub fn mae(&self) -> f64 {
        self.sum_abs / self.n.max(1) as f64
    }

    pub fn count(&self) -> u64 {
        self.n
    }
}
