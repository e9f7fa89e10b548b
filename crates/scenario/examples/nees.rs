//! Monte-Carlo consistency of the estimator on the simulator (`cargo run --release -p
//! quadstate-scenario --example nees [SEEDS [SECONDS [SCENARIO [CONFIG]]]]`, default 16 × 15 s of
//! `bound-60s`,
//! the first 2 s not judged): the ANEES of attitude, position, both, and velocity, the χ²
//! 95 % band of the runs' mean, and the share of the steps inside it (see
//! `quadstate_scenario::consistency`).
//! The test `tests/consistency.rs` asserts the ANEES; this prints the figures.

mod common;

use quadstate_scenario::consistency::measure_on;

fn main() {
    let a = common::args();
    let c = measure_on(a.scenario, &a.base, a.seeds, a.seconds, 2.0);
    println!(
        "{}: {} runs × {} s, {} steps judged",
        a.name, c.runs, a.seconds, c.judged_steps
    );
    for (name, g) in [
        ("attitude", c.attitude),
        ("position", c.position),
        ("pose", c.pose),
        ("velocity", c.velocity),
    ] {
        println!(
            "{name:>8}: ANEES {:.2} ({} dof), band [{:.2}, {:.2}], {:.1} % of steps inside \
             ({:.1} % above, {:.1} % below)",
            g.anees,
            g.dof,
            g.band.0,
            g.band.1,
            g.share_inside * 100.0,
            g.share_above * 100.0,
            (1.0 - g.share_inside - g.share_above) * 100.0
        );
    }
    for (name, axes) in ["attitude", "position", "velocity"].iter().zip(c.per_axis) {
        println!(
            "{name:>8}: per axis (e² / σ², 1 if consistent) x {:.2}, y {:.2}, z {:.2}",
            axes[0], axes[1], axes[2]
        );
    }
}
