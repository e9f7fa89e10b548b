//! The Rauch–Tung–Striebel smoother over a scenario log (offline): the honest form of the
//! thesis's "ten-pass averaging".
//!
//! Contract: [`rts`] runs a forward pass of the same error-state filter (`quadstate-ekf`,
//! the same prediction and updates as the estimator, started from the estimator's own
//! alignment) over the log in time order — every motion-capture frame fused at the IMU step
//! of its capture stamp, the legs and gravity updates every step (not the estimator's
//! levelling of the motion-capture frame, `estimator.mocap_tilt_prior_sigma_rad`, nor its
//! zero-velocity update of a body still on no leg, `estimator.rest_*`: the two passes differ
//! where the frame is levelled or the robot lies fallen) — keeping each step's prior
//! and posterior; then the backward pass: with Φ the step's transition (I + F·dt, the F the
//! filter propagates with), C = P⁺ₖ Φᵀ (P⁻ₖ₊₁)⁻¹ and x̂ₖ = x⁺ₖ ⊞ C (x̂ₖ₊₁ ⊟ x⁻ₖ₊₁), attitude
//! errors in the body frame. It returns both passes on the IMU stamps. Memory: ≈4 KB per IMU
//! sample.

use nalgebra::{Matrix3, Vector3};
use quadstate_config::EstimatorSection;
use quadstate_ekf::smoothing::{backward_step, transition};
use quadstate_ekf::{Mat15, NominalState};
use quadstate_messages::{imu_flags, LegState, MocapSample};
use quadstate_proc_estimator::Estimator;
use quadstate_sim::rotation::from_wxyz;

use crate::log::Record;

#[derive(Debug, Clone, Default)]
pub struct SmoothRun {
    pub t_ns: Vec<u64>,
    pub forward: Vec<NominalState>,
    pub smoothed: Vec<NominalState>,
}

struct StepStore {
    t_ns: u64,
    /// Inputs of the prediction into this step (bias-corrected rate and specific force, the
    /// attitude they were applied at, dt).
    w: Vector3<f64>,
    a: Vector3<f64>,
    r: Matrix3<f64>,
    dt: f64,
    x_prior: NominalState,
    p_prior: Mat15,
    x_post: NominalState,
    p_post: Mat15,
}

/// Forward filter and RTS smoother over `records` (a scenario log, in its order).
pub fn rts(records: &[Record], cfg: &EstimatorSection) -> SmoothRun {
    // The estimator aligns; the smoother's forward pass starts from its filter.
    let mut aligner = Estimator::new(cfg.clone());
    let mut filter: Option<quadstate_proc_estimator::Filter> = None;
    let mut steps: Vec<StepStore> = Vec::new();
    // Offline every frame is known in advance: fuse each at the step of its capture stamp (the
    // log holds it where it was delivered, its latency later).
    let mut all: Vec<MocapSample> = records
        .iter()
        .filter_map(|r| match r {
            Record::Mocap(m) => Some(*m),
            _ => None,
        })
        .collect();
    all.sort_by_key(|m| m.header.stamp_ns);
    let mut mocap: std::collections::VecDeque<MocapSample> = all.into();
    let mut legs: Option<LegState> = None;
    let mut last_t: Option<u64> = None;
    let mut cycles = 0u64;
    for r in records {
        match r {
            Record::Mocap(m) => {
                if filter.is_none() {
                    aligner.offer_mocap(*m);
                }
            }
            Record::Legs(l) => {
                if filter.is_none() {
                    aligner.offer_legs(*l);
                }
                legs = Some(*l);
            }
            Record::Truth(_) => {}
            Record::Imu(s) => {
                let Some(f) = filter.as_mut() else {
                    let _ = aligner.step(s);
                    filter = aligner.filter().cloned();
                    last_t = Some(s.header.stamp_ns);
                    // Frames up to here are in the aligner's filter already.
                    while mocap
                        .front()
                        .is_some_and(|m| m.header.stamp_ns <= s.header.stamp_ns)
                    {
                        mocap.pop_front();
                    }
                    if let Some(f) = &filter {
                        steps.push(StepStore {
                            t_ns: s.header.stamp_ns,
                            w: Vector3::zeros(),
                            a: Vector3::zeros(),
                            r: Matrix3::identity(),
                            dt: 0.0,
                            x_prior: f.x,
                            p_prior: f.base_cov(),
                            x_post: f.x,
                            p_post: f.base_cov(),
                        });
                    }
                    continue;
                };
                let t = s.header.stamp_ns;
                let dt = last_t.map_or(0.001, |l| (t.saturating_sub(l)) as f64 * 1e-9);
                last_t = Some(t);
                let gyro = Vector3::from(s.gyro_radps);
                let accel = Vector3::from(s.accel_mps2);
                let saturated = s.flags & imu_flags::SATURATED != 0;
                // Φ's rate and force as the prediction takes them (the interval's, the rate
                // corrected by the scale stage).
                let (w, a) = f.interval_inputs(&gyro, &accel);
                let rmat = f.x.world_from_body.to_rotation_matrix().into_inner();
                f.predict_with(&gyro, &accel, dt, saturated);
                let (x_prior, p_prior) = (f.x, f.base_cov());
                // As the estimator: the gravity and leg updates on one cycle in
                // `updates_every_cycles`.
                cycles += 1;
                if cycles % u64::from(cfg.updates_every_cycles.max(1)) == 0 {
                    if !saturated {
                        let _ = f.update_gravity(&accel);
                    }
                    if let Some(l) =
                        legs.filter(|l| t.saturating_sub(l.header.stamp_ns) < 20_000_000)
                    {
                        quadstate_proc_estimator::update_legs(f, cfg, &l);
                    }
                }
                while mocap.front().is_some_and(|m| m.header.stamp_ns <= t) {
                    if let Some(m) = mocap.pop_front() {
                        // Taken at or before this step: moved forward to its time.
                        let dt_s = -(t.saturating_sub(m.header.stamp_ns) as f64 * 1e-9);
                        let (p_t, q_t) = f.pose_at_state_time(
                            &Vector3::from(m.pos_world_m),
                            &from_wxyz(m.world_from_body),
                            dt_s,
                        );
                        let _ = f.update_mocap_pose(
                            &p_t,
                            &q_t,
                            &quadstate_proc_estimator::mocap_covariance(&m),
                        );
                    }
                }
                steps.push(StepStore {
                    t_ns: t,
                    w,
                    a,
                    r: rmat,
                    dt,
                    x_prior,
                    p_prior,
                    x_post: f.x,
                    p_post: f.base_cov(),
                });
            }
        }
    }
    let n = steps.len();
    let mut run = SmoothRun {
        t_ns: steps.iter().map(|s| s.t_ns).collect(),
        forward: steps.iter().map(|s| s.x_post).collect(),
        smoothed: steps.iter().map(|s| s.x_post).collect(),
    };
    if n == 0 {
        return run;
    }
    for k in (0..n - 1).rev() {
        let next = &steps[k + 1];
        let phi = transition(&next.w, &next.a, &next.r, next.dt);
        if let Some(x) = backward_step(
            &steps[k].x_post,
            &steps[k].p_post,
            &phi,
            &next.x_prior,
            &next.p_prior,
            &run.smoothed[k + 1],
        ) {
            run.smoothed[k] = x;
        }
    }
    run
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_config::Config;

    #[test]
    fn the_smoother_beats_its_forward_pass_on_a_bounding_run() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
        let base = Config::load(&path).unwrap();
        let scenario = crate::Scenario::Bound60s;
        let c = scenario.configure(&base);
        let mut records = Vec::new();
        let mut truths = std::collections::HashMap::new();
        crate::run(scenario, &c, 8.0, |s| {
            if let Some(m) = s.mocap {
                records.push(Record::Mocap(m));
            }
            records.push(Record::Legs(s.legs));
            records.push(Record::Imu(s.imu));
            truths.insert(s.imu.header.stamp_ns, s.truth);
        });
        let run = rts(&records, &c.estimator);
        assert!(run.t_ns.len() > 6000);
        let (mut fwd, mut smo, mut n) = (0.0, 0.0, 0.0);
        for k in 1000..run.t_ns.len() - 100 {
            let Some(t) = truths.get(&run.t_ns[k]) else {
                continue;
            };
            let q = from_wxyz(t.world_from_body);
            let e = |x: &NominalState| (q.inverse() * x.world_from_body).scaled_axis().y;
            fwd += e(&run.forward[k]).powi(2);
            smo += e(&run.smoothed[k]).powi(2);
            n += 1.0;
        }
        let (fwd, smo) = ((fwd / n).sqrt().to_degrees(), (smo / n).sqrt().to_degrees());
        assert!(smo < fwd, "smoothed pitch RMSE {smo}° vs forward {fwd}°");
    }
}
