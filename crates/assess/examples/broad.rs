//! The 6D orientation estimate on the four BROAD trials with the default options.
fn main() {
    let dir = std::path::Path::new("../shared/data/broad");
    let files = [
        "02_undisturbed_slow_rotation_B.csv.gz",
        "04_undisturbed_slow_rotation_with_breaks_A.csv.gz",
        "15_undisturbed_fast_translation_A.csv.gz",
        "25_disturbed_tapping_B.csv.gz",
    ];
    let o = quadstate_assess::broad::OrientationOptions::default();
    let mut sum = 0.0;
    for f in files {
        let Ok(t) = quadstate_assess::broad::read(&dir.join(f)) else {
            continue;
        };
        let s = quadstate_assess::broad::score(&t, &quadstate_assess::broad::estimate(&t, &o));
        println!("{f}: inclination {:.3}°", s.inclination_rmse_deg);
        sum += s.inclination_rmse_deg;
    }
    println!("mean {:.3}°", sum / 4.0);
}
