//! The thesis's planar model (`quadstate_ekf::planar`) over a scenario log, scored against
//! the log's truth beside the 3D filter.
//!
//! Contract: [`run`] replays the log through the estimator with `estimator.model =
//! "planar"`, the same code as the live process: the planar EKF starts from the 3D
//! filter's first valid estimate, predicts with each IMU sample and the fresh `legs` (leg
//! lengths, angles and the applied hip torques), fuses the gyro's pitch rate and each
//! motion-capture frame on arrival with its age and its own covariance
//! (`quadstate_ekf::planar`). Scores each valid estimate against the truth of the
//! same instant with the 3D filter's metrics: pitch (the attitude error about body y), CoM
//! height and forward position.

use quadstate_config::EstimatorSection;
use quadstate_messages::estimate_flags;
use quadstate_proc_estimator::Estimator;
use quadstate_sim::rotation::from_wxyz;

use crate::log::Record;
use crate::stats::ErrorStats;

/// The planar run's scores.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanarScores {
    pub pitch_rmse_deg: f64,
    pub height_rmse_mm: f64,
    pub x_rmse_mm: f64,
    pub scored_samples: u64,
    /// Pose resets after motion capture was gated too long in a row.
    pub resets: u32,
}

/// The planar model fed one record at a time, in a scenario's own order (each step's motion
/// capture, legs, IMU, then its truth): scored like [`run`] without keeping the run.
pub struct PlanarStream {
    estimator: Estimator,
    pending: Option<quadstate_messages::StateEstimate>,
    pitch: ErrorStats,
    height: ErrorStats,
    x: ErrorStats,
}

impl PlanarStream {
    pub fn new(es: &EstimatorSection) -> Self {
        Self {
            estimator: Estimator::new(EstimatorSection {
                model: quadstate_config::ProcessModel::Planar,
                ..es.clone()
            }),
            pending: None,
            pitch: ErrorStats::default(),
            height: ErrorStats::default(),
            x: ErrorStats::default(),
        }
    }

    pub fn offer(&mut self, r: &Record) {
        match r {
            Record::Legs(l) => self.estimator.offer_legs(*l),
            Record::Mocap(m) => self.estimator.offer_mocap(*m),
            Record::Imu(s) => {
                self.pending = self.estimator.step(s).filter(|e| {
                    e.flags & estimate_flags::VALID != 0 && self.estimator.planar().is_some()
                });
            }
            Record::Truth(t) => {
                let ms = |ns: u64| (ns + 500_000) / 1_000_000;
                if let Some(e) = self.pending.take() {
                    if ms(e.header.stamp_ns) == ms(t.header.stamp_ns) {
                        score(&e, t, &mut self.pitch, &mut self.height, &mut self.x);
                    }
                }
            }
        }
    }

    /// The scores; `None` when the 3D estimator never became valid.
    pub fn finish(&self) -> Option<PlanarScores> {
        Some(PlanarScores {
            pitch_rmse_deg: self.pitch.rms(),
            height_rmse_mm: self.height.rms(),
            x_rmse_mm: self.x.rms(),
            scored_samples: self.pitch.count(),
            resets: self.estimator.planar()?.resets,
        })
    }
}

/// The 3D filter's metrics of one planar estimate against the truth of its instant: pitch
/// (the error's component about body y), CoM height and forward position.
fn score(
    e: &quadstate_messages::StateEstimate,
    t: &quadstate_messages::SimTruth,
    pitch: &mut ErrorStats,
    height: &mut ErrorStats,
    x: &mut ErrorStats,
) {
    let q_t = from_wxyz(t.world_from_body);
    let q_e = from_wxyz(e.world_from_body);
    pitch.add((q_t.inverse() * q_e).scaled_axis().y.to_degrees());
    height.add((e.pos_world_m[2] - t.pos_world_m[2]) * 1e3);
    x.add((e.pos_world_m[0] - t.pos_world_m[0]) * 1e3);
}

/// Runs the planar model over `records`; `None` when the 3D estimator never became valid
/// (nothing to start from).
pub fn run(records: &[Record], es: &EstimatorSection) -> Option<PlanarScores> {
    let mut estimator = Estimator::new(EstimatorSection {
        model: quadstate_config::ProcessModel::Planar,
        ..es.clone()
    });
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
    for r in records {
        match r {
            Record::Legs(l) => estimator.offer_legs(*l),
            Record::Mocap(m) => estimator.offer_mocap(*m),
            Record::Imu(s) => {
                let Some(e) = estimator.step(s) else { continue };
                if e.flags & estimate_flags::VALID == 0 || estimator.planar().is_none() {
                    continue;
                }
                let ms = (e.header.stamp_ns + 500_000) / 1_000_000;
                if let Some(t) = truth_by_ms.get(&ms) {
                    score(&e, t, &mut pitch, &mut height, &mut x);
                }
            }
            Record::Truth(_) => {}
        }
    }
    Some(PlanarScores {
        pitch_rmse_deg: pitch.rms(),
        height_rmse_mm: height.rms(),
        x_rmse_mm: x.rms(),
        scored_samples: pitch.count(),
        resets: estimator.planar()?.resets,
    })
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
        // Fed one record at a time, the same scores.
        let mut stream = PlanarStream::new(&c.estimator);
        for r in &records {
            stream.offer(r);
        }
        assert_eq!(stream.finish(), Some(p));
        // The thesis's one pass on its experiments: 0.3° pitch, 6 mm CoM height.
        assert!(p.pitch_rmse_deg < 0.3, "{p:?}");
        assert!(p.height_rmse_mm < 6.0, "{p:?}");
    }
}
