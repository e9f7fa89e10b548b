//! The 6D orientation estimate on the four BROAD trials with the default options.
//! (`BA=`, `ZV=`, `ZVN=`, `RS=`, `GN=`, `BW=`, `GW=`, `RG=`, `RA=`, `RT=`, `AN=`, `SCALE=` (the
//! gyro scale prior σ; 0 = off) override options for exploration.) Diagnostics that change the data, not the filter: `GSX=`/`GSY=`/`GSZ=` scale
//! a gyro axis by (1 + value), `LAG=n` delays the IMU by n samples against the reference.
//! `INC=1` prints the mean inclination instead of the mean total RMSE.
fn main() {
    let dir = std::path::Path::new("../shared/data/broad");
    let files = [
        "02_undisturbed_slow_rotation_B.csv.gz",
        "04_undisturbed_slow_rotation_with_breaks_A.csv.gz",
        "15_undisturbed_fast_translation_A.csv.gz",
        "25_disturbed_tapping_B.csv.gz",
    ];
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    let mut o = quadstate_ekf::orientation::OrientationOptions::default();
    if let Some(v) = env("BA") {
        o.accel_bias_sigma_mps2 = v;
    }
    if let Some(v) = env("ZVN") {
        o.zero_velocity_every = v as usize;
    }
    if let Some(v) = env("ZV") {
        o.zero_velocity_sigma_mps = v;
    }
    if let Some(v) = env("RS") {
        o.rest_gravity_sigma_mps2 = v;
    }
    if let Some(v) = env("GN") {
        o.filter.gyro_noise_radps_rthz = v;
    }
    if let Some(v) = env("BW") {
        o.filter.accel_bias_walk_mps3_rthz = v;
    }
    if let Some(v) = env("GW") {
        o.filter.gyro_bias_walk_radps2_rthz = v;
    }
    if let Some(v) = env("MAG") {
        o.magnetometer_heading_sigma_rad = Some(v);
        let nine = quadstate_ekf::orientation::OrientationOptions::nine_d();
        o.filter.gyro_scale_sigma = nine.filter.gyro_scale_sigma;
        o.rest_zero_rate_sigma_radps = nine.rest_zero_rate_sigma_radps;
    }
    if let Some(v) = env("RG") {
        o.rest_gyro_radps = v;
    }
    if let Some(v) = env("RA") {
        o.rest_accel_dev_mps2 = v;
    }
    if let Some(v) = env("RT") {
        o.rest_s = v;
    }
    if let Some(v) = env("AN") {
        o.filter.accel_noise_mps2_rthz = v;
    }
    if let Some(v) = env("SCALE") {
        o.filter.gyro_scale_sigma = v;
    }
    if let Some(v) = env("GATE1") {
        o.filter.gate_chi2_1 = v;
    }
    let mut sum = 0.0;
    let mut line = String::new();
    for f in files {
        let Ok(mut t) = quadstate_assess::broad::read(&dir.join(f)) else {
            continue;
        };
        for (i, k) in ["GSX", "GSY", "GSZ"].iter().enumerate() {
            if let Some(v) = env(k) {
                for g in t.gyro_radps.iter_mut() {
                    g[i] *= 1.0 + v;
                }
            }
        }
        if let Some(n) = env("LAG").map(|v| v as usize) {
            for k in (n..t.gyro_radps.len()).rev() {
                t.gyro_radps[k] = t.gyro_radps[k - n];
                t.accel_mps2[k] = t.accel_mps2[k - n];
            }
        }
        let est = match quadstate_assess::broad::estimate(&t, &o) {
            Ok(est) => est,
            Err(e) => {
                eprintln!("{}: {e}", t.name);
                std::process::exit(2);
            }
        };
        if std::env::var("DEBUG0").is_ok() {
            if let Some(r) = t.reference[0] {
                println!(
                    "t0 errors {:?}",
                    quadstate_assess::broad::errors_deg(&est[0], &r)
                );
            }
        }
        let s = quadstate_assess::broad::score(&t, &est);
        line += &format!(
            "{:.3}/{:.2}/{:.2} ",
            s.inclination_rmse_deg, s.heading_rmse_deg, s.total_rmse_deg
        );
        sum += if std::env::var("INC").is_ok() {
            s.inclination_rmse_deg
        } else {
            s.total_rmse_deg
        };
    }
    println!("{line}| mean total {:.3}°", sum / 4.0);
}
