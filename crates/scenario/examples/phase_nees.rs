//! Where in the gait the estimator is consistent (`cargo run --release -p quadstate-scenario
//! --example phase_nees [SEEDS [SECONDS [SCENARIO [CONFIG]]]]`, default 16 × 15 s of
//! `bound-60s`, the first 2 s not judged): per contact phase of the plant (neither pair,
//! one, the other, both on the ground) and per axis, the mean of eᵢ² / Pᵢᵢ (1 if consistent)
//! for attitude, position and velocity; then the velocity's per axis against the time since
//! the last touchdown of either pair, in 20 ms bins. The `nees` example gives the totals;
//! this says which phase makes them.

mod common;

use quadstate_scenario::consistency::step_nees;
use quadstate_scenario::run;

const BIN_MS: usize = 20;
const BINS: usize = 20;

fn main() {
    let a = common::args();
    // Per phase (contact bits of the back and front pair): per block and axis the sum of
    // eᵢ² / Pᵢᵢ, and the steps.
    let mut by_phase = [[[0.0f64; 3]; 3]; 4];
    let mut steps = [0u64; 4];
    // Per bin of time since the last touchdown: the velocity's per-axis sums, and the steps.
    let mut by_bin = [([0.0f64; 3], 0u64); BINS];
    // The scenarios step at 1 kHz: the first 2 s are the standing start and the filter's
    // settling, not judged (as in `nees`).
    let skip = 2000u64;
    for seed in 1..=a.seeds {
        let mut c = a.scenario.configure(&a.base);
        c.scenario.seed = seed;
        let mut k = 0u64;
        let mut last_contact = [0u8; 2];
        let mut since_touchdown_ms = usize::MAX;
        run(a.scenario, &c, a.seconds, |s| {
            k += 1;
            for (last, now) in last_contact.iter_mut().zip(s.truth.contact) {
                if now == 1 && *last == 0 {
                    since_touchdown_ms = 0;
                }
                *last = now;
            }
            since_touchdown_ms = since_touchdown_ms.saturating_add(1);
            let Some(n) = s.filter.and_then(|f| step_nees(f, &s.truth)) else {
                return;
            };
            if k <= skip {
                return;
            }
            let phase =
                usize::from(s.truth.contact[0] == 1) + 2 * usize::from(s.truth.contact[1] == 1);
            steps[phase] += 1;
            for (sums, axes) in by_phase[phase].iter_mut().zip(n.per_axis) {
                for (sum, v) in sums.iter_mut().zip(axes) {
                    *sum += v;
                }
            }
            if let Some((sums, count)) = by_bin.get_mut(since_touchdown_ms / BIN_MS) {
                for (sum, v) in sums.iter_mut().zip(n.per_axis[2]) {
                    *sum += v;
                }
                *count += 1;
            }
        });
    }
    println!(
        "{}: {} runs × {} s; eᵢ² / Pᵢᵢ per axis x, y, z (1 if consistent)",
        a.name, a.seeds, a.seconds
    );
    for (phase, label) in ["no pair", "back pair", "front pair", "both pairs"]
        .iter()
        .enumerate()
    {
        let n = steps[phase].max(1) as f64;
        let [a, p, v] = by_phase[phase].map(|axes| axes.map(|s| s / n));
        println!(
            "{label:>10} on the ground ({:>6} steps): attitude {:.2} {:.2} {:.2} | position {:.2} {:.2} {:.2} | velocity {:.2} {:.2} {:.2}",
            steps[phase], a[0], a[1], a[2], p[0], p[1], p[2], v[0], v[1], v[2]
        );
    }
    for (bin, (sums, count)) in by_bin.iter().enumerate() {
        if *count > 0 {
            let n = *count as f64;
            println!(
                "{:>3}–{:>3} ms after a touchdown ({count:>6} steps): velocity {:.2} {:.2} {:.2}",
                bin * BIN_MS,
                (bin + 1) * BIN_MS,
                sums[0] / n,
                sums[1] / n,
                sums[2] / n
            );
        }
    }
}
