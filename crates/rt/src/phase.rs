//! Waking just before a periodic stream's next sample: a timer phase-locked to the stream.
//!
//! Contract:
//! - [`PhaseLock`] learns a stream's period and phase from the publisher's own send times
//!   (`sent_ns` of each sample it is given), so the consumer's polling jitter does not move
//!   the lock; nor does one late sample: the phase is a prediction on the period grid that
//!   each sample corrects by a quarter of its error (a sample after a gap, earlier than the
//!   guard or more than half a period off the grid re-locks on it). The period starts at the nominal one and
//!   follows the measured one (an exponential average of sample intervals within ±20 % of
//!   nominal).
//! - [`PhaseLock::wake_at_ns`] is when to stop sleeping: the next sample's predicted send
//!   time minus the guard (which covers the timer's wake-up lateness). The consumer then
//!   polls until the sample arrives or its own fallback deadline passes.
//! - Pure arithmetic on the times it is given: no clock, no syscall, no allocation.

/// The phase lock of one periodic stream.
#[derive(Debug, Clone)]
pub struct PhaseLock {
    nominal_period_ns: f64,
    period_ns: f64,
    guard_ns: u64,
    last_sent_ns: Option<u64>,
    /// The grid's time of the last sample, ns (its send time less its own jitter).
    phase_ns: Option<f64>,
}

impl PhaseLock {
    pub fn new(nominal_period_ns: u64, guard_ns: u64) -> Self {
        Self {
            nominal_period_ns: nominal_period_ns as f64,
            period_ns: nominal_period_ns as f64,
            guard_ns,
            last_sent_ns: None,
            phase_ns: None,
        }
    }

    /// One sample of the stream, sent at `sent_ns` by its publisher.
    pub fn sample(&mut self, sent_ns: u64) {
        if let Some(last) = self.last_sent_ns {
            let dt = sent_ns.saturating_sub(last) as f64;
            if (dt - self.nominal_period_ns).abs() < 0.2 * self.nominal_period_ns {
                self.period_ns += (dt - self.period_ns) / 64.0;
            }
        }
        self.last_sent_ns = Some(sent_ns);
        let t = sent_ns as f64;
        self.phase_ns = Some(match self.phase_ns {
            Some(p) => {
                // The grid point nearest this sample, and its error against it.
                let k = ((t - p) / self.period_ns).round().max(1.0);
                let predicted = p + k * self.period_ns;
                let err = t - predicted;
                // A sample after a gap, or earlier than the guard (send jitter only makes a
                // sample late: an early one means the stream's phase moved), re-locks on it.
                if k > 1.0 || err < -(self.guard_ns as f64) || err.abs() >= 0.5 * self.period_ns {
                    t
                } else {
                    predicted + err / 4.0
                }
            }
            None => t,
        });
    }

    /// Forgets the phase (a restarted stream); the period learnt is kept.
    pub fn reset(&mut self) {
        self.last_sent_ns = None;
        self.phase_ns = None;
    }

    /// The measured period, ns.
    pub fn period_ns(&self) -> f64 {
        self.period_ns
    }

    /// When the next sample is expected to be sent; `None` before the first sample.
    pub fn next_expected_ns(&self) -> Option<u64> {
        self.phase_ns.map(|p| (p + self.period_ns) as u64)
    }

    /// When to wake for the next sample (`guard_ns` before it is due); `None` before the
    /// first sample.
    pub fn wake_at_ns(&self) -> Option<u64> {
        self.next_expected_ns()
            .map(|t| t.saturating_sub(self.guard_ns))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lock_wakes_a_guard_before_the_next_sample_of_a_steady_stream() {
        let mut p = PhaseLock::new(1_000_000, 100_000);
        assert_eq!(p.wake_at_ns(), None);
        for k in 0..10u64 {
            p.sample(5_000_000 + k * 1_000_000);
        }
        assert_eq!(p.next_expected_ns(), Some(15_000_000));
        assert_eq!(p.wake_at_ns(), Some(14_900_000));
    }

    #[test]
    fn the_lock_follows_a_stream_slower_than_nominal_and_ignores_gaps() {
        // The ADIS16354 at 819.2 Hz against a nominal 1 kHz is beyond ±20 %: nominal must be
        // the stream's own; here the part's clock is 1 % slow.
        let period = 1_220_703.0 * 1.01;
        let mut p = PhaseLock::new(1_220_703, 150_000);
        let mut t = 1e9;
        for k in 0..2000 {
            // A 30 ms gap once: not a period.
            t += if k == 1000 { 30e6 } else { period };
            p.sample(t as u64);
        }
        assert!((p.period_ns() - period).abs() < 100.0, "{}", p.period_ns());
        let next = p.next_expected_ns().unwrap() as f64;
        assert!((next - (t + period)).abs() < 200.0);
    }

    #[test]
    fn an_early_sample_or_one_after_a_gap_re_locks_at_once() {
        let mut p = PhaseLock::new(1_000_000, 100_000);
        for k in 0..50u64 {
            p.sample(k * 1_000_000);
        }
        // A restarted stream 300 µs earlier on the grid.
        p.sample(50 * 1_000_000 - 300_000);
        assert_eq!(p.next_expected_ns(), Some(51 * 1_000_000 - 300_000));
        // A 5 ms gap, then a sample 200 µs late: the new phase at once.
        p.sample(55 * 1_000_000 + 200_000);
        assert_eq!(p.next_expected_ns(), Some(56 * 1_000_000 + 200_000));
        p.reset();
        assert_eq!(p.next_expected_ns(), None);
    }

    #[test]
    fn one_late_sample_moves_the_lock_by_a_quarter_of_its_lateness_only() {
        let mut p = PhaseLock::new(1_000_000, 100_000);
        for k in 0..100u64 {
            p.sample(k * 1_000_000);
        }
        // 400 µs late (a publisher held off its core once).
        p.sample(100 * 1_000_000 + 400_000);
        assert_eq!(p.next_expected_ns(), Some(101 * 1_000_000 + 100_000));
        // Back on the grid, the lock returns towards it.
        for k in 101..120u64 {
            p.sample(k * 1_000_000);
        }
        let off = p.next_expected_ns().unwrap() as i64 - 120 * 1_000_000;
        assert!(off.abs() < 1_000, "{off}");
    }
}
