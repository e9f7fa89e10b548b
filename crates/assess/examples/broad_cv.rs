//! The tuning protocol of the BROAD orientation settings: leave-one-trial-out
//! cross-validation over a grid.
//!
//! For every point of the grid every trial is run once (causal, one pass, as the robot runs
//! the filter). Then, for each trial in turn, the point with the best mean score over the
//! *other* trials is chosen and scored on the held-out one: the mean of those held-out scores
//! is the protocol's cross-validated score, an honest estimate of what the chosen settings
//! give on a trial that took no part in choosing them. The point with the best mean over
//! every trial is what the protocol chooses; its all-trial mean is printed beside the
//! cross-validated score and is the optimistic one.
//!
//! ```text
//! cargo run --release -p quadstate-assess --example broad_cv -- [--mag] [--dir DIR]
//!     [--json FILE] [NAME=V1,V2,… …]
//! ```
//! The objective is the mean inclination RMSE (6D), or the mean total RMSE with `--mag`
//! (9D, the magnetometer's settings). NAME is a setting of `OrientationOptions` (the names
//! below, as the fields are called); with no NAME the defaults alone are scored, and their
//! cross-validated score is their all-trial score (nothing is chosen). `--dir` defaults to
//! `../shared/data/broad`, every `*.csv.gz` there.

use std::path::PathBuf;

use quadstate_assess::broad;
use quadstate_ekf::orientation::OrientationOptions;

/// The settings a grid may vary: name, and how a value is set.
const SETTINGS: &[(&str, fn(&mut OrientationOptions, f64))] = &[
    ("zero_velocity_sigma_mps", |o, v| {
        o.zero_velocity_sigma_mps = v
    }),
    ("zero_velocity_every", |o, v| {
        o.zero_velocity_every = v as usize
    }),
    ("rest_gravity_every", |o, v| {
        o.rest_gravity_every = v as usize
    }),
    ("rest_gyro_radps", |o, v| o.rest_gyro_radps = v),
    // 1: the robot's quasi-static gravity update on every sample; 0: at detected rest.
    ("gravity_quasi_static", |o, v| {
        o.gravity = if v != 0.0 {
            quadstate_ekf::orientation::GravityAid::QuasiStatic
        } else {
            quadstate_ekf::orientation::GravityAid::AtRest
        }
    }),
    ("gravity_sigma_mps2", |o, v| o.filter.gravity_sigma_mps2 = v),
    ("gravity_sigma_per_dev", |o, v| {
        o.filter.gravity_sigma_per_dev = v
    }),
    ("gravity_sigma_per_rate", |o, v| {
        o.filter.gravity_sigma_per_rate = v
    }),
    ("gravity_max_dev_mps2", |o, v| {
        o.filter.gravity_max_dev_mps2 = v
    }),
    ("rest_accel_dev_mps2", |o, v| o.rest_accel_dev_mps2 = v),
    ("rest_s", |o, v| o.rest_s = v),
    ("rest_gravity_sigma_mps2", |o, v| {
        o.rest_gravity_sigma_mps2 = v
    }),
    ("accel_bias_sigma_mps2", |o, v| o.accel_bias_sigma_mps2 = v),
    ("init_max_s", |o, v| o.init_max_s = v),
    ("rest_zero_rate_every", |o, v| {
        o.rest_zero_rate_every = v as usize
    }),
    ("imu_delay_s", |o, v| o.imu_delay_s = v),
    // 0: no zero-rate update at rest.
    ("rest_zero_rate_sigma_radps", |o, v| {
        o.rest_zero_rate_sigma_radps = v
    }),
    ("gyro_noise_radps_rthz", |o, v| {
        o.filter.gyro_noise_radps_rthz = v
    }),
    ("accel_noise_mps2_rthz", |o, v| {
        o.filter.accel_noise_mps2_rthz = v
    }),
    ("gyro_bias_walk_radps2_rthz", |o, v| {
        o.filter.gyro_bias_walk_radps2_rthz = v
    }),
    ("accel_bias_walk_mps3_rthz", |o, v| {
        o.filter.accel_bias_walk_mps3_rthz = v
    }),
    // 0: the scale stage off.
    ("gyro_scale_sigma", |o, v| o.filter.gyro_scale_sigma = v),
    ("magnetometer_heading_sigma_rad", |o, v| {
        o.magnetometer_heading_sigma_rad = Some(v)
    }),
    ("gyro_scale_max_linear_accel_mps2", |o, v| {
        o.gyro_scale_max_linear_accel_mps2 = v
    }),
    ("magnetometer_delay_s", |o, v| o.magnetometer_delay_s = v),
    ("magnetometer_every", |o, v| {
        o.magnetometer_every = v as usize
    }),
    ("gate_chi2_3", |o, v| o.filter.gate_chi2_3 = v),
    // 1: a repeated reading is not fused again; 0: it is.
    ("magnetometer_skip_repeated", |o, v| {
        o.magnetometer_skip_repeated = v != 0.0
    }),
    ("linear_accel_velocity_noise_rts", |o, v| {
        o.filter.linear_accel_velocity_noise_rts = v
    }),
    // 1: disturbance rejection on (the detector's defaults); 0: off. Any of the settings
    // below turns it on.
    ("mag_disturbance", |o, v| {
        o.mag_disturbance = (v != 0.0).then(|| o.mag_disturbance.unwrap_or_default())
    }),
    ("mag_norm_rel_threshold", |o, v| {
        o.mag_disturbance
            .get_or_insert_with(Default::default)
            .norm_rel_threshold = v
    }),
    ("mag_dip_threshold_rad", |o, v| {
        o.mag_disturbance
            .get_or_insert_with(Default::default)
            .dip_threshold_rad = v
    }),
    ("mag_max_rejection_s", |o, v| {
        o.mag_disturbance
            .get_or_insert_with(Default::default)
            .max_rejection_s = v
    }),
    // 1: a magnet travelling with the sensor is learned and taken out (the defaults); 0:
    // off. The settings below turn it on.
    ("mag_hard_iron", |o, v| {
        o.mag_hard_iron = (v != 0.0).then(|| o.mag_hard_iron.unwrap_or_default())
    }),
    ("mag_hard_iron_forget_s", |o, v| {
        o.mag_hard_iron
            .get_or_insert_with(Default::default)
            .forget_s = v
    }),
    ("mag_hard_iron_noise_ut", |o, v| {
        o.mag_hard_iron
            .get_or_insert_with(Default::default)
            .noise_ut = v
    }),
    ("mag_hard_iron_min_offset_ut", |o, v| {
        o.mag_hard_iron
            .get_or_insert_with(Default::default)
            .min_offset_ut = v
    }),
    ("mag_new_field_s", |o, v| {
        o.mag_disturbance
            .get_or_insert_with(Default::default)
            .new_field_s = v
    }),
];

struct Axis {
    name: String,
    set: fn(&mut OrientationOptions, f64),
    values: Vec<f64>,
}

fn usage(problem: &str) -> ! {
    eprintln!("broad_cv: {problem}");
    eprintln!("settings: {}", {
        let names: Vec<&str> = SETTINGS.iter().map(|(n, _)| *n).collect();
        names.join(", ")
    });
    std::process::exit(2)
}

fn main() {
    let mut dir = PathBuf::from("../shared/data/broad");
    let (mut nine_d, mut json) = (false, None::<PathBuf>);
    let mut axes: Vec<Axis> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--mag" => nine_d = true,
            "--dir" => {
                dir = args
                    .next()
                    .map_or_else(|| usage("--dir needs a path"), PathBuf::from)
            }
            "--json" => {
                json = Some(
                    args.next()
                        .map_or_else(|| usage("--json needs a path"), PathBuf::from),
                )
            }
            spec => {
                let Some((name, values)) = spec.split_once('=') else {
                    usage(&format!("{spec:?} is not NAME=V1,V2,…"))
                };
                let Some((_, set)) = SETTINGS.iter().find(|(n, _)| *n == name) else {
                    usage(&format!("no setting {name:?}"))
                };
                let values: Vec<f64> = values
                    .split(',')
                    .map(|v| {
                        v.parse()
                            .unwrap_or_else(|_| usage(&format!("{name}: {v:?} is not a number")))
                    })
                    .collect();
                // A count takes whole numbers from 1 on (a cast would truncate silently).
                if name.ends_with("_every") {
                    if let Some(v) = values.iter().find(|v| !(v.fract() == 0.0 && **v >= 1.0)) {
                        usage(&format!("{name}: {v} is not a count (1, 2, …)"))
                    }
                }
                axes.push(Axis {
                    name: name.to_string(),
                    set: *set,
                    values,
                });
            }
        }
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| usage(&format!("{}: {e}", dir.display())))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".csv.gz"))
        .collect();
    files.sort();
    let trials: Vec<broad::Trial> = files
        .iter()
        .map(|p| broad::read(p).unwrap_or_else(|e| usage(&e.to_string())))
        .collect();
    if trials.len() < 2 {
        usage("leave-one-out needs at least two trials");
    }
    let base = if nine_d {
        OrientationOptions::nine_d()
    } else {
        OrientationOptions::default()
    };
    // Every point of the grid: its values, one per axis.
    let mut points: Vec<Vec<f64>> = vec![Vec::new()];
    for axis in &axes {
        points = points
            .iter()
            .flat_map(|p| {
                axis.values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.push(*v);
                    q
                })
            })
            .collect();
    }
    let options = |point: &[f64]| {
        let mut o = base;
        for (axis, v) in axes.iter().zip(point) {
            (axis.set)(&mut o, *v);
        }
        o
    };
    let objective = |s: &broad::Scores| {
        if nine_d {
            s.total_rmse_deg
        } else {
            s.inclination_rmse_deg
        }
    };
    // scores[point][trial], the two cores sharing the points.
    let scores: Vec<Vec<broad::Scores>> = {
        let next = std::sync::atomic::AtomicUsize::new(0);
        let done = std::sync::Mutex::new(vec![Vec::new(); points.len()]);
        std::thread::scope(|s| {
            for _ in 0..std::thread::available_parallelism().map_or(1, |n| n.get()) {
                s.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(point) = points.get(i) else { break };
                    let o = options(point);
                    let row: Vec<broad::Scores> = trials
                        .iter()
                        .map(|t| match broad::estimate(t, &o) {
                            Ok(est) => broad::score(t, &est),
                            Err(e) => usage(&format!("{}: {e}", t.name)),
                        })
                        .collect();
                    done.lock().unwrap_or_else(|e| e.into_inner())[i] = row;
                });
            }
        });
        done.into_inner().unwrap_or_else(|e| e.into_inner())
    };
    let mean_without = |p: usize, left_out: Option<usize>| {
        let (sum, n) = scores[p]
            .iter()
            .enumerate()
            .filter(|(t, _)| Some(*t) != left_out)
            .fold((0.0, 0usize), |(s, n), (_, x)| (s + objective(x), n + 1));
        sum / n as f64
    };
    let best = |left_out: Option<usize>| {
        (0..points.len())
            .min_by(|a, b| mean_without(*a, left_out).total_cmp(&mean_without(*b, left_out)))
            .unwrap_or(0)
    };
    let label = |p: usize| {
        if axes.is_empty() {
            "defaults".to_string()
        } else {
            axes.iter()
                .zip(&points[p])
                .map(|(a, v)| format!("{}={v}", a.name))
                .collect::<Vec<_>>()
                .join(" ")
        }
    };
    let what = if nine_d { "9D total" } else { "6D inclination" };
    println!(
        "{what} RMSE, degrees; {} points × {} trials",
        points.len(),
        trials.len()
    );
    let mut folds = Vec::new();
    for (t, trial) in trials.iter().enumerate() {
        let chosen = best(Some(t));
        let held_out = objective(&scores[chosen][t]);
        println!(
            "  held out {:<48} chosen on the others: {:<40} → {held_out:.3}",
            trial.name,
            label(chosen)
        );
        folds.push(serde_json::json!({
            "trial": trial.name,
            "chosen": label(chosen),
            "held_out_deg": held_out,
        }));
    }
    let cv = folds
        .iter()
        .filter_map(|f| f["held_out_deg"].as_f64())
        .sum::<f64>()
        / trials.len() as f64;
    let all = best(None);
    println!("cross-validated (leave one trial out): {cv:.3}");
    println!(
        "chosen on every trial: {} → mean {:.3} (optimistic: scored on the trials it was chosen on)",
        label(all),
        mean_without(all, None)
    );
    println!("  per trial, chosen settings:");
    for (t, trial) in trials.iter().enumerate() {
        let s = &scores[all][t];
        println!(
            "    {:<48} inclination {:.3}  heading {:.3}  total {:.3}",
            trial.name, s.inclination_rmse_deg, s.heading_rmse_deg, s.total_rmse_deg
        );
    }
    if let Some(path) = json {
        let grid: Vec<serde_json::Value> = (0..points.len())
            .map(|p| {
                serde_json::json!({
                    "settings": label(p),
                    "mean_deg": mean_without(p, None),
                    "per_trial_deg": scores[p].iter().map(objective).collect::<Vec<_>>(),
                    "per_trial_inclination_deg": scores[p]
                        .iter()
                        .map(|s| s.inclination_rmse_deg)
                        .collect::<Vec<_>>(),
                    "per_trial_heading_deg": scores[p]
                        .iter()
                        .map(|s| s.heading_rmse_deg)
                        .collect::<Vec<_>>(),
                })
            })
            .collect();
        let doc = serde_json::json!({
            "objective": what,
            "trials": trials.iter().map(|t| t.name.clone()).collect::<Vec<_>>(),
            "folds": folds,
            "cross_validated_deg": cv,
            "chosen": label(all),
            "chosen_all_trials_deg": mean_without(all, None),
            "grid": grid,
        });
        if let Err(e) = std::fs::write(&path, format!("{doc:#}\n")) {
            usage(&format!("{}: {e}", path.display()));
        }
    }
}
