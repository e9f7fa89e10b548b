//! The estimator's cycle by part, timed one call at a time with the monotonic clock (so each
//! figure includes one clock read, ≈20–30 ns here): prediction, each update, and the process's
//! cycle as it runs it: `estimate_path` (checks, prediction, the estimate: what lies between
//! the IMU sample and the publish), `publish` (through our bus, to one subscriber), then,
//! off the latency path, `correct` (gravity and stance-leg updates, history) and
//! `mocap_fusion_in_past` (update at the frame's stamp, 4 ms ago, and re-propagation).

use hdrhistogram::Histogram;
use nalgebra::{UnitQuaternion, Vector3};
use quadstate_bus::{topics, Bus, Namespace};
use quadstate_ekf::{Eskf, FilterParams, NominalState, StanceLeg, Vec15};
use quadstate_messages::StateEstimate;
use quadstate_proc_estimator::workload::cycle_inputs;
use quadstate_proc_estimator::Estimator;
use quadstate_rt::monitor::new_histogram;
use quadstate_rt::monotonic_now_ns;

#[derive(Debug)]
pub struct Part {
    pub name: &'static str,
    pub ns: Histogram<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum CycleBenchError {
    #[error("estimator cycle bench bus: {0}")]
    Bus(String),
}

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

fn time<T>(h: &mut Histogram<u64>, f: impl FnOnce() -> T) -> T {
    let t0 = monotonic_now_ns();
    let out = core::hint::black_box(f());
    let _ = h.record((monotonic_now_ns() - t0).max(1));
    out
}

/// Times every part `n` times.
pub fn run(n: u64, ns: &Namespace) -> Result<Vec<Part>, CycleBenchError> {
    let gyro = Vector3::new(0.01, 0.8, -0.02);
    let accel = Vector3::new(0.3, 0.1, 9.9);
    let leg = StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.1,
        angle_rate_body_radps: -0.5,
        length_m: 0.31,
        length_rate_mps: 0.1,
    };
    let mut parts: Vec<Part> = [
        "predict",
        "update_gravity",
        "update_stance_leg",
        "update_mocap_pose",
        "estimate_path",
        "correct",
        "mocap_fusion_in_past",
        "publish",
    ]
    .into_iter()
    .map(|name| Part {
        name,
        ns: new_histogram(),
    })
    .collect();
    let base = filter();
    let q = base.x.world_from_body;
    let p = base.x.pos_world_m;
    let mut f = base.clone();
    for _ in 0..n {
        time(&mut parts[0].ns, || f.predict(&gyro, &accel, 0.001));
        let mut g = base.clone();
        let _ = time(&mut parts[1].ns, || g.update_gravity(&accel));
        let mut g = base.clone();
        let _ = time(&mut parts[2].ns, || g.update_stance_leg(&leg));
        let mut g = base.clone();
        let _ = time(&mut parts[3].ns, || g.update_mocap(&p, &q));
        if f.p.diagonal().iter().any(|v| !v.is_finite() || *v > 1e3) {
            f = base.clone();
        }
    }

    // The process's logic at 1 kHz: legs every cycle, motion capture at 500 Hz, 4 ms late.
    let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
    let bus = Bus::open(ns, "bench-cycle").map_err(|e| CycleBenchError::Bus(e.to_string()))?;
    let mut est_pub = bus
        .publisher(topics::ESTIMATE)
        .map_err(|e| CycleBenchError::Bus(e.to_string()))?;
    let est_sub = bus
        .subscriber(topics::ESTIMATE)
        .map_err(|e| CycleBenchError::Bus(e.to_string()))?;
    let warmup = 1000;
    for k in 0..(warmup + n) {
        let inputs = cycle_inputs(k, [1, 0]);
        e.offer_legs(inputs.legs);
        let imu = inputs.imu;
        let record = k >= warmup;
        let t0 = monotonic_now_ns();
        let est: Option<StateEstimate> = e.predict_estimate(&imu);
        let t1 = monotonic_now_ns();
        if let Some(est) = est {
            let _ = est_pub.publish_now(est, monotonic_now_ns);
        }
        let t2 = monotonic_now_ns();
        e.correct();
        let t3 = monotonic_now_ns();
        if record {
            let _ = parts[4].ns.record((t1 - t0).max(1));
            let _ = parts[7].ns.record((t2 - t1).max(1));
            let _ = parts[5].ns.record((t3 - t2).max(1));
        }
        let _ = est_sub.latest();
        if let Some(m) = inputs.mocap {
            let t4 = monotonic_now_ns();
            e.offer_mocap(m);
            if record {
                let _ = parts[6].ns.record((monotonic_now_ns() - t4).max(1));
            }
        }
    }
    Ok(parts)
}
