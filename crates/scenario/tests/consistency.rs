//! The estimator is consistent on the simulator: over 16 seeds × 15 s of `bound-60s` with
//! motion capture (the shipped `config/sim.toml`), the mean NEES of the attitude, the
//! position and the whole pose lies inside the χ² 95 % band of the runs' mean.

use quadstate_config::Config;
use quadstate_scenario::consistency::measure;

#[test]
fn the_mean_nees_of_attitude_position_and_pose_is_inside_the_chi_square_band() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
    let base = Config::load(&path).unwrap();
    let c = measure(&base, 16, 15.0, 2.0);
    assert!(c.judged_steps > 12_000, "{c:?}");
    eprintln!(
        "velocity (reported, not yet held to the band): {:?}",
        c.velocity
    );
    for g in [c.attitude, c.position, c.pose] {
        eprintln!(
            "{} dof: ANEES {:.2} in [{:.2}, {:.2}]? {:.1} % of steps inside",
            g.dof,
            g.anees,
            g.band.0,
            g.band.1,
            g.share_inside * 100.0
        );
        assert!(g.anees_inside(), "{g:?}");
    }
}
