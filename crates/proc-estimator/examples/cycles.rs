//! A fixed amount of the estimator's work, for counting it with `perf stat` (cycles and
//! instructions vary less between runs on a shared machine than wall time does):
//! `perf stat -e cycles:u,instructions:u target/release/examples/cycles [CYCLES [EVERY]]`.
//! The same cycle as `cargo bench --bench estimator_cost -- whole_cycle`: legs every cycle,
//! motion capture every other cycle with 4 ms latency; EVERY is
//! `estimator.updates_every_cycles` (default 1).

use quadstate_messages::{Header, ImuSample, LegState, MocapSample, GRAVITY_MPS2};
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
        let t = 1_000_000_000 + k * 1_000_000;
        let h = |seq| Header {
            seq,
            stamp_ns: t,
            sent_ns: t,
        };
        if k % 2 == 0 {
            let mut m = MocapSample {
                header: h(k / 2 + 1),
                pos_world_m: [0.0, 0.0, 0.32],
                world_from_body: [1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            };
            m.header.stamp_ns = t - 4_000_000;
            e.offer_mocap(m);
        }
        e.offer_legs(LegState {
            header: h(k + 1),
            length_m: [0.322; 2],
            contact: [1, 0],
            ..Default::default()
        });
        let imu = ImuSample {
            header: h(k + 1),
            accel_mps2: [0.0, 0.0, GRAVITY_MPS2],
            ..Default::default()
        };
        if e.step(&imu).is_some() {
            valid += 1;
        }
    }
    let s = started.elapsed().as_secs_f64();
    println!(
        "{cycles} cycles, {valid} estimates, {:.3} µs per cycle",
        s * 1e6 / cycles as f64
    );
}
