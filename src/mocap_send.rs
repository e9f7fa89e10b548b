//! `quadstate mocap-send --to ADDR`: the test sender of the motion-capture UDP stream (packet
//! format v2): frames of a body standing still with a slow pitch sway, seen through the
//! configuration's camera calibration, at `--rate`; with seeded loss, reordering and
//! malformed packets to inject. Prints what it sent.

use std::net::UdpSocket;
use std::path::PathBuf;

use rand::{Rng, SeedableRng};

#[derive(clap::Args, Debug, Clone)]
pub struct MocapSendArgs {
    /// Where the receiver listens (`mocap.udp_bind` of its configuration).
    #[arg(long)]
    to: String,
    /// Configuration (marker model and calibration).
    #[arg(long, default_value = "config/robot.toml")]
    config: PathBuf,
    #[arg(long, default_value_t = 480.0)]
    rate: f64,
    /// Seconds to send (0: until killed).
    #[arg(long, default_value_t = 0.0)]
    duration: f64,
    /// Probability that a frame is not sent.
    #[arg(long, default_value_t = 0.0)]
    lose: f64,
    /// Probability that a frame is held back and sent after the next one.
    #[arg(long, default_value_t = 0.0)]
    reorder: f64,
    /// Probability that a malformed packet (truncated, bad magic, bad version, NaN) is sent
    /// before a frame.
    #[arg(long, default_value_t = 0.0)]
    malformed: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The local address to send from (a second sender on another loopback address, say).
    #[arg(long, default_value = "0.0.0.0:0")]
    from: String,
    /// The rigid body id the packets carry (default: `mocap.rigid_body_id` of the config).
    #[arg(long)]
    rigid_body: Option<u32>,
    /// Where the body stands, world frame, m: "x,y,z".
    #[arg(long, default_value = "0,0,0.33")]
    pos_world_m: String,
}

pub fn run(a: &MocapSendArgs) -> i32 {
    match send(a) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("quadstate mocap-send: {e:#}");
            2
        }
    }
}

fn send(a: &MocapSendArgs) -> anyhow::Result<()> {
    let config = quadstate_config::Config::load(&a.config).map_err(|e| anyhow::anyhow!("{e}"))?;
    anyhow::ensure!(a.rate > 0.0, "--rate must be positive");
    let pos: Vec<f64> = a
        .pos_world_m
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("--pos-world-m {:?}: {e}", a.pos_world_m))?;
    anyhow::ensure!(pos.len() == 3, "--pos-world-m needs x,y,z");
    let socket = UdpSocket::bind(&a.from)?;
    socket.connect(&a.to)?;
    let mut sender = quadstate_proc_mocap::TestSender::new(&config);
    sender.pos_world_m = nalgebra::Vector3::new(pos[0], pos[1], pos[2]);
    if let Some(id) = a.rigid_body {
        sender.rigid_body = id;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let period_ns = (1e9 / a.rate) as u64;
    let start = quadstate_rt::monotonic_now_ns();
    let mut periodic = quadstate_rt::Periodic::new(start, period_ns);
    let clock = quadstate_rt::MonotonicClock;
    let (mut sent, mut lost, mut reordered, mut malformed) = (0u64, 0u64, 0u64, 0u64);
    let mut held: Option<Vec<u8>> = None;
    loop {
        let t = periodic.wait(&clock);
        let t_s = (t - start) as f64 * 1e-9;
        if a.duration > 0.0 && t_s >= a.duration {
            break;
        }
        let packet = sender.next_packet(t_s, t).encode();
        if rng.gen_bool(a.malformed.clamp(0.0, 1.0)) {
            let mut bad = packet.clone();
            match rng.gen_range(0..4) {
                0 => bad.truncate(bad.len() - 3),
                1 => bad[0] = b'X',
                2 => bad[4] = 9,
                _ => bad[36..40].copy_from_slice(&f32::NAN.to_le_bytes()),
            }
            let _ = socket.send(&bad);
            malformed += 1;
        }
        if rng.gen_bool(a.lose.clamp(0.0, 1.0)) {
            lost += 1;
            continue;
        }
        if held.is_none() && rng.gen_bool(a.reorder.clamp(0.0, 1.0)) {
            held = Some(packet);
            reordered += 1;
            continue;
        }
        let _ = socket.send(&packet);
        sent += 1;
        if let Some(h) = held.take() {
            let _ = socket.send(&h);
            sent += 1;
        }
    }
    println!("sent {sent} frames, lost {lost}, reordered {reordered}, malformed {malformed}");
    Ok(())
}
