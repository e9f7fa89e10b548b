//! `quadstate sim --scenario NAME`: a named scenario offline, scored against its truth.

use std::path::Path;

use quadstate_messages::estimate_flags;
use quadstate_rt::exit_code;
use quadstate_scenario::{run, Scenario};

#[derive(Default)]
struct Rms {
    sum_sq: f64,
    abs: f64,
    n: u64,
}

impl Rms {
    fn add(&mut self, e: f64) {
        self.sum_sq += e * e;
        self.abs += e.abs();
        self.n += 1;
    }
    fn rms(&self) -> f64 {
        (self.sum_sq / self.n.max(1) as f64).sqrt()
    }
    fn mae(&self) -> f64 {
        self.abs / self.n.max(1) as f64
    }
}

pub fn run_scenario(
    name: &str,
    config: &Path,
    seed: Option<u64>,
    duration: Option<f64>,
    metrics: Option<&Path>,
) -> i32 {
    let Some(scenario) = Scenario::from_name(name) else {
        let known: Vec<&str> = Scenario::ALL.iter().map(|s| s.name()).collect();
        eprintln!("quadstate sim: unknown scenario {name:?}; known: {known:?}");
        return exit_code::CONFIG;
    };
    let base = match quadstate_config::Config::load(config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate sim: {e}");
            return exit_code::CONFIG;
        }
    };
    let mut cfg = scenario.configure(&base);
    if let Some(s) = seed {
        cfg.scenario.seed = s;
    }
    let duration_s = duration.unwrap_or(scenario.duration_s());
    if !(duration_s.is_finite() && duration_s > 0.0) {
        eprintln!("quadstate sim: --duration must be positive, got {duration_s}");
        return exit_code::CONFIG;
    }
    let (mut pitch, mut height, mut pos) = (Rms::default(), Rms::default(), Rms::default());
    // CoM apex of each flight (both pairs off the ground, vertical speed crossing zero).
    let (mut apex_sum, mut apexes, mut prev_vz) = (0.0f64, 0u64, 0.0f64);
    let (mut speed_sum, mut speed_n) = (0.0f64, 0u64);
    let started = std::time::Instant::now();
    let summary = run(scenario, &cfg, duration_s, |s| {
        let vz = s.truth.vel_world_mps[2];
        if prev_vz > 0.0 && vz <= 0.0 && s.truth.contact == [0, 0] {
            apex_sum += s.truth.pos_world_m[2];
            apexes += 1;
        }
        prev_vz = vz;
        if s.gait_mode == quadstate_gait::Mode::Bound {
            speed_sum += s.truth.vel_world_mps[0];
            speed_n += 1;
        }
        let Some(e) = s.estimate.filter(|e| e.flags & estimate_flags::VALID != 0) else {
            return;
        };
        let q_t = quadstate_sim::rotation::from_wxyz(s.truth.world_from_body);
        let q_e = quadstate_sim::rotation::from_wxyz(e.world_from_body);
        pitch.add((q_t.inverse() * q_e).scaled_axis().y.to_degrees());
        height.add((e.pos_world_m[2] - s.truth.pos_world_m[2]) * 1e3);
        let d =
            nalgebra::Vector3::from(e.pos_world_m) - nalgebra::Vector3::from(s.truth.pos_world_m);
        pos.add(d.norm() * 1e3);
    });
    let wall_s = started.elapsed().as_secs_f64();
    let json = serde_json::json!({
        "scenario": scenario.name(),
        "seed": cfg.scenario.seed,
        "duration_s": duration_s,
        "strides": summary.strides,
        "mean_apex_m": apex_sum / apexes.max(1) as f64,
        "mean_speed_mps": speed_sum / speed_n.max(1) as f64,
        "falls": summary.falls,
        "pitch_rmse_deg": pitch.rms(),
        "pitch_mae_deg": pitch.mae(),
        "height_rmse_mm": height.rms(),
        "height_mae_mm": height.mae(),
        "pos_rmse_mm": pos.rms(),
        "scored_samples": pitch.n,
        "steps_per_s": summary.steps as f64 / wall_s,
    });
    println!(
        "{}",
        serde_json::to_string_pretty(&json).unwrap_or_default()
    );
    if let Some(path) = metrics {
        if let Err(e) = std::fs::write(
            path,
            serde_json::to_string_pretty(&json).unwrap_or_default(),
        ) {
            eprintln!("quadstate sim: cannot write {}: {e}", path.display());
            return 1;
        }
    }
    exit_code::OK
}

/// `quadstate estimate --input TRIAL`: the 6D orientation estimate of a BROAD trial, scored
/// with the benchmark's metric.
pub fn estimate(input: &Path, out: Option<&Path>, metrics: Option<&Path>) -> i32 {
    use quadstate_assess::broad;
    let trial = match broad::read(input) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("quadstate estimate: {e}");
            return exit_code::CONFIG;
        }
    };
    let options = broad::OrientationOptions::default();
    let started = std::time::Instant::now();
    let est = broad::estimate(&trial, &options);
    let wall_s = started.elapsed().as_secs_f64();
    let s = broad::score(&trial, &est);
    let json = serde_json::json!({
        "input": input.display().to_string(),
        "samples": trial.len(),
        "scored_samples": s.samples,
        "inclination_rmse_deg": s.inclination_rmse_deg,
        "heading_rmse_deg": s.heading_rmse_deg,
        "total_rmse_deg": s.total_rmse_deg,
        "samples_per_s": trial.len() as f64 / wall_s,
        "mode": "6D (gyro + accelerometer)",
    });
    println!(
        "{}",
        serde_json::to_string_pretty(&json).unwrap_or_default()
    );
    if let Some(path) = out {
        let mut text = String::from("t_s,qw,qx,qy,qz\n");
        for (t, q) in trial.t_s.iter().zip(&est) {
            text += &format!("{t},{},{},{},{}\n", q.w, q.i, q.j, q.k);
        }
        if let Err(e) = std::fs::write(path, text) {
            eprintln!("quadstate estimate: cannot write {}: {e}", path.display());
            return 1;
        }
    }
    if let Some(path) = metrics {
        if let Err(e) = std::fs::write(
            path,
            serde_json::to_string_pretty(&json).unwrap_or_default(),
        ) {
            eprintln!("quadstate estimate: cannot write {}: {e}", path.display());
            return 1;
        }
    }
    exit_code::OK
}
