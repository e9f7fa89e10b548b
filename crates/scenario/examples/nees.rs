//! Monte-Carlo consistency of the estimator on the simulator (`cargo run --release -p
//! quadstate-scenario --example nees`): over M seeds of 12 s of the bounding scenario with
//! motion capture, the mean (over the runs) NEES of attitude and position — the 6-dof error
//! against the truth weighed by the filter's full 6×6 covariance block — and the share of
//! time steps (after the first two seconds) where it lies inside the chi-square 95 % band of
//! 6M degrees of freedom divided by M; attitude and position NEES apart. A consistent filter
//! has ≈95 % inside. This is a measurement, printed: the filter is not consistent yet (see
//! docs/results.md), so it is not a test.

use nalgebra::{Matrix6, Vector6};
use quadstate_config::Config;
use quadstate_scenario::{run, Scenario};
use quadstate_sim::rotation::from_wxyz;

const M: usize = 8;
/// χ²(48) 2.5 % and 97.5 % quantiles.
const CHI2_48: (f64, f64) = (30.755, 69.023);

fn main() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
    let Ok(base) = Config::load(&path) else {
        eprintln!("cannot read {}", path.display());
        return;
    };
    let seconds = 12.0;
    let steps = (seconds * 1000.0) as usize;
    let mut sum = vec![0.0; steps];
    let mut count = vec![0usize; steps];
    let (mut att_sum, mut pos_sum, mut n_sum) = (0.0, 0.0, 0.0);
    for seed in 1..=M as u64 {
        let mut c = Scenario::Bound60s.configure(&base);
        c.scenario.seed = seed;
        let mut k = 0;
        run(Scenario::Bound60s, &c, seconds, |s| {
            if let Some(f) = s.filter {
                let q_true = from_wxyz(s.truth.world_from_body);
                // Attitude error in the body frame (the filter's convention), then position.
                let dtheta = (f.x.world_from_body.inverse() * q_true).scaled_axis();
                let dp = nalgebra::Vector3::from(s.truth.pos_world_m) - f.x.pos_world_m;
                let e = Vector6::new(dtheta.x, dtheta.y, dtheta.z, dp.x, dp.y, dp.z);
                let p: Matrix6<f64> = f.p.fixed_view::<6, 6>(0, 0).into_owned();
                if let Some(inv) = p.try_inverse() {
                    sum[k] += (e.transpose() * inv * e)[(0, 0)];
                    count[k] += 1;
                    let pa: nalgebra::Matrix3<f64> = f.p.fixed_view::<3, 3>(0, 0).into_owned();
                    let pp: nalgebra::Matrix3<f64> = f.p.fixed_view::<3, 3>(3, 3).into_owned();
                    if let (Some(ia), Some(ip)) = (pa.try_inverse(), pp.try_inverse()) {
                        att_sum += (dtheta.transpose() * ia * dtheta)[(0, 0)];
                        pos_sum += (dp.transpose() * ip * dp)[(0, 0)];
                        n_sum += 1.0;
                    }
                }
            }
            k += 1;
        });
    }
    let (lo, hi) = (CHI2_48.0 / M as f64, CHI2_48.1 / M as f64);
    let judged: Vec<f64> = (2000..steps)
        .filter(|&k| count[k] == M)
        .map(|k| sum[k] / M as f64)
        .collect();
    let inside =
        judged.iter().filter(|v| (lo..=hi).contains(*v)).count() as f64 / judged.len() as f64;
    let mean = judged.iter().sum::<f64>() / judged.len() as f64;
    println!(
        "attitude NEES {:.2} (3), position NEES {:.2} (3)",
        att_sum / n_sum,
        pos_sum / n_sum
    );
    println!(
        "mean NEES {mean:.2} (6 expected), {:.1} % of steps inside [{lo:.2}, {hi:.2}]",
        inside * 100.0
    );
}
