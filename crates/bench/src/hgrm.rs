//! HdrHistogram's percentile-distribution text (`.hgrm`), the format HdrHistogram's plotter
//! and `hdr-plot` read: value (µs here), percentile, total count, 1/(1 − percentile), then
//! the mean / max / count footer.

use core::fmt::Write;

use hdrhistogram::Histogram;

/// Quantile steps per halving of the remaining distance to 100 %.
const TICKS_PER_HALF_DISTANCE: u32 = 5;

/// The `.hgrm` text of `h` (values in ns), with values written in µs.
pub fn percentile_distribution(h: &Histogram<u64>) -> String {
    let scale = 1000.0;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    if h.is_empty() {
        let _ = writeln!(
            out,
            "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]",
            0.0, 0.0
        );
        let _ = writeln!(
            out,
            "#[Max     = {:>12.3}, Total count    = {:>12}]",
            0.0, 0
        );
        return out;
    }
    let mut cumulative = 0u64;
    for v in h.iter_quantiles(TICKS_PER_HALF_DISTANCE) {
        cumulative += v.count_since_last_iteration();
        let q = v.quantile_iterated_to();
        let value = v.value_iterated_to() as f64 / scale;
        if q < 1.0 {
            let _ = writeln!(
                out,
                "{value:>12.3} {q:>2.12} {cumulative:>10} {:>14.2}",
                1.0 / (1.0 - q)
            );
        } else {
            let _ = writeln!(out, "{value:>12.3} {q:>2.12} {cumulative:>10}");
        }
    }
    let _ = writeln!(
        out,
        "#[Mean    = {:>12.3}, StdDeviation   = {:>12.3}]",
        h.mean() / scale,
        h.stdev() / scale
    );
    let _ = writeln!(
        out,
        "#[Max     = {:>12.3}, Total count    = {:>12}]",
        h.max() as f64 / scale,
        h.len()
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_distribution_ends_at_the_maximum_with_the_total_count() {
        let mut h = quadstate_rt::monitor::new_histogram();
        for v in 1..=1000u64 {
            h.record(v * 1000).unwrap();
        }
        let text = percentile_distribution(&h);
        let rows: Vec<&str> = text
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with('#') && !l.contains("Value"))
            .collect();
        let last: Vec<&str> = rows.last().unwrap().split_whitespace().collect();
        assert!(
            (last[0].parse::<f64>().unwrap() - 1000.0).abs() < 1.0,
            "{text}"
        );
        assert_eq!(last[1].parse::<f64>().unwrap(), 1.0);
        assert_eq!(last[2], "1000");
        let first: Vec<&str> = rows[0].split_whitespace().collect();
        assert!((first[0].parse::<f64>().unwrap() - 1.0).abs() < 0.01);
        assert!(text.contains("Total count    =         1000"));
        // Percentiles never decrease.
        let qs: Vec<f64> = rows
            .iter()
            .map(|r| r.split_whitespace().nth(1).unwrap().parse().unwrap())
            .collect();
        assert!(qs.windows(2).all(|w| w[0] <= w[1]));
    }
}
