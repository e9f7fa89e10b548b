//! The thesis's planar model (`quadstate_ekf::planar`) over a scenario log, scored against
//! the log's truth beside the 3D filter.
//!
//! Contract: [`run`] starts the planar EKF from the 3D estimator's first valid estimate (its
//! static alignment and motion-capture start: both models start from the same state), then
//! in log order predicts with each IMU sample's interval and the newest `legs` record,
//! fuses the gyro's pitch rate, and fuses each motion-capture frame when it arrives (the
//! thesis compensated no latency). Scores every IMU step against the truth of the same
//! instant: pitch (against the truth's planar pitch), CoM height and forward position.

use quadstate_config::EstimatorSection;
use quadstate_ekf::planar::{PlanarEkf, PlanarLeg, THETA, X, Z};
use quadstate_messages::estimate_flags;
use quadstate_proc_estimator::{planar_from_estimate, planar_legs, Estimator};
use quadstate_sim::rotation::{from_wxyz, pitch_of};

use crate::log::Record;
use crate::stats::ErrorStats;

/// The planar run's scores.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanarScores {
    pub pitch_rmse_deg: f64,
    pub height_rmse_mm: f64,
    pub x_rmse_mm: f64,
    pub scored_samples: u64,
    pub gated_pitch_rates: u64,
    pub gated_poses: u64,
    /// Pose resets after motion capture was gated too long in a row.
    pub resets: u32,
}

/// Runs the planar model over `records`; `None` when the 3D estimator never became valid
/// (nothing to start from).
pub fn run(records: &[Record], es: &EstimatorSection) -> Option<PlanarScores> {
    let mut estimator = Estimator::new(es.clone());
    let mut filter: Option<PlanarEkf> = None;
    let mut legs = [PlanarLeg::default(); 2];
    let mut last_imu_ns = 0u64;
    let mut truth_by_ms = std::collections::HashMap::new();
    for r in records {
        if let Record::Truth(t) = r {
            truth_by_ms.insert((t.header.stamp_ns + 500_000) / 1_000_000, *t);
        }
    }
    let (mut pitch, mut height, mut x) = (
        ErrorStats::default(),
        ErrorStats::default(),
        ErrorStats::default(),
    );
    let mut scores = PlanarScores::default();
    for r in records {
        match r {
            Record::Legs(l) => {
                legs = planar_legs(l);
                if filter.is_none() {
                    estimator.offer_legs(*l);
                }
            }
            Record::Mocap(m) => match filter.as_mut() {
                None => estimator.offer_mocap(*m),
                Some(f) => {
                    let q = from_wxyz(m.world_from_body);
                    if f.update_pose(m.pos_world_m[0], m.pos_world_m[2], pitch_of(&q))
                        .is_err()
                    {
                        scores.gated_poses += 1;
                    }
                }
            },
            Record::Imu(s) => {
                let t_ns = s.header.stamp_ns;
                match filter.as_mut() {
                    None => {
                        let Some(e) = estimator.step(s) else { continue };
                        if e.flags & estimate_flags::VALID == 0 {
                            continue;
                        }
                        filter = Some(planar_from_estimate(es.planar_params(), &e));
                    }
                    Some(f) => {
                        f.predict(&legs, t_ns.saturating_sub(last_imu_ns) as f64 * 1e-9);
                        if f.update_pitch_rate(s.gyro_radps[1]).is_err() {
                            scores.gated_pitch_rates += 1;
                        }
                        if let Some(t) = truth_by_ms.get(&((t_ns + 500_000) / 1_000_000)) {
                            // The truth's pitch from its attitude (a log keeps the
                            // attitude, not the plant's own pitch field).
                            let truth_pitch = pitch_of(&from_wxyz(t.world_from_body));
                            pitch.add((f.x[THETA] - truth_pitch).to_degrees());
                            height.add((f.x[Z] - t.pos_world_m[2]) * 1e3);
                            x.add((f.x[X] - t.pos_world_m[0]) * 1e3);
                        }
                    }
                }
                last_imu_ns = t_ns;
            }
            Record::Truth(_) => {}
        }
    }
    scores.resets = filter.as_ref()?.resets;
    scores.pitch_rmse_deg = pitch.rms();
    scores.height_rmse_mm = height.rms();
    scores.x_rmse_mm = x.rms();
    scores.scored_samples = pitch.count();
    Some(scores)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_config::Config;

    #[test]
    fn the_planar_model_tracks_a_bounding_run_better_than_the_thesis_one_pass() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
        let base = Config::load(&path).unwrap();
        let scenario = crate::Scenario::Bound60s;
        let c = scenario.configure(&base);
        let mut records = Vec::new();
        crate::run(scenario, &c, 8.0, |s| {
            if let Some(m) = s.mocap {
                records.push(Record::Mocap(m));
            }
            records.push(Record::Legs(s.legs));
            records.push(Record::Imu(s.imu));
            records.push(Record::Truth(s.truth));
        });
        let p = run(&records, &c.estimator).unwrap();
        assert!(p.scored_samples > 6000, "{p:?}");
        // The thesis's one pass on its experiments: 0.3° pitch, 6 mm CoM height.
        assert!(p.pitch_rmse_deg < 0.3, "{p:?}");
        assert!(p.height_rmse_mm < 6.0, "{p:?}");
    }
}
