//! The estimator's deadline monitor: input deadlines, compute budget, end-to-end latency.
//!
//! Contract: all histograms are allocated in [`DeadlineMonitor::new`]; recording never
//! allocates (values beyond the highest trackable value saturate). Values are nanoseconds.

use hdrhistogram::Histogram;

/// p50, p99, p99.9 and max of a histogram, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Percentiles {
    pub p50: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
    pub count: u64,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            p50: h.value_at_quantile(0.5),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
            count: h.len(),
        }
    }

    pub fn as_array(&self) -> [u64; 4] {
        [self.p50, self.p99, self.p999, self.max]
    }
}

/// Builds a histogram of 1 ns … 60 s at 3 significant digits.
pub fn new_histogram() -> Histogram<u64> {
    match Histogram::new_with_bounds(1, 60_000_000_000, 3) {
        Ok(h) => h,
        // The bounds above are valid constants; fall back to auto-resize only if the crate
        // ever disagrees.
        Err(_) => Histogram::new(3).unwrap_or_else(|_| unreachable_histogram()),
    }
}

fn unreachable_histogram() -> Histogram<u64> {
    // sigfig 3 is always accepted by Histogram::new.
    #[allow(clippy::expect_used)]
    Histogram::new(3).expect("sigfig 3 is valid")
}

/// Limits of the deadline contract.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeadlineLimits {
    /// No IMU sample within this long after the previous one is a miss, ns (1.5 periods).
    pub imu_deadline_ns: u64,
    /// Receive-to-publish time above this is an overrun, ns.
    pub compute_budget_ns: u64,
}

/// Per-cycle deadline bookkeeping.
#[derive(Debug)]
pub struct DeadlineMonitor {
    limits: DeadlineLimits,
    /// Publish time − IMU stamp, whole run.
    pub e2e: Histogram<u64>,
    /// Receive → publish, whole run.
    pub compute: Histogram<u64>,
    /// Same two over the current report window (reset by the health reporter).
    pub e2e_window: Histogram<u64>,
    pub compute_window: Histogram<u64>,
    pub deadline_misses: u64,
    pub overruns: u64,
    /// Misses since the last IMU sample; overruns since the last cycle within budget.
    pub consecutive_misses: u64,
    pub consecutive_overruns: u64,
    last_imu_rx_ns: Option<u64>,
}

impl DeadlineMonitor {
    pub fn new(limits: DeadlineLimits) -> Self {
        Self {
            limits,
            e2e: new_histogram(),
            compute: new_histogram(),
            e2e_window: new_histogram(),
            compute_window: new_histogram(),
            deadline_misses: 0,
            overruns: 0,
            consecutive_misses: 0,
            consecutive_overruns: 0,
            last_imu_rx_ns: None,
        }
    }

    pub fn limits(&self) -> &DeadlineLimits {
        &self.limits
    }

    /// Checks the IMU input deadline at `now_ns`: true (and one miss counted per elapsed
    /// deadline) when no sample arrived within the deadline.
    pub fn check_imu_deadline(&mut self, now_ns: u64) -> bool {
        match self.last_imu_rx_ns {
            Some(last) if now_ns > last + self.limits.imu_deadline_ns => {
                self.deadline_misses += 1;
                self.consecutive_misses += 1;
                // Re-arm so a long silence counts one miss per deadline, not per poll.
                self.last_imu_rx_ns = Some(now_ns);
                true
            }
            _ => false,
        }
    }

    /// Records one IMU arrival.
    pub fn imu_received(&mut self, rx_ns: u64) {
        self.last_imu_rx_ns = Some(rx_ns);
        self.consecutive_misses = 0;
    }

    /// Judges the compute time of one cycle, from receiving its IMU sample to having its
    /// estimate ready (`done_ns`, just before publishing, so the estimate can carry the
    /// verdict): true on an overrun of the budget, which is counted.
    pub fn check_compute(&mut self, rx_ns: u64, done_ns: u64) -> bool {
        let over = done_ns.saturating_sub(rx_ns) > self.limits.compute_budget_ns;
        if over {
            self.overruns += 1;
            self.consecutive_overruns += 1;
        } else {
            self.consecutive_overruns = 0;
        }
        over
    }

    /// Records one cycle's times: IMU stamp, receive time and publish time, ns.
    pub fn cycle(&mut self, imu_stamp_ns: u64, rx_ns: u64, publish_ns: u64) {
        let e2e = publish_ns.saturating_sub(imu_stamp_ns).max(1);
        let compute = publish_ns.saturating_sub(rx_ns).max(1);
        self.e2e.saturating_record(e2e);
        self.e2e_window.saturating_record(e2e);
        self.compute.saturating_record(compute);
        self.compute_window.saturating_record(compute);
    }

    /// Percentiles of the report window, then clears it.
    pub fn take_window(&mut self) -> (Percentiles, Percentiles) {
        let r = (
            Percentiles::of(&self.e2e_window),
            Percentiles::of(&self.compute_window),
        );
        self.e2e_window.reset();
        self.compute_window.reset();
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn monitor() -> DeadlineMonitor {
        DeadlineMonitor::new(DeadlineLimits {
            imu_deadline_ns: 1_500_000,
            compute_budget_ns: 200_000,
        })
    }

    #[test]
    fn a_silent_imu_counts_one_miss_per_elapsed_deadline() {
        let mut m = monitor();
        m.imu_received(0);
        assert!(!m.check_imu_deadline(1_400_000));
        assert!(m.check_imu_deadline(1_600_000));
        assert!(!m.check_imu_deadline(2_000_000));
        assert!(m.check_imu_deadline(3_200_000));
        assert_eq!(m.deadline_misses, 2);
        assert_eq!(m.consecutive_misses, 2);
        m.imu_received(3_300_000);
        assert_eq!(m.consecutive_misses, 0);
        assert_eq!(m.deadline_misses, 2);
    }

    #[test]
    fn overruns_are_counted_in_total_and_in_a_row_and_a_cycle_in_budget_ends_the_row() {
        let mut m = monitor();
        assert!(m.check_compute(0, 200_001));
        assert!(m.check_compute(1_000_000, 1_300_000));
        assert_eq!((m.overruns, m.consecutive_overruns), (2, 2));
        assert!(
            !m.check_compute(2_000_000, 2_200_000),
            "at the budget is within it"
        );
        assert_eq!((m.overruns, m.consecutive_overruns), (2, 0));
    }

    #[test]
    fn both_times_of_a_cycle_are_recorded_in_the_run_and_in_the_window() {
        let mut m = monitor();
        m.cycle(1_000, 2_000, 10_000);
        m.cycle(1_000, 2_000, 300_000);
        assert_eq!(m.e2e.len(), 2);
        let (e2e, compute) = m.take_window();
        assert_eq!(e2e.count, 2);
        assert!(compute.max >= 297_000);
        assert_eq!(m.e2e_window.len(), 0);
        assert_eq!(m.e2e.len(), 2);
    }
}
