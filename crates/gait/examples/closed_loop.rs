use quadstate_gait::controller::*;
use quadstate_sim::{LegInput, Plant, PlantParams};
fn main() {
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let mut gp = GaitParams::default();
    if args.len() >= 6 {
        gp.thrust_nominal_m = args[4];
        gp.torque_limit_nm = args[5];
    }
    let verbose = std::env::var("V").is_ok();
    let (mut n, mut sv, mut sp, mut fell) = (0.0, 0.0, 0.0, -1.0);
    if args.len() >= 4 {
        gp.pitch_thrust_gain_m_per_rad = args[0];
        gp.pitch_kd_nms_per_rad = args[1];
        gp.speed_gain_s = args[2];
        gp.height_gain = args[3];
    }
    let pp = PlantParams::default();
    let mut plant = Plant::standing(pp, 1);
    let mut c = Controller::new(gp, pp.leg_free_length_m);
    for k in 0..60000 {
        let t = plant.truth();
        let fb = BodyFeedback {
            pitch_rad: t.pitch_rad,
            pitch_rate_radps: t.gyro_body_radps.y,
            vel_x_mps: t.vel_world_mps.x,
            height_m: t.pos_world_m.z,
            vel_z_mps: t.vel_world_mps.z,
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
        if k > 5000 {
            n += 1.0;
            sv += (t.vel_world_mps.x - gp.forward_speed_mps).powi(2);
            sp += t.pitch_rad.powi(2);
        }
        if verbose && k % 100 == 0 {
            println!(
                "t={:.1} mode={:?} x={:.2} z={:.3} th={:.1}° vx={:.2} c={:?} strides={} fallen={}",
                t.t_s,
                c.mode(),
                t.pos_world_m.x,
                t.pos_world_m.z,
                t.pitch_rad.to_degrees(),
                t.vel_world_mps.x,
                t.contact,
                c.strides,
                t.fallen
            );
        }
        if t.fallen {
            fell = t.t_s;
            break;
        }
    }
    println!(
        "{:?} fell={fell:.1} v_rms_err={:.3} pitch_rms_deg={:.2} strides={}",
        args,
        (sv / n).sqrt(),
        (sp / n).sqrt().to_degrees(),
        c.strides
    );
}
