//! `quadstate assess` end to end with the real binary and real files: a synthetic pair of
//! records with a known offset, clock drift, IMU misalignment and gyro noise density is
//! recovered within stated tolerances; the report renders (every PNG decodes and is not
//! blank, the HTML references them all); malformed inputs are refused naming the file, the
//! line and the problem, with exit code 2.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use quadstate_assess::logs::{write_imu, write_mocap};

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qs-assess-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn assess(args: &[&str], out: &Path) -> (std::process::Output, Option<serde_json::Value>) {
    let o = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg("assess")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let m = std::fs::read_to_string(out.join("metrics.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    (o, m)
}

/// `assess` on an IMU log and a motion-capture log; its metrics (it must succeed).
fn assess_pair(imu: &Path, mocap: &Path, out: &Path, what: &str) -> serde_json::Value {
    let (o, metrics) = assess(
        &[
            "--imu",
            imu.to_str().unwrap(),
            "--mocap",
            mocap.to_str().unwrap(),
        ],
        out,
    );
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    metrics.unwrap()
}

struct Rng(u64);
impl Rng {
    fn gauss(&mut self) -> f64 {
        let mut u = || {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (a, b) = (u(), u());
        (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
    }
}

/// Body rate: rest for 30 s, then smooth rotations about all axes, then rest again.
fn body_rate(t: f64) -> Vector3<f64> {
    if !(30.0..210.0).contains(&t) {
        return Vector3::zeros();
    }
    let ramp = ((t - 30.0).min(210.0 - t) / 2.0).min(1.0);
    // Slow swings and a 1.5–3 Hz component (a gait's), so the rate has sharp features.
    ramp * Vector3::new(
        0.8 * (0.9 * t).sin() + 0.3 * (2.3 * t).cos() + 0.4 * (11.0 * t).sin(),
        0.7 * (0.7 * t + 1.0).sin() + 0.4 * (3.1 * t).sin() + 0.5 * (17.0 * t + 0.3).sin(),
        0.5 * (0.5 * t).cos() + 0.3 * (1.7 * t).sin() + 0.3 * (9.0 * t).cos(),
    )
}

/// How the synthetic IMU's stamps and the reference's clock are spoiled.
#[derive(Clone, Copy)]
struct Timing {
    drift_ppm: f64,
    /// Drop bursts of 12 samples every 4 s (1.5 % at 200 Hz).
    drop_bursts: bool,
    /// White jitter of the IMU's stamps, s (1σ).
    jitter_s: f64,
    /// The reference stamped at receipt (4 ms + exponential jitter, mean 5 ms) with the
    /// camera's capture time beside it, its clock 50 ppm fast and 12.3 s ahead.
    camera: bool,
}

/// The synthetic rotation seen by a noisy IMU (true time, up to the stamps' jitter) and by
/// motion capture on its own clock (`t_ref = t·(1 + drift) + offset0`): the two logs, and
/// the offset at the middle of the record.
fn synthetic_timing(d: &Path, tm: Timing) -> (PathBuf, PathBuf, f64) {
    let (imu_hz, ref_hz, duration, offset0) = (200.0, 120.0, 240.0, 0.2631);
    let h = 1e-3;
    let mut q = UnitQuaternion::from_euler_angles(0.1, -0.05, 0.3);
    let n_fine = (duration / h) as usize;
    let mut truth = Vec::with_capacity(n_fine);
    for k in 0..n_fine {
        truth.push(q);
        q *= UnitQuaternion::from_scaled_axis(body_rate(k as f64 * h + 0.5 * h) * h);
    }
    // Interpolated: a nearest-sample lookup would shift the reference by up to half a step.
    let q_at = |t: f64| {
        let x = (t / h).clamp(0.0, (n_fine - 2) as f64);
        let i = x.floor() as usize;
        truth[i].slerp(&truth[i + 1], x - i as f64)
    };
    let mut rng = Rng(0x5eed_0022);
    let dt = 1.0 / imu_hz;
    let (mut ti, mut gy, mut ac) = (vec![], vec![], vec![]);
    for k in 0..(duration * imu_hz) as usize - 10 {
        if tm.drop_bursts && k % 800 < 12 && k > 800 {
            continue;
        }
        let t = k as f64 * dt;
        ti.push(t + tm.jitter_s * rng.gauss());
        gy.push(
            body_rate(t)
                + Vector3::new(rng.gauss(), rng.gauss(), rng.gauss()) * (0.0009 / dt.sqrt()),
        );
        ac.push(q_at(t).inverse() * Vector3::new(0.0, 0.0, 9.81));
    }
    let (mut tr, mut cap, mut qr) = (vec![], vec![], vec![]);
    for k in 0..(duration * ref_hz) as usize - 10 {
        let t = k as f64 / ref_hz;
        if tm.camera {
            // Received in order: a frame held up holds up the ones behind it.
            let u: f64 = (rng.gauss().abs() * 0.7).min(4.0);
            let after = tr.last().map_or(f64::MIN, |p: &f64| p + 1e-6);
            tr.push((t + 0.004 + 0.005 * u).max(after));
            cap.push(t * (1.0 + 50e-6) + 12.3);
        } else {
            tr.push(t * (1.0 + tm.drift_ppm * 1e-6) + offset0);
        }
        qr.push(q_at(t));
    }
    let (imu, mocap) = (d.join("imu.csv"), d.join("mocap.csv"));
    write_imu(&imu, &ti, &gy, &ac).unwrap();
    let mut text = String::from("t_s,qw,qx,qy,qz,px,py,pz");
    text += if tm.camera { ",capture_t_s\n" } else { "\n" };
    for k in 0..tr.len() {
        let q = qr[k];
        text += &format!(
            "{:.9},{:e},{:e},{:e},{:e},0,0,0.3",
            tr[k], q.w, q.i, q.j, q.k
        );
        text += &if tm.camera {
            format!(",{:.9}\n", cap[k])
        } else {
            "\n".into()
        };
    }
    std::fs::write(&mocap, text).unwrap();
    let expected = if tm.camera {
        0.004
    } else {
        offset0 + tm.drift_ppm * 1e-6 * duration / 2.0
    };
    (imu, mocap, expected)
}

#[test]
fn dropped_bursts_and_jitter_move_neither_the_offset_nor_the_drift_and_the_camera_clock_is_found() {
    let d = dir("timing");
    let cases = [
        (
            "bursts and jitter, no drift",
            Timing {
                drift_ppm: 0.0,
                drop_bursts: true,
                jitter_s: 100e-6,
                camera: false,
            },
        ),
        (
            "bursts and jitter, 150 ppm",
            Timing {
                drift_ppm: 150.0,
                drop_bursts: true,
                jitter_s: 100e-6,
                camera: false,
            },
        ),
        (
            "camera capture times",
            Timing {
                drift_ppm: 0.0,
                drop_bursts: false,
                jitter_s: 0.0,
                camera: true,
            },
        ),
    ];
    for (name, tm) in cases {
        let (imu, mocap, expected) = synthetic_timing(&d, tm);
        let j = assess_pair(&imu, &mocap, &d.join("out"), name);
        let off = j["time_offset_s"].as_f64().unwrap();
        let drift = j["clock_drift_ppm"].as_f64().unwrap_or(f64::NAN);
        eprintln!(
            "{name}: offset {:+.3} ms from the truth, drift {drift:.2} ppm, gaps {}, camera clock {} s / {} ppm",
            (off - expected) * 1e3,
            j["imu_time_gaps"],
            j["camera_clock_offset_s"],
            j["camera_clock_drift_ppm"]
        );
        assert!(
            (off - expected).abs() < 1e-3,
            "{name}: offset {off} vs {expected}"
        );
        if tm.camera {
            let cd = j["camera_clock_drift_ppm"].as_f64().unwrap();
            assert!((cd - 50.0).abs() < 2.0, "{name}: camera drift {cd}");
            // Host − camera at the middle (≈120 s of true time): −12.3 s, the camera's 50 ppm
            // over that, plus the smallest transport latency (4 ms).
            let co = j["camera_clock_offset_s"].as_f64().unwrap();
            let expected_co = -12.3 - 50e-6 * 119.9 + 0.004;
            assert!(
                (co - expected_co).abs() < 0.5e-3,
                "{name}: camera offset {co} vs {expected_co}"
            );
            // The reference is on the host's clock once re-stamped: no drift left.
            assert!(drift.abs() < 10.0, "{name}: drift {drift}");
        } else {
            assert!(
                (drift - tm.drift_ppm).abs() < 10.0,
                "{name}: drift {drift} vs {}",
                tm.drift_ppm
            );
            assert_eq!(j["camera_clock_drift_ppm"], serde_json::Value::Null);
            let gaps = &j["imu_time_gaps"];
            assert_eq!(gaps["count"], 59, "{name}: {gaps}");
            // 12 a gap, give or take one where the jitter rounds a gap's length down.
            let missing = gaps["missing_samples"].as_i64().unwrap();
            assert!((missing - 59 * 12).abs() <= 3, "{name}: {gaps}");
            // The spacings' jitter: √2 the stamps' own 100 µs.
            let jitter = gaps["spacing_jitter_us"].as_f64().unwrap();
            assert!(
                (jitter / (100.0 * 2f64.sqrt()) - 1.0).abs() < 0.1,
                "{name}: {gaps}"
            );
            assert!(j["diagnosis"].to_string().contains("imu_time_gaps"));
        }
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_synthetic_pair_gives_back_its_offset_drift_misalignment_and_noise_density() {
    let d = dir("synthetic");
    let (imu_hz, ref_hz, duration) = (200.0, 120.0, 240.0);
    let (offset0, drift_ppm) = (0.2631, 150.0);
    let density = 0.0009; // rad/s/√Hz
    let misalign = UnitQuaternion::from_axis_angle(
        &Unit::new_normalize(Vector3::new(0.4, -1.0, 0.7)),
        3f64.to_radians(),
    );
    // Truth on a fine grid.
    let h = 1e-3;
    let mut q = UnitQuaternion::from_euler_angles(0.1, -0.05, 0.3);
    let n_fine = (duration / h) as usize;
    let mut truth = Vec::with_capacity(n_fine);
    for k in 0..n_fine {
        let t = k as f64 * h;
        truth.push(q);
        q *= UnitQuaternion::from_scaled_axis(body_rate(t + 0.5 * h) * h);
    }
    let q_at = |t: f64| truth[((t / h).round() as usize).min(n_fine - 1)];
    // The IMU (its clock is true time): misaligned by `misalign`, white noise, a bias.
    let mut rng = Rng(0x5eed_0004);
    let dt = 1.0 / imu_hz;
    let (mut ti, mut gy, mut ac) = (vec![], vec![], vec![]);
    let bias = Vector3::new(0.002, -0.001, 0.0015);
    let n = (duration * imu_hz) as usize - 10;
    for k in 0..n {
        let t = k as f64 * dt;
        let w = body_rate(t);
        let noise = Vector3::new(rng.gauss(), rng.gauss(), rng.gauss()) * (density / dt.sqrt());
        ti.push(t);
        gy.push(misalign.inverse() * w + bias + noise);
        let f = q_at(t).inverse() * Vector3::new(0.0, 0.0, 9.81);
        let an = Vector3::new(rng.gauss(), rng.gauss(), rng.gauss()) * (0.002 / dt.sqrt());
        ac.push(misalign.inverse() * f + an);
    }
    // The reference on its own clock: t_ref = t·(1 + drift) + offset0, some frames lost.
    let (mut tr, mut qr, mut pr) = (vec![], vec![], vec![]);
    let m = (duration * ref_hz) as usize - 10;
    for k in 0..m {
        let t = k as f64 / ref_hz;
        tr.push(t * (1.0 + drift_ppm * 1e-6) + offset0);
        let lost = (k / 60) % 17 == 5;
        qr.push((!lost).then(|| q_at(t)));
        pr.push((!lost).then(|| Vector3::new(0.1 * t.sin(), 0.0, 0.3)));
    }
    let (imu, mocap) = (d.join("imu.csv"), d.join("mocap.csv"));
    write_imu(&imu, &ti, &gy, &ac).unwrap();
    write_mocap(&mocap, &tr, &qr, &pr).unwrap();
    let out = d.join("report");
    let (o, metrics) = assess(
        &[
            "--imu",
            imu.to_str().unwrap(),
            "--mocap",
            mocap.to_str().unwrap(),
        ],
        &out,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j = metrics.unwrap();
    eprintln!(
        "offset {} drift {} misalignment {}",
        j["time_offset_s"], j["clock_drift_ppm"], j["misalignment_deg"]
    );
    // The offset is the one at the middle of the record (the drift moves it along).
    let expected = offset0 + drift_ppm * 1e-6 * duration / 2.0;
    let off = j["time_offset_s"].as_f64().unwrap();
    assert!((off - expected).abs() < 1e-3, "offset {off} vs {expected}");
    let drift = j["clock_drift_ppm"].as_f64().expect("no drift estimate");
    assert!(
        (drift - drift_ppm).abs() < 20.0,
        "drift {drift} ppm vs {drift_ppm}"
    );
    let qj = &j["imu_to_body_quat_wxyz"];
    let got = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        qj[0].as_f64().unwrap(),
        qj[1].as_f64().unwrap(),
        qj[2].as_f64().unwrap(),
        qj[3].as_f64().unwrap(),
    ));
    let rot_err = got.angle_to(&misalign).to_degrees();
    assert!(rot_err < 0.1, "IMU-to-body off by {rot_err}°");
    assert!((j["misalignment_deg"].as_f64().unwrap() - 3.0).abs() < 0.1);
    for axis in ["gyro_x", "gyro_y", "gyro_z"] {
        let nd = j["allan"][axis]["white_noise_density_rthz"]["value"]
            .as_f64()
            .unwrap();
        let ci = &j["allan"][axis]["white_noise_density_rthz"]["ci95"];
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(
            lo < density && density < hi,
            "{axis}: {density} outside {lo}–{hi}"
        );
        // The 30 s rests cannot show the long-τ terms, and say so.
        assert_eq!(j["allan"][axis]["rate_random_walk"]["observable"], false);
        assert!(
            (nd / density - 1.0).abs() < 0.1,
            "{axis}: {nd} vs {density}"
        );
    }
    // The same as a Kalibr / OpenVINS imu.yaml: the density, and the walk left out.
    let yaml = std::fs::read_to_string(out.join("imu.yaml")).unwrap();
    let gyro_nd: f64 = yaml
        .lines()
        .find_map(|l| l.strip_prefix("gyroscope_noise_density: "))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no gyroscope_noise_density in\n{yaml}"));
    assert!((gyro_nd / density - 1.0).abs() < 0.1, "{yaml}");
    assert!(
        yaml.contains("# gyroscope_random_walk: not observable in this record"),
        "{yaml}"
    );
    assert!(yaml.contains("update_rate: 200.0"), "{yaml}");
    // The estimator beats plain integration of a biased gyro.
    let (g, e) = (
        j["gyro_integration_pitch_rmse_deg"].as_f64().unwrap(),
        j["estimator_pitch_rmse_deg"].as_f64().unwrap(),
    );
    assert!(e < g, "estimator {e}° vs gyro integration {g}°");
    assert!(
        j["diagnosis"].as_array().unwrap().is_empty(),
        "{}",
        j["diagnosis"]
    );
    // The same motion seen as a marker export: the default marker model through the
    // default (tilted) camera, in mm, marker 2 occluded now and then, on the reference clock.
    let config = quadstate_config::Config::load(Path::new("config/sim.toml")).unwrap();
    let model = quadstate_proc_mocap::marker_model(&config);
    let calib = quadstate_proc_mocap::calibration(&config);
    let mut export = String::from("frame,time");
    for i in 0..model.len() {
        export += &format!(",m{i}x,m{i}y,m{i}z");
    }
    export.push('\n');
    let mut cols = Vec::new();
    for i in 0..model.len() {
        cols.push(format!("[{}, {}, {}]", 2 + 3 * i, 3 + 3 * i, 4 + 3 * i));
    }
    for k in 0..m {
        let t = k as f64 / ref_hz;
        let q = q_at(t);
        export += &format!("{},{:.6}", k + 1, tr[k]);
        for (i, mk) in model.iter().enumerate() {
            if i == 2 && k % 7 == 0 {
                export += ",,,";
                continue;
            }
            let c = calib.to_camera(&(q * mk + Vector3::new(0.0, 0.0, 0.3))) * 1e3;
            export += &format!(",{:.4},{:.4},{:.4}", c.x, c.y, c.z);
        }
        export.push('\n');
    }
    let (ex, map) = (d.join("export.csv"), d.join("columns.toml"));
    std::fs::write(&ex, export).unwrap();
    std::fs::write(
        &map,
        format!(
            "delimiter = \",\"\nheader_lines = 1\nframe_column = 0\ntime_column = 1\nrate_hz = {ref_hz}\nunits_per_m = 1000.0\nmarkers = [{}]\n",
            cols.join(", ")
        ),
    )
    .unwrap();
    let out2 = d.join("report-markers");
    let (o, metrics) = assess(
        &[
            "--imu",
            imu.to_str().unwrap(),
            "--markers",
            ex.to_str().unwrap(),
            "--columns",
            map.to_str().unwrap(),
            "--config",
            "config/sim.toml",
        ],
        &out2,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let k = metrics.unwrap();
    let off_m = k["time_offset_s"].as_f64().unwrap();
    assert!(
        (off_m - expected).abs() < 1e-3,
        "markers: offset {off_m} vs {expected}"
    );
    assert!(
        (k["misalignment_deg"].as_f64().unwrap() - 3.0).abs() < 0.1,
        "{}",
        k["misalignment_deg"]
    );
    std::fs::write(
        std::env::temp_dir().join("qs-assess-synthetic-markers-metrics.json"),
        serde_json::to_string_pretty(&k).unwrap(),
    )
    .unwrap();
    std::fs::write(
        std::env::temp_dir().join("qs-assess-synthetic-metrics.json"),
        serde_json::to_string_pretty(&j).unwrap(),
    )
    .unwrap();
    let _ = std::fs::remove_dir_all(&d);
}

/// A fault of the IMU's readings: what it does to each (gyro, accelerometer) vector.
type Fault = fn(Vector3<f64>) -> Vector3<f64>;

#[test]
fn every_fault_class_injected_into_a_broad_trial_is_diagnosed_by_name() {
    let d = dir("faults");
    let trial = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
    let t = quadstate_assess::broad::read(&trial).unwrap();
    let deg = 180.0 / std::f64::consts::PI;
    let cases: [(&str, Fault, Fault, &[&str]); 8] = [
        ("none", |v| v, |v| v, &[]),
        (
            "z inverted",
            |v| Vector3::new(v.x, v.y, -v.z),
            |v| Vector3::new(v.x, v.y, -v.z),
            &["axis_inverted_z"],
        ),
        (
            "x and y swapped",
            |v| Vector3::new(v.y, v.x, v.z),
            |v| Vector3::new(v.y, v.x, v.z),
            &["axes_swapped_xy"],
        ),
        (
            "axes permuted",
            |v| Vector3::new(v.y, v.z, v.x),
            |v| Vector3::new(v.y, v.z, v.x),
            &["axes_permuted"],
        ),
        (
            "°/s read as rad/s",
            |v| v * (180.0 / std::f64::consts::PI),
            |v| v,
            &["deg_read_as_rad"],
        ),
        (
            "rad/s read as °/s",
            |v| v * (std::f64::consts::PI / 180.0),
            |v| v,
            &["rad_read_as_deg"],
        ),
        (
            "2.67× on all axes",
            |v| v * 2.67,
            |v| v,
            &["scale_all_axes"],
        ),
        (
            "y reads 1.3×",
            |v| Vector3::new(v.x, 1.3 * v.y, v.z),
            |v| v,
            &["scale_y"],
        ),
    ];
    let mut table = String::new();
    for (name, gyro_fault, accel_fault, expected) in cases {
        let gyro: Vec<_> = t.gyro_radps.iter().map(|w| gyro_fault(*w)).collect();
        let accel: Vec<_> = t.accel_mps2.iter().map(|f| accel_fault(*f)).collect();
        let (imu, mocap) = (d.join("imu.csv"), d.join("mocap.csv"));
        write_imu(&imu, &t.t_s, &gyro, &accel).unwrap();
        write_mocap(&mocap, &t.t_s, &t.reference, &t.ref_pos_m).unwrap();
        let j = assess_pair(&imu, &mocap, &d.join("out"), name);
        let codes: Vec<String> = j["diagnosis"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap().to_string())
            .collect();
        let row = format!(
            "{name:<20} → {codes:?}: {}\n    scales {} misalignment {:.3}°\n",
            j["diagnosis_text"],
            j["rate_scale"],
            j["misalignment_deg"].as_f64().unwrap()
        );
        eprint!("{row}");
        table += &row;
        assert_eq!(codes, expected, "{name}: {}", j["diagnosis_text"]);
        if name == "none" {
            // The trial's 40 s rest: the gyro's white noise (the part's ≈1e-4 rad/s/√Hz) with
            // an interval, the long-τ terms not observable in so short a rest.
            for axis in ["gyro_x", "gyro_y", "gyro_z"] {
                let w = &j["allan"][axis]["white_noise_density_rthz"];
                let v = w["value"].as_f64().unwrap();
                assert!((0.8e-4..2e-4).contains(&v), "{axis}: {w}");
                assert!(w["ci95"][0].as_f64().unwrap() < v && v < w["ci95"][1].as_f64().unwrap());
                assert_eq!(j["allan"][axis]["rate_random_walk"]["observable"], false);
                assert_eq!(j["allan"][axis]["bias_instability"]["observable"], false);
            }
        }
        // Corrected, the axes' mounting is what it was without the fault (0.22°: under 1°;
        // one axis's scale error bends the rotation fit, under 2°), and a scale fault's size
        // comes back within 3 %.
        let bound = if name.starts_with("y reads") {
            2.0
        } else {
            1.0
        };
        assert!(j["misalignment_deg"].as_f64().unwrap() < bound, "{name}");
        if name == "2.67× on all axes" || name.contains("read as") {
            let k = match name {
                "2.67× on all axes" => 2.67,
                "°/s read as rad/s" => deg,
                _ => 1.0 / deg,
            };
            for axis in ["x", "y", "z"] {
                let v = j["rate_scale"][axis]["value"].as_f64().unwrap();
                assert!((v / k - 1.0).abs() < 0.03, "{name} {axis}: {v}");
            }
        }
    }
    eprintln!("{table}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn the_report_renders_every_plot_and_a_scale_error_is_diagnosed() {
    let d = dir("report");
    let trial = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
    // A trial read with a wrong gyro scale: an IMU log 2.67× too large, against its reference.
    let t = quadstate_assess::broad::read(&trial).unwrap();
    let gyro: Vec<Vector3<f64>> = t.gyro_radps.iter().map(|w| w * 2.67).collect();
    let (imu, mocap) = (d.join("imu.csv"), d.join("mocap.csv"));
    write_imu(&imu, &t.t_s, &gyro, &t.accel_mps2).unwrap();
    write_mocap(&mocap, &t.t_s, &t.reference, &t.ref_pos_m).unwrap();
    let out = d.join("report");
    let (o, metrics) = assess(
        &[
            "--imu",
            imu.to_str().unwrap(),
            "--mocap",
            mocap.to_str().unwrap(),
            "--lowpass-hz",
            "20",
        ],
        &out,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j = metrics.unwrap();
    assert_eq!(j["diagnosis"], serde_json::json!(["scale_all_axes"]));
    let text = j["diagnosis_text"].to_string();
    assert!(text.contains("scale ×2.67 on all axes"), "{text}");
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    // The summary comes first, and the page speaks of the data only.
    let summary = html.find("<h2>Summary</h2>").expect("a summary");
    assert!(summary < html.find("<h2>Alignment</h2>").unwrap());
    assert!(
        !html.to_lowercase().contains("thesis"),
        "history words in the page"
    );
    for png in [
        "roll.png",
        "pitch.png",
        "yaw.png",
        "attitude_error.png",
        "gyro_attitude_error.png",
        "rate_x.png",
        "rate_y.png",
        "rate_z.png",
        "xcorr.png",
        "pitch_ratio.png",
        "trajectory.png",
        "allan_gyro.png",
        "allan_accel.png",
    ] {
        assert!(
            html.contains(&format!("src=\"{png}\"")),
            "{png} not in the page"
        );
        let img = image::open(out.join(png)).unwrap().to_rgb8();
        let ink = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(ink > 5_000, "{png} looks blank");
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn malformed_inputs_name_the_file_the_line_and_the_problem() {
    let d = dir("bad");
    let good_imu =
        "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0.0,0,0,0,0,0,9.8\n0.01,0,0,0,0,0,9.8\n";
    let mocap = d.join("mocap.csv");
    std::fs::write(&mocap, "t_s,qw,qx,qy,qz,px,py,pz\n0.0,1,0,0,0,0,0,0\n").unwrap();
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "missing.csv",
            "t_s,gyr_x,gyr_y,acc_x\n0,0,0,0\n".into(),
            ":1: column 4 should be \"gyr_z\"",
        ),
        (
            "backwards.csv",
            format!("{good_imu}0.005,0,0,0,0,0,9.8\n"),
            ":4: time 0.005 does not increase",
        ),
        (
            "nan.csv",
            format!("{good_imu}0.02,NaN,0,0,0,0,9.8\n0.03,NaN,0,0,0,0,9.8\n"),
            ":4: column \"gyr_x\" is not finite",
        ),
        ("empty.csv", String::new(), ":0: empty file"),
        (
            "text.csv",
            format!("{good_imu}0.02,zero,0,0,0,0,9.8\n"),
            ":4: column \"gyr_x\": \"zero\" is not a number",
        ),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let (o, _) = assess(
            &[
                "--imu",
                p.to_str().unwrap(),
                "--mocap",
                mocap.to_str().unwrap(),
            ],
            &d.join("out"),
        );
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{name}: {e}");
        assert!(
            e.contains(p.to_str().unwrap()) && e.contains(needle),
            "{name}: {needle:?} not in {e}"
        );
    }
    // A truncated gzip of a BROAD trial.
    let trial = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
    let bytes = std::fs::read(trial).unwrap();
    let gz = d.join("cut.csv.gz");
    std::fs::write(&gz, &bytes[..bytes.len() / 2]).unwrap();
    let (o, _) = assess(&["--input", gz.to_str().unwrap()], &d.join("out"));
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("cut.csv.gz:") && e.contains("truncated or corrupt"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// `quadstate sim ARGS --out LOG` on the shipped config/sim.toml (it must succeed).
fn sim_log(args: &[&str], log: &Path) {
    let sim = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg("sim")
        .args(args)
        .arg("--config")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml"))
        .arg("--out")
        .arg(log)
        .output()
        .unwrap();
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
}

#[test]
fn the_filter_noise_shipped_is_what_assess_reads_from_a_simulated_bench_recording() {
    // config/sim.toml's filter noise densities come from `quadstate assess --static` of
    // `quadstate sim --scenario bench-10min --seed 1 --out LOG` (docs/results.md, "The
    // filter's noise from a bench recording"): a change of the IMU model, or of the shipped
    // values, that leaves what a bench recording shows fails here. Two minutes of the same
    // recording stand in for the ten, so the check is as wide as their 95 % intervals (about
    // ±4 %): it guards the values, it cannot tell them from others that close.
    let d = dir("bench");
    let log = d.join("bench.log");
    sim_log(
        &[
            "--scenario",
            "bench-10min",
            "--seed",
            "1",
            "--duration",
            "120",
        ],
        &log,
    );
    let out = d.join("noise");
    let (o, metrics) = assess(&["--static", log.to_str().unwrap()], &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let metrics = metrics.unwrap();
    let fragment: toml::Value =
        toml::from_str(&std::fs::read_to_string(out.join("noise.toml")).unwrap()).unwrap();
    let shipped = quadstate_config::Config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml"),
    )
    .unwrap()
    .estimator
    .filter;
    for (key, axes, shipped) in [
        (
            "gyro_noise_radps_rthz",
            ["gyro_x", "gyro_y", "gyro_z"],
            shipped.gyro_noise_radps_rthz,
        ),
        (
            "accel_noise_mps2_rthz",
            ["accel_x", "accel_y", "accel_z"],
            shipped.accel_noise_mps2_rthz,
        ),
    ] {
        // The fragment's value is the worst axis's; the shipped one lies in its interval.
        let read = fragment["estimator"]["filter"][key].as_float().unwrap();
        let worst = axes
            .iter()
            .map(|a| &metrics["allan"][a]["white_noise_density_rthz"])
            .max_by(|a, b| {
                a["value"]
                    .as_f64()
                    .unwrap()
                    .total_cmp(&b["value"].as_f64().unwrap())
            })
            .unwrap();
        assert!(
            (worst["value"].as_f64().unwrap() - read).abs() <= 1e-3 * read,
            "{key}"
        );
        let (lo, hi) = (
            worst["ci95"][0].as_f64().unwrap(),
            worst["ci95"][1].as_f64().unwrap(),
        );
        assert!(
            lo <= shipped && shipped <= hi,
            "{key}: shipped {shipped}, a bench recording reads {read} (95 %: {lo} to {hi})"
        );
    }
    // The gyro's bias walk needs a longer record: said, not guessed.
    let text = std::fs::read_to_string(out.join("noise.toml")).unwrap();
    assert!(
        text.contains("# gyro_bias_walk_radps2_rthz: rate random walk not observable"),
        "{text}"
    );
    // A record that moves is refused: its Allan deviation would read the motion as noise.
    let moving = d.join("moving.log");
    sim_log(
        &["--scenario", "bound-60s", "--seed", "1", "--duration", "6"],
        &moving,
    );
    let (o, _) = assess(&["--static", moving.to_str().unwrap()], &d.join("moving"));
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not at rest"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
