use quadstate_sim::{Plant, PlantParams};
fn main() {
    let _p = PlantParams {
        leg_damping_nspm: 0.0,
        ..PlantParams::default()
    };
    let mut plant = Plant::in_flight(PlantParams::default(), 1, 0.40, 0.0, 0.0, 0.0);
    for k in 0..8000 {
        plant.advance(0.001);
        let t = plant.truth();
        if k % 5 == 0 || true {
            println!(
                "{k} z={:.4} th={:.4} vz={:.3} c={:?} E={:.4} L={:?} ang={:?}",
                t.pos_world_m.z,
                t.pitch_rad,
                t.vel_world_mps.z,
                t.contact,
                plant.energy_j(),
                t.leg_length_m,
                t.leg_angle_body_rad
            );
        }
    }
}
