//! `quadstate bench`: what the zero-copy design buys, measured side by side in one run.
//!
//! Contract:
//! - [`hop`]: one hop of our fixed-layout samples through our bus against the raw iceoryx2
//!   floor, UDP on loopback and a Unix-domain socket; busy-poll and event wake-up; same core
//!   and across cores. Ping-pong ÷ 2 and one-way from the header stamps.
//! - [`e2e`]: the real process set (`quadstate up`) with a probe: IMU stamp → estimate
//!   received, IMU reader send → estimate received, and the estimate's age when the gait
//!   controller uses it; spin and event modes, idle and with a CPU hog.
//! - [`cycle`]: the estimator's cycle by part.
//! - Every figure is an HdrHistogram (ns) reported as p50 / p90 / p99 / p99.9 / max / count
//!   ([`Figure`]), saved as a `.hgrm` file ([`hgrm`]) and plotted as a percentile
//!   distribution (PNG).
//! Nothing here asserts on time: these are measurements, reported, not tests.
//!
//! # Example
//!
//! A figure is a histogram of nanoseconds, reported in microseconds:
//!
//! ```
//! use hdrhistogram::Histogram;
//! use quadstate_bench::{table_row, Figure};
//!
//! let mut ns = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).unwrap();
//! for v in [1_000, 2_000, 3_000, 40_000] {
//!     ns.record(v).unwrap();
//! }
//! let f = Figure::new("hop_example", "one hop, for the example", ns);
//! // name, p50 p90 p99 p99.9 max (µs, to the histogram's 3 significant digits), count
//! let row = table_row(&f);
//! let cells: Vec<&str> = row.split_whitespace().collect();
//! assert_eq!((cells[0], cells[1], cells[6]), ("hop_example", "2.00", "4"), "{row}");
//! let max_us: f64 = cells[5].parse().unwrap();
//! assert!((max_us - 40.0).abs() < 0.05, "{row}");
//! ```

pub mod cycle;
pub mod e2e;
pub mod floor;
pub mod hgrm;
pub mod hop;

use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use quadstate_report::{line_plot, Plot, PlotError, Series};

/// One measured distribution.
#[derive(Debug, Clone)]
pub struct Figure {
    /// File-name-safe name, unique in a run.
    pub name: String,
    /// What was measured, in words (placement, wake-up, definition).
    pub what: String,
    pub ns: Histogram<u64>,
}

impl Figure {
    pub fn new(name: impl Into<String>, what: impl Into<String>, ns: Histogram<u64>) -> Self {
        Self {
            name: name.into(),
            what: what.into(),
            ns,
        }
    }

    pub fn quantile(&self, q: f64) -> u64 {
        if self.ns.is_empty() {
            0
        } else {
            self.ns.value_at_quantile(q)
        }
    }

    /// `{p50, p90, p99, p999, max, count, mean}` in ns.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "p50": self.quantile(0.5),
            "p90": self.quantile(0.9),
            "p99": self.quantile(0.99),
            "p999": self.quantile(0.999),
            "max": self.ns.max(),
            "count": self.ns.len(),
            "mean": if self.ns.is_empty() { 0.0 } else { self.ns.mean() },
            "what": self.what,
        })
    }

    /// The percentile curve for a plot: x = 1/(1 − q), y = µs.
    pub fn curve(&self) -> Series {
        let mut pts = Vec::new();
        if !self.ns.is_empty() {
            for v in self.ns.iter_quantiles(5) {
                let q = v.quantile_iterated_to();
                if q < 1.0 {
                    pts.push((1.0 / (1.0 - q), v.value_iterated_to() as f64 / 1000.0));
                }
            }
        }
        Series::new(self.name.clone(), pts)
    }
}

/// Writes `<dir>/<name>.hgrm` for every figure; returns the paths.
pub fn write_hgrm_files(dir: &Path, figures: &[Figure]) -> std::io::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    figures
        .iter()
        .map(|f| {
            let path = dir.join(format!("{}.hgrm", f.name));
            std::fs::write(&path, hgrm::percentile_distribution(&f.ns))?;
            Ok(path)
        })
        .collect()
}

/// One PNG of the figures' percentile distributions (log-log).
pub fn plot_distributions(path: &Path, title: &str, figures: &[&Figure]) -> Result<(), PlotError> {
    let mut plot = Plot::new(
        title,
        "1/(1 - percentile)   (10 = p90, 100 = p99, 1000 = p99.9)",
        "latency (µs)",
    );
    plot.log_x = true;
    plot.log_y = true;
    let series: Vec<Series> = figures.iter().map(|f| f.curve()).collect();
    line_plot(path, &plot, &series)
}

/// A fixed-width table row: name, p50 … max in µs, count.
pub fn table_row(f: &Figure) -> String {
    let us = |q: f64| f.quantile(q) as f64 / 1000.0;
    format!(
        "{:<44} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>10.2} {:>9}",
        f.name,
        us(0.5),
        us(0.9),
        us(0.99),
        us(0.999),
        f.ns.max() as f64 / 1000.0,
        f.ns.len()
    )
}

pub fn table_header() -> String {
    format!(
        "{:<44} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9}",
        "figure (µs)", "p50", "p90", "p99", "p99.9", "max", "count"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_reports_its_percentiles_and_count_in_nanoseconds() {
        let mut h = quadstate_rt::monitor::new_histogram();
        for v in 1..=100u64 {
            h.record(v * 100).unwrap();
        }
        let f = Figure::new("x", "test", h);
        let j = f.json();
        assert_eq!(j["count"], 100);
        // Within the histogram's 3 significant digits.
        let near = |v: &serde_json::Value, x: f64| (v.as_f64().unwrap() - x).abs() <= x * 1e-3;
        assert!(near(&j["p50"], 5000.0), "{j}");
        assert!(near(&j["p99"], 9900.0), "{j}");
        assert!(near(&j["max"], 10000.0), "{j}");
        let c = f.curve();
        assert!(c.points.len() > 10);
        assert!(c
            .points
            .windows(2)
            .all(|w| w[0].0 < w[1].0 && w[0].1 <= w[1].1));
    }
}
