//! Cost of the estimator's parts (`cargo bench --bench estimator_cost`): one prediction, one
//! motion-capture update, one stance-leg update, one gravity update, and one whole 1 kHz cycle
//! of the estimator process's logic (legs every cycle, motion capture every other cycle with
//! 4 ms latency, so fused in the past and re-propagated), also with the gravity and leg
//! updates on every second cycle only (`estimator.updates_every_cycles = 2`); and the
//! orientation path recorded data runs (`quadstate estimate` on a BROAD trial: the filter's
//! pass over the repository's 60 s excerpt of trial 04, 6D and 9D, reported per sample as
//! criterion's elements/s).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::{UnitQuaternion, Vector3};
use quadstate_ekf::{Eskf, FilterParams, NominalState, StanceLeg, Vec15};
use quadstate_proc_estimator::workload::run_cycle;
use quadstate_proc_estimator::Estimator;

fn filter() -> Eskf {
    let x = NominalState {
        world_from_body: UnitQuaternion::from_euler_angles(0.01, 0.05, 0.2),
        pos_world_m: Vector3::new(0.3, 0.0, 0.32),
        vel_world_mps: Vector3::new(0.5, 0.0, 0.1),
        gyro_bias_radps: Vector3::zeros(),
        accel_bias_mps2: Vector3::zeros(),
    };
    Eskf::new(FilterParams::default(), x, &Vec15::repeat(0.01))
}

fn parts(c: &mut Criterion) {
    let gyro = Vector3::new(0.01, 0.8, -0.02);
    let accel = Vector3::new(0.3, 0.1, 9.9);
    c.bench_function("predict", |b| {
        let mut f = filter();
        b.iter(|| f.predict(black_box(&gyro), black_box(&accel), 0.001))
    });
    c.bench_function("mocap_update", |b| {
        let f0 = filter();
        let p = f0.x.pos_world_m;
        let q = f0.x.world_from_body;
        b.iter_batched_ref(
            || f0.clone(),
            |f| f.update_mocap(black_box(&p), black_box(&q)),
            criterion::BatchSize::SmallInput,
        )
    });
    let leg = StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.1,
        angle_rate_body_radps: -0.5,
        length_m: 0.31,
        length_rate_mps: 0.1,
    };
    c.bench_function("stance_leg_update", |b| {
        let f0 = filter();
        b.iter_batched_ref(
            || f0.clone(),
            |f| f.update_stance_leg(black_box(&leg)),
            criterion::BatchSize::SmallInput,
        )
    });
    c.bench_function("gravity_update", |b| {
        let f0 = filter();
        b.iter_batched_ref(
            || f0.clone(),
            |f| f.update_gravity(black_box(&accel)),
            criterion::BatchSize::SmallInput,
        )
    });
}

fn whole_cycle(c: &mut Criterion) {
    whole_cycle_with(c, "whole_cycle_1khz", 1);
    whole_cycle_with(c, "whole_cycle_1khz_updates_every_2", 2);
}

/// The whole cycle with the gravity and leg updates on one cycle in `updates_every_cycles`.
fn whole_cycle_with(c: &mut Criterion, name: &str, updates_every_cycles: u32) {
    let mut e = Estimator::new(quadstate_config::EstimatorSection {
        updates_every_cycles,
        ..Default::default()
    });
    let mut k = 0u64;
    let mut step = |e: &mut Estimator| {
        let est = run_cycle(e, k, [1, 0]);
        k += 1;
        black_box(est)
    };
    for _ in 0..1000 {
        step(&mut e);
    }
    c.bench_function(name, |b| b.iter(|| step(&mut e)));
}

fn orientation_path(c: &mut Criterion) {
    use quadstate_assess::broad;
    use quadstate_ekf::orientation::OrientationOptions;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/broad/04_undisturbed_slow_rotation_with_breaks_A_60s.csv.gz");
    let Ok(trial) = broad::read(&path) else {
        eprintln!(
            "{}: not readable, the orientation path is not measured",
            path.display()
        );
        return;
    };
    let mut g = c.benchmark_group("orientation_pass");
    g.throughput(criterion::Throughput::Elements(trial.len() as u64));
    for (name, o) in [
        ("6d", OrientationOptions::default()),
        ("9d", OrientationOptions::nine_d()),
    ] {
        g.bench_function(name, |b| b.iter(|| broad::estimate(black_box(&trial), &o)));
    }
    g.finish();
}

criterion_group!(benches, parts, whole_cycle, orientation_path);
criterion_main!(benches);
