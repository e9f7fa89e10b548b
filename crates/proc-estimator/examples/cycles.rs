//! A fixed amount of the estimator's work, for counting it with `perf stat` (cycles and
//! instructions vary less between runs on a shared machine than wall time does):
//! `perf stat -e cycles:u,instructions:u target/release/examples/cycles [CYCLES [EVERY]]`.
//! The same cycle as `cargo bench --bench estimator_cost -- whole_cycle`
//! (`quadstate_proc_estimator::workload`); EVERY is `estimator.updates_every_cycles`
//! (default 1).

use quadstate_proc_estimator::workload::run_cycle;
use quadstate_proc_estimator::Estimator;

fn main() {
    let mut args = std::env::args().skip(1);
    let cycles: u64 = args
        .next()
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    let every: u32 = args.next().and_then(|a| a.parse().ok()).unwrap_or(1);
    let mut e = Estimator::new(quadstate_config::EstimatorSection {
        updates_every_cycles: every,
        ..Default::default()
    });
    let mut valid = 0u64;
    let started = std::time::Instant::now();
    for k in 0..cycles {
        if run_cycle(&mut e, k, [1, 0]).is_some() {
            valid += 1;
        }
    }
    let s = started.elapsed().as_secs_f64();
    println!(
        "{cycles} cycles, {valid} estimates, {:.3} µs per cycle",
        s * 1e6 / cycles as f64
    );
}
