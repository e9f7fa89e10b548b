//! Robustness sweep of the bounding controller on the plant: truth feedback with noise and one
//! cycle of delay (as from the estimator), several seeds, 60 s each. Prints falls per gain set.
//! `cargo run --release -p quadstate-gait --example closed_loop -- [kt kd kv kh kp]`
use quadstate_gait::controller::*;
use quadstate_sim::{LegInput, Plant, PlantParams};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

fn run(gp: GaitParams, seed: u64, seconds: f64) -> (Option<f64>, f64, f64, u64) {
    let pp = PlantParams::default();
    let mut plant = Plant::standing(pp, seed);
    let mut c = Controller::new(gp, pp.leg_free_length_m);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = |s: f64| Normal::new(0.0, s).unwrap();
    let level: f64 = std::env::var("NOISE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1.0);
    let (np, nr, nv, nz) = (
        n(0.0005 * level),
        n(0.01 * level),
        n(0.01 * level),
        n(0.0005 * level),
    );
    let delay: usize = std::env::var("DELAY")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let mut history: std::collections::VecDeque<quadstate_sim::plant::Truth> =
        std::collections::VecDeque::new();
    let mut prev = plant.truth();
    let (mut apex_sum, mut apex_n, mut prev_vz) = (0.0f64, 0.0f64, 0.0f64);
    // The controller's measure: the highest CoM of each stride (back-pair touchdown to the next).
    let (mut td_max, mut td_sum, mut td_sq, mut td_n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut was_contact = [true, true];
    let (mut k_n, mut sv) = (0.0, 0.0);
    for k in 0..(seconds * 1000.0) as usize {
        let t = plant.truth();
        if std::env::var("NOSTOP").is_err() && (t.fallen || t.pitch_rad.abs() > 0.6) {
            return (Some(t.t_s), 0.0, 0.0, c.strides);
        }
        history.push_back(t);
        if history.len() > delay + 1 {
            history.pop_front();
        }
        let d = history.front().unwrap_or(&prev); // `delay` cycles old, like an estimate
        let fb = BodyFeedback {
            pitch_rad: d.pitch_rad + np.sample(&mut rng),
            pitch_rate_radps: d.gyro_body_radps.y + nr.sample(&mut rng),
            vel_x_mps: d.vel_world_mps.x + nv.sample(&mut rng),
            height_m: d.pos_world_m.z + nz.sample(&mut rng),
            vel_z_mps: d.vel_world_mps.z + nv.sample(&mut rng),
        };
        let legs = [0, 1].map(|i| LegReading {
            contact: t.contact[i],
            angle_body_rad: t.leg_angle_body_rad[i],
            angle_rate_body_radps: t.leg_angle_rate_body_radps[i],
            length_m: t.leg_length_m[i],
            length_rate_mps: t.leg_length_rate_mps[i],
        });
        let out = c.step(t.t_s, Some(&fb), &legs);
        plant.set_input(out.map(|o| LegInput {
            hip_torque_nm: o.hip_torque_nm,
            angle_target_body_rad: o.angle_target_body_rad,
            rest_length_offset_m: o.rest_length_offset_m,
        }));
        plant.advance(0.001);
        if std::env::var("TRACE").is_ok() && k % 20 == 0 {
            println!("tgt={:.3} t={:.2} z={:.3} th={:+.1}° w={:+.2} vx={:+.2} vz={:+.2} c={}{} thr={:.3}/{:.3} tau={:+.1}/{:+.1} ang={:+.2}/{:+.2}", c.hip_apex_target_m(), t.t_s, t.pos_world_m.z, t.pitch_rad.to_degrees(), t.gyro_body_radps.y, t.vel_world_mps.x, t.vel_world_mps.z, t.contact[0] as u8, t.contact[1] as u8, out[0].rest_length_offset_m, out[1].rest_length_offset_m, out[0].hip_torque_nm, out[1].hip_torque_nm, t.leg_angle_body_rad[0], t.leg_angle_body_rad[1]);
        }
        prev = t;
        if k > 5000 {
            k_n += 1.0;
            sv += t.vel_world_mps.x;
            td_max = td_max.max(t.pos_world_m.z);
            if t.contact[0] && !was_contact[0] {
                if std::env::var("TDSEQ").is_ok() && k > 30000 && k < 34000 {
                    let pair = if t.contact[0] && !was_contact[0] {
                        0
                    } else {
                        1
                    };
                    println!("t {:.3} td pair {pair} apex before {:.3}", t.t_s, td_max);
                }
                if td_max > 0.0 {
                    td_sum += td_max;
                    td_sq += td_max * td_max;
                    td_n += 1.0;
                }
                td_max = 0.0;
            }
            if prev_vz > 0.0 && t.vel_world_mps.z <= 0.0 && !t.contact[0] && !t.contact[1] {
                apex_sum += t.pos_world_m.z;
                apex_n += 1.0;
            }
        }
        prev_vz = t.vel_world_mps.z;
        was_contact = t.contact;
    }
    if std::env::var("TD").is_ok() {
        let m = td_sum / td_n.max(1.0);
        println!(
            "seed {seed}: per-stride apex mean {m:.3} sd {:.3} n {td_n} speed {:.2}",
            (td_sq / td_n.max(1.0) - m * m).max(0.0).sqrt(),
            sv / k_n
        );
    }
    (None, sv / k_n, apex_sum / apex_n.max(1.0), c.strides)
}

fn main() {
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let mut base = GaitParams::default();
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(h) = env("HOP") {
        base.hop_height_m = h;
    }
    if let Some(v) = env("KV") {
        base.speed_gain_s = v;
    }
    if let Some(v) = env("KI") {
        base.speed_integral_gain = v;
    }
    if let Some(v) = env("KVT") {
        base.speed_torque_gain_nms_per_m = v;
    }
    if let Some(v) = env("KH") {
        base.height_gain = v;
    }
    if let Some(v) = env("RETRACT") {
        base.retract_m = v;
    }
    if let Some(v) = env("VDES") {
        base.forward_speed_mps = v;
    }
    let sets: Vec<GaitParams> = if std::env::var("AKP").is_ok() {
        let g = |k: &str| std::env::var(k).ok().and_then(|v| v.parse().ok());
        vec![GaitParams {
            attitude_kd_nms_per_rad: g("AKD").unwrap_or(0.0),
            torque_limit_nm: g("LIM").unwrap_or(40.0),
            speed_gain_s: g("KV").unwrap_or(base.speed_gain_s),
            hop_height_m: g("HOP").unwrap_or(base.hop_height_m),
            attitude_kp_nm_per_rad: g("AKP").unwrap_or(base.attitude_kp_nm_per_rad),
            foot_offset_max_m: g("FMAX").unwrap_or(base.foot_offset_max_m),
            ..base
        }]
    } else if args.len() >= 5 {
        vec![GaitParams {
            pitch_thrust_gain_m_per_rad: args[0],
            pitch_kd_nms_per_rad: args[1],
            speed_gain_s: args[2],
            height_gain: args[3],
            pitch_kp_nm_per_rad: args[4],
            ..base
        }]
    } else if std::env::var("SWEEP").is_ok() {
        let mut v = Vec::new();
        for brake in [0.0, 0.01, 0.02, 0.04] {
            for band in [0.0, 0.02] {
                for kh in [0.05, 0.1, 0.3] {
                    v.push(GaitParams {
                        brake_m: brake,
                        brake_band_m: band,
                        height_gain: kh,
                        ..base
                    });
                }
            }
        }
        v
    } else {
        vec![base]
    };
    for gp in sets {
        let mut falls = 0;
        let mut first_fall = f64::INFINITY;
        let (mut v, mut p, mut s, mut ok) = (0.0, 0.0, 0, 0.0);
        for seed in std::env::var("SEED0")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1)
            ..=std::env::var("SEEDS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(6)
        {
            let (fell, speed, pitch, strides) = run(gp, seed, 60.0);
            if let Some(t) = fell {
                falls += 1;
                first_fall = first_fall.min(t);
            } else {
                v += speed;
                p += pitch;
                ok += 1.0;
            }
            s += strides;
        }
        let (v, p) = (v / f64::max(ok, 1.0), p / f64::max(ok, 1.0));
        println!(
            "brake {} band {} kvt {} fmax {} lead {} tau {} kt {} kd {} kv {} kh {} kp {} hop {} | falls {falls} first {first_fall:.1}s | mean speed {v:.2} apex {p:.3} m strides {s}",
            gp.brake_m, gp.brake_band_m, gp.speed_torque_gain_nms_per_m, gp.foot_offset_max_m, gp.apex_lead_m, gp.pitch_mean_tau_s, gp.pitch_thrust_gain_m_per_rad, gp.pitch_kd_nms_per_rad, gp.speed_gain_s, gp.height_gain, gp.pitch_kp_nm_per_rad, gp.hop_height_m
        );
    }
}
