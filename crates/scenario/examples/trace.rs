//! Prints truth against estimate every 100 ms of a scenario (diagnostics).
fn main() {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "bound-60s".into());
    let secs: f64 = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let sc = quadstate_scenario::Scenario::from_name(&name).expect("scenario");
    let base =
        quadstate_config::Config::load(std::path::Path::new("config/sim.toml")).expect("config");
    let mut cfg = sc.configure(&base);
    if let Some(seed) = std::env::args().nth(3).and_then(|s| s.parse().ok()) {
        cfg.scenario.seed = seed;
    }
    let mut k = 0u64;
    quadstate_scenario::run(sc, &cfg, secs, |s| {
        k += 1;
        if k % 100 == 0 {
            if let Some(e) = s.estimate {
                println!("t={:.1} fallen {} z {:.3}/{:.3} vz {:+.2}/{:+.2} vx {:+.2}/{:+.2} flags {:#x} rej {} resets {} mocap {}",
                    k as f64 / 1000.0, s.truth.fallen, s.truth.pos_world_m[2], e.pos_world_m[2], s.truth.vel_world_mps[2], e.vel_world_mps[2],
                    s.truth.vel_world_mps[0], e.vel_world_mps[0], e.flags, e.rejected, e.resets, s.mocap.is_some());
            }
        }
    });
}
