//! Monte-Carlo consistency of the estimator on the simulator.
//!
//! Contract: [`measure`] runs `seeds` runs of `bound-60s` (motion capture on), each
//! `seconds` long, and after the first `skip_s` compares the filter's error against the truth
//! with its own covariance: the NEES (normalised estimation error squared) of the attitude
//! (3 dof, the error in the body frame as the filter defines it), the position (3), both
//! together (6, with their cross-covariance) and the velocity (3). Per time step the NEES
//! is averaged over the runs; for a consistent filter that average of M runs is χ²(n·M)/M-distributed, so it lies
//! inside that distribution's two-sided 95 % band on ≈95 % of the steps, and its mean over
//! the steps (the ANEES) lies well inside the band.

use nalgebra::{Matrix6, Vector3, Vector6};
use quadstate_config::Config;
use quadstate_ekf::{idx, Block};
use quadstate_messages::SimTruth;
use quadstate_sim::rotation::from_wxyz;

use crate::{run, Scenario};

/// One group of error states (attitude, position, or both).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Group {
    /// Degrees of freedom.
    pub dof: usize,
    /// Mean over the judged steps of the runs' mean NEES.
    pub anees: f64,
    /// The two-sided 95 % band of χ²(dof·M)/M.
    pub band: (f64, f64),
    /// Share of the judged steps whose runs' mean NEES is inside the band, and above it
    /// (overconfident; the rest is below it, conservative).
    pub share_inside: f64,
    pub share_above: f64,
}

impl Group {
    pub fn anees_inside(&self) -> bool {
        (self.band.0..=self.band.1).contains(&self.anees)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consistency {
    pub runs: usize,
    pub judged_steps: usize,
    pub attitude: Group,
    pub position: Group,
    pub pose: Group,
    pub velocity: Group,
    /// Per axis (x, y, z of the error as each block defines it): the mean over the judged
    /// steps of the runs' mean of eᵢ² / Pᵢᵢ (1 for a consistent filter), for the attitude,
    /// the position and the velocity: which axis is conservative (< 1) or overconfident.
    pub per_axis: [[f64; 3]; 3],
}

/// The p-quantile of χ²(k) (Wilson–Hilferty: within 0.2 % of the exact value for k ≥ 24).
pub fn chi2_quantile(k: f64, z_p: f64) -> f64 {
    let c = 2.0 / (9.0 * k);
    k * (1.0 - c + z_p * c.sqrt()).powi(3)
}

/// The standard normal's 97.5 % quantile.
const Z_975: f64 = 1.959_964;

/// One step's NEES of the filter against the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepNees {
    pub attitude: f64,
    pub position: f64,
    /// Attitude and position together (6 dof).
    pub pose: f64,
    pub velocity: f64,
    /// eᵢ² / Pᵢᵢ per axis of the attitude, the position and the velocity.
    pub per_axis: [[f64; 3]; 3],
}

/// The NEES of `f` against `truth`; `None` when a covariance block cannot be inverted.
pub fn step_nees<const N: usize>(f: &quadstate_ekf::Eskf<N>, truth: &SimTruth) -> Option<StepNees> {
    let q_true = from_wxyz(truth.world_from_body);
    let dtheta = (f.x.world_from_body.inverse() * q_true).scaled_axis();
    let dp = Vector3::from(truth.pos_world_m) - f.x.pos_world_m;
    let e = Vector6::new(dtheta.x, dtheta.y, dtheta.z, dp.x, dp.y, dp.z);
    // Attitude then position: the error state's first six elements.
    let p6: Matrix6<f64> = f.p.fixed_view::<6, 6>(idx::ATT, idx::ATT).into_owned();
    let pa = f.cov_of(Block::Att);
    let pp = f.cov_of(Block::Pos);
    let dv = Vector3::from(truth.vel_world_mps) - f.x.vel_world_mps;
    let pv = f.cov_of(Block::Vel);
    let (ia, ip, i6, iv) = (
        pa.try_inverse()?,
        pp.try_inverse()?,
        p6.cholesky()?.inverse(),
        pv.try_inverse()?,
    );
    let per =
        |e: &Vector3<f64>, p: &nalgebra::Matrix3<f64>| [0, 1, 2].map(|i| e[i] * e[i] / p[(i, i)]);
    Some(StepNees {
        attitude: (dtheta.transpose() * ia * dtheta)[(0, 0)],
        position: (dp.transpose() * ip * dp)[(0, 0)],
        pose: (e.transpose() * i6 * e)[(0, 0)],
        velocity: (dv.transpose() * iv * dv)[(0, 0)],
        per_axis: [per(&dtheta, &pa), per(&dp, &pp), per(&dv, &pv)],
    })
}

/// The two-sided 95 % band of χ²(3), one run's NEES of a 3-dof block (tables: 0.2158 and
/// 9.3484; the Wilson–Hilferty form is not accurate at 3 dof).
pub const CHI2_3_BAND_95: (f64, f64) = (0.2158, 9.3484);

/// Per block, the share of one run's steps whose NEES lies inside [`CHI2_3_BAND_95`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct InBand {
    steps: u64,
    inside: [u64; 3],
    sums: [f64; 3],
}

impl InBand {
    pub fn add(&mut self, n: &StepNees) {
        self.steps += 1;
        for (i, v) in [n.attitude, n.position, n.velocity].into_iter().enumerate() {
            self.inside[i] += u64::from((CHI2_3_BAND_95.0..=CHI2_3_BAND_95.1).contains(&v));
            self.sums[i] += v;
        }
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Attitude, position, velocity: the share inside the band.
    pub fn fractions(&self) -> [f64; 3] {
        self.inside.map(|k| k as f64 / self.steps.max(1) as f64)
    }

    /// Attitude, position, velocity: the mean NEES (3 for a consistent filter).
    pub fn means(&self) -> [f64; 3] {
        self.sums.map(|s| s / self.steps.max(1) as f64)
    }
}

/// Runs the Monte-Carlo (see the module doc) on `bound-60s`. Seeds 1..=`seeds`.
pub fn measure(base: &Config, seeds: u64, seconds: f64, skip_s: f64) -> Consistency {
    measure_on(Scenario::Bound60s, base, seeds, seconds, skip_s)
}

/// [`measure`] on any scenario.
pub fn measure_on(
    scenario: Scenario,
    base: &Config,
    seeds: u64,
    seconds: f64,
    skip_s: f64,
) -> Consistency {
    let steps = (seconds * 1000.0).round() as usize;
    let skip = (skip_s * 1000.0).round() as usize;
    // Per step: sums over the runs of the four NEES and the nine per-axis ones, and how
    // many runs had a filter.
    let mut sums = vec![[0.0f64; 13]; steps];
    let mut count = vec![0u64; steps];
    for seed in 1..=seeds {
        let mut c = scenario.configure(base);
        c.scenario.seed = seed;
        let mut k = 0usize;
        run(scenario, &c, seconds, |s| {
            if let (Some(f), Some(slot)) = (s.filter, sums.get_mut(k)) {
                if let Some(n) = step_nees(f, &s.truth) {
                    slot[0] += n.attitude;
                    slot[1] += n.position;
                    slot[2] += n.pose;
                    slot[3] += n.velocity;
                    for (b, axes) in n.per_axis.iter().enumerate() {
                        for (i, v) in axes.iter().enumerate() {
                            slot[4 + 3 * b + i] += v;
                        }
                    }
                    count[k] += 1;
                }
            }
            k += 1;
        });
    }
    let m = seeds as f64;
    let judged: Vec<usize> = (skip..steps).filter(|&k| count[k] == seeds).collect();
    let group = |i: usize, dof: usize| {
        let n = (dof as f64) * m;
        let band = (chi2_quantile(n, -Z_975) / m, chi2_quantile(n, Z_975) / m);
        let means: Vec<f64> = judged.iter().map(|&k| sums[k][i] / m).collect();
        let len = means.len().max(1) as f64;
        Group {
            dof,
            anees: means.iter().sum::<f64>() / len,
            band,
            share_inside: means
                .iter()
                .filter(|v| (band.0..=band.1).contains(*v))
                .count() as f64
                / len,
            share_above: means.iter().filter(|v| **v > band.1).count() as f64 / len,
        }
    };
    let len = judged.len().max(1) as f64;
    let axis = |i: usize| judged.iter().map(|&k| sums[k][i] / m).sum::<f64>() / len;
    Consistency {
        per_axis: [0, 1, 2].map(|b| [0, 1, 2].map(|i| axis(4 + 3 * b + i))),
        runs: seeds as usize,
        judged_steps: judged.len(),
        attitude: group(0, 3),
        position: group(1, 3),
        pose: group(2, 6),
        velocity: group(3, 3),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_in_band_share_counts_each_block_against_the_three_dof_band() {
        let n = |v: f64| StepNees {
            attitude: v,
            position: 1.0,
            velocity: 20.0,
            pose: 0.0,
            per_axis: [[0.0; 3]; 3],
        };
        let mut b = InBand::default();
        for v in [0.1, 1.0, 3.0, 9.0] {
            b.add(&n(v));
        }
        assert_eq!(b.steps(), 4);
        assert_eq!(b.fractions(), [0.75, 1.0, 0.0]);
        assert!((b.means()[0] - 13.1 / 4.0).abs() < 1e-12);
    }

    #[test]
    fn the_chi_square_quantiles_match_the_tables() {
        // χ²(48): 30.755 and 69.023; χ²(96): 70.783 and 125.000 (tables).
        assert!((chi2_quantile(48.0, -Z_975) - 30.755).abs() < 0.05);
        assert!((chi2_quantile(48.0, Z_975) - 69.023).abs() < 0.05);
        assert!((chi2_quantile(96.0, -Z_975) - 70.783).abs() < 0.05);
        assert!((chi2_quantile(96.0, Z_975) - 125.000).abs() < 0.05);
    }
}
