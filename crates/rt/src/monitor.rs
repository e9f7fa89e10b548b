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

/// A histogram for latencies of one loop: 1 ns to 1 s at 2 significant digits (1 %
/// resolution, ≈24 KB), saturating above; sized to what it records, not to a whole run's
/// worst case at 3 digits (≈220 KB).
pub fn new_latency_histogram() -> Histogram<u64> {
    match Histogram::new_with_bounds(1, 1_000_000_000, 2) {
        Ok(h) => h,
        Err(_) => Histogram::new(2).unwrap_or_else(|_| unreachable_histogram()),
    }
}

/// The e2e and compute-time histograms of a loop's report window and of its whole run;
/// kept off the real-time thread (the loop hands it its samples).
#[derive(Debug)]
pub struct LatencyWindows {
    pub e2e: Histogram<u64>,
    pub compute: Histogram<u64>,
    e2e_window: Histogram<u64>,
    compute_window: Histogram<u64>,
}

impl Default for LatencyWindows {
    fn default() -> Self {
        Self {
            e2e: new_latency_histogram(),
            compute: new_latency_histogram(),
            e2e_window: new_latency_histogram(),
            compute_window: new_latency_histogram(),
        }
    }
}

impl LatencyWindows {
    /// One cycle's end-to-end and compute times, ns.
    pub fn record(&mut self, e2e_ns: u64, compute_ns: u64) {
        let (e, c) = (e2e_ns.max(1), compute_ns.max(1));
        self.e2e.saturating_record(e);
        self.e2e_window.saturating_record(e);
        self.compute.saturating_record(c);
        self.compute_window.saturating_record(c);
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
                // Every deadline elapsed since, also those the loop did not see pass (it was
                // held off its core): a silence counts by its length, not by the polls.
                let d = self.limits.imu_deadline_ns.max(1);
                let elapsed = (now_ns - last) / d;
                self.deadline_misses += elapsed;
                self.consecutive_misses += elapsed;
                self.last_imu_rx_ns = Some(last + elapsed * d);
                true
            }
            _ => false,
        }
    }

    /// Whether a sample that waited `waited_ns` between its publisher's send and this
    /// receive is late (over the input deadline: the loop was held off its core). Counts
    /// nothing: misses are counted by [`DeadlineMonitor::check_imu_deadline`] alone.
    pub fn is_late(&self, waited_ns: u64) -> bool {
        waited_ns > self.limits.imu_deadline_ns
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

    /// One cycle's times from its IMU stamp, receive time and publish time, ns:
    /// (end to end = publish − stamp, compute = publish − receive), for [`LatencyWindows`].
    pub fn cycle(&self, imu_stamp_ns: u64, rx_ns: u64, publish_ns: u64) -> (u64, u64) {
        (
            publish_ns.saturating_sub(imu_stamp_ns).max(1),
            publish_ns.saturating_sub(rx_ns).max(1),
        )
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
        // 15 ms unseen (the loop held off its core): ten more deadlines.
        assert!(m.check_imu_deadline(18_100_000));
        assert_eq!(m.deadline_misses, 12);
        assert_eq!(m.consecutive_misses, 12);
        m.imu_received(18_200_000);
        assert_eq!(m.consecutive_misses, 0);
        assert_eq!(m.deadline_misses, 12);
    }

    #[test]
    fn a_sample_that_waited_past_the_deadline_is_late_and_its_gap_counted_once() {
        let mut m = monitor();
        m.imu_received(0);
        assert!(!m.is_late(1_500_000));
        assert!(m.is_late(1_500_001));
        // The loop held off 10 ms finds a queue of samples: the gap since the last one
        // counts its deadlines once, however many samples waited in it.
        assert!(m.check_imu_deadline(10_000_000));
        m.imu_received(10_000_000);
        assert!(!m.check_imu_deadline(10_000_100));
        m.imu_received(10_000_100);
        assert_eq!(m.deadline_misses, 6);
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
        let m = monitor();
        let mut w = LatencyWindows::default();
        let (e, c) = m.cycle(1_000, 2_000, 10_000);
        assert_eq!((e, c), (9_000, 8_000));
        w.record(e, c);
        let (e, c) = m.cycle(1_000, 2_000, 300_000);
        w.record(e, c);
        let mut m = w;
        assert_eq!(m.e2e.len(), 2);
        let (e2e, compute) = m.take_window();
        assert_eq!(e2e.count, 2);
        assert!(compute.max >= 297_000);
        assert_eq!(m.e2e_window.len(), 0);
        assert_eq!(m.e2e.len(), 2);
    }
}
