//! `quadstate`: the CLI and the multi-call process binary.
//!
//! - `quadstate` (no arguments) = `quadstate up --config config/sim.toml`.
//! - `quadstate up [--config FILE] [--duration SECS] [--summary FILE.json]` launches the
//!   process set, supervises it, prints a status line per second and a summary at the end.
//! - `quadstate assess --input TRIAL | --imu F --mocap F --out DIR`: the IMU assessment.
//! - `quadstate bench [--quick] [--json FILE] [--out DIR]`: latency and cost benchmarks.
//! - `quadstate install --prefix DIR`: binaries, robot configuration and systemd units.
//! - `quadstate mocap-send --to ADDR`: a test motion-capture UDP stream.
//! - `quadstate schema --python FILE | --json`: the bus's definitions for other languages.
//! - `quadstate <role> --config FILE` runs one process (`sim`, `imu`, `mocap`, `estimator`,
//!   `gait`); started as `quadstate-<role>` (argv[0]) it runs that role too, which is how `up`
//!   spawns them so `ps`/`pgrep` show the roles by name.
//!
//! Exit codes (every process): 0 clean stop, 2 bad config or arguments, 3 bus set-up failed,
//! 4 hardware did not answer, 70 deadline contract broken; `up` exits 1 when a child died.

mod assess;
mod bench;
mod install;
mod mocap_net;
mod mocap_send;
mod offline;
mod replay;
mod schema;
mod top;
mod up;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use quadstate_messages::Role;
use quadstate_rt::{exit_code, ExitError, Shutdown};

#[derive(Parser, Debug)]
#[command(
    name = "quadstate",
    version,
    about = "State estimation for a legged robot"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Launch and supervise the process set.
    Up(up::UpArgs),
    /// Run the estimator offline on recorded data (a BROAD trial CSV, gzip or plain) and
    /// score it.
    Estimate(EstimateArgs),
    /// Run the simulated robot process; with `--scenario`, run a named scenario offline (no
    /// processes: plant, sensors, estimator and gait controller on simulated time).
    Sim(SimArgs),
    /// Assess an IMU against motion capture: time offset, drift, frame alignment, errors,
    /// ratio, diagnosis, Allan deviation and noise settings, an HTML report.
    Assess(assess::AssessArgs),
    /// Latency and cost benchmarks: bus hops against raw iceoryx2, UDP and Unix sockets; the
    /// estimator's cycle by part; the real process set end to end.
    Bench(bench::BenchArgs),
    /// Install the binaries, the robot configuration and the systemd units under a root.
    Install(install::InstallArgs),
    /// Send a test motion-capture UDP stream (packet format v2).
    MocapSend(mocap_send::MocapSendArgs),
    /// The network side of motion-capture source `relay` (no bus: run it as its own user).
    MocapNet(mocap_net::MocapNetArgs),
    /// The bus's samples, topics and namespace rules for other languages: `--python FILE`
    /// writes the Python package's definitions, `--json` prints the Rust layout.
    Schema(schema::SchemaArgs),
    /// Republish a recording's sensor topics (imu, mocap, legs) on the bus at their
    /// recorded timing, for live processes to run on.
    Replay(replay::ReplayArgs),
    /// Watch a running namespace: per topic rate, publishers/subscribers and latency, per
    /// role its health; refreshed each second (`--once --json` for scripts).
    Top(top::TopArgs),
    /// Run the IMU reader process.
    Imu(RoleArgs),
    /// Run the motion-capture receiver process.
    Mocap(RoleArgs),
    /// Run the estimator process.
    Estimator(RoleArgs),
    /// Run the gait controller process.
    Gait(RoleArgs),
    /// Run the recorder: every topic of the namespace to MCAP files (`record.dir`, or
    /// `--out DIR`).
    Record(RecordArgs),
    /// Run the live view: a Foxglove WebSocket server (`view.listen`) streaming every topic.
    View(RoleArgs),
    /// Run the Zenoh bridge: `bridge.out_topics` out to Zenoh, motion capture in
    /// (`bridge.mocap_in`); hands over to the `quadstate-bridge` binary beside this one
    /// (`cargo build --release -p quadstate-proc-bridge`).
    Bridge(RoleArgs),
}

#[derive(clap::Args, Debug, Clone)]
struct RecordArgs {
    /// Configuration file.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Directory of the files (default: the config's `record.dir`).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args, Debug, Clone)]
struct EstimateArgs {
    /// Recorded data: a recording of `quadstate record` (`.mcap`, replayed in the live
    /// order and compared estimate by estimate), a log of `quadstate sim --out`, or a BROAD
    /// trial (`shared/data/broad/*.csv.gz`).
    #[arg(long)]
    input: PathBuf,
    /// Configuration (the estimator's settings) for logs (default `config/sim.toml`); a
    /// recording (`.mcap`) brings its own, which this replaces.
    #[arg(long)]
    config: Option<PathBuf>,
    /// BROAD: also use the magnetometer for heading (9D).
    #[arg(long)]
    mag: bool,
    /// Also run the offline RTS smoother and score it beside the one pass (scenario logs and
    /// BROAD trials).
    #[arg(long)]
    smooth: bool,
    /// Write the estimate (t_s, qw, qx, qy, qz) as CSV here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the metrics as JSON here.
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Write an HTML report with plots here (recordings and scenario logs): estimate and
    /// reference per axis, errors with ±3σ, NEES, innovations, resets and gated updates.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(clap::Args, Debug, Clone)]
struct SimArgs {
    /// Configuration file.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Run this scenario offline: rest-10min, bound-60s, bound-60s-no-mocap,
    /// bound-60s-mocap-dropouts, four-strides-fall, bound-60s-real, bound-60s-real-no-mocap,
    /// bound-60s-slip, treadmill-60s, pronk-60s, bench-10min.
    #[arg(long)]
    scenario: Option<String>,
    /// Seed of the scenario (default: the config's scenario.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Seconds to run (default: the scenario's own length).
    #[arg(long)]
    duration: Option<f64>,
    /// With `--scenario`: an effect of a robot that is not the filter's model, on top of
    /// the scenario (repeatable): imu-warm-up, gyro-g-sensitivity, imu-nonlinearity,
    /// mocap-latency-jitter, mocap-calibration-error, leg-sensors, contact-detection,
    /// foot-slip, uneven-ground.
    #[arg(long)]
    effect: Vec<String>,
    /// With `--scenario`: what the gait controller acts on, the estimate (the default, as on
    /// the robot) or the truth (the estimator runs and is scored, out of the loop): tells the
    /// controller's own falls from those the estimate causes.
    #[arg(long, value_enum)]
    controller_feedback: Option<ControllerFeedbackArg>,
    /// Write the run's metrics as JSON here.
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Write every sample of the run (sensor streams, estimates and truth): `RUN.mcap` in
    /// the recording format (what `estimate` replays bit for bit, what Foxglove opens), any
    /// other name as the CSV log.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write an HTML report with plots of the run against its truth here.
    #[arg(long)]
    report: Option<PathBuf>,
}

/// `sim --controller-feedback`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum ControllerFeedbackArg {
    Estimate,
    Truth,
}

#[derive(clap::Args, Debug, Clone)]
struct RoleArgs {
    /// Configuration file.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
}

fn run_role(role: Role, args: &RoleArgs) -> i32 {
    if role == Role::Bridge {
        return exec_bridge(args);
    }
    run_role_with(role, args, None)
}

/// `quadstate bridge` (or `quadstate-bridge` linked to this binary by an older install):
/// becomes the bridge's own binary, which holds Zenoh so that this one does not.
fn exec_bridge(args: &RoleArgs) -> i32 {
    use std::os::unix::process::CommandExt;
    match up::bridge_exe() {
        Ok(exe) => {
            let e = std::process::Command::new(&exe)
                .arg("--config")
                .arg(&args.config)
                .exec();
            eprintln!("quadstate bridge: cannot run {}: {e}", exe.display());
            exit_code::CONFIG
        }
        Err(e) => {
            eprintln!("quadstate bridge: {e}");
            exit_code::CONFIG
        }
    }
}

fn run_role_with(role: Role, args: &RoleArgs, record_dir: Option<PathBuf>) -> i32 {
    quadstate_rt::set_process_name(&format!("qs-{}", role.name()));
    quadstate_bus::quiet_iceoryx2_logs();
    let config = match quadstate_config::Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate-{}: {e}", role.name());
            return exit_code::CONFIG;
        }
    };
    if role != Role::Estimator && config.estimator.exclusive_core {
        // Keep off the estimator's core; with a single core there is nowhere else to go.
        let _ = quadstate_rt::avoid_core(config.estimator.core);
    }
    apply_realtime(role, &config);
    let shutdown = match Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            eprintln!(
                "quadstate-{}: cannot install signal handlers: {e}",
                role.name()
            );
            return exit_code::BUS;
        }
    };
    let avoid = config
        .estimator
        .exclusive_core
        .then_some(config.estimator.core);
    // READY / WATCHDOG / STOPPING for systemd (a no-op when not started by it).
    let link = quadstate_rt::systemd::SystemdLink::from_env_avoiding(avoid);
    // The dead nodes no consumer sweeps (iceoryx2 would at the node's creation, on the
    // restart's critical path), once the process is up. A bad namespace is the role's to
    // report (exit 2).
    let _sweep = config.bus.namespace().ok().and_then(|ns| {
        quadstate_rt::sweeper::SweepAfterStart::for_process(
            ns,
            avoid,
            &format!("quadstate-{}", role.name()),
        )
    });
    let result: Result<(), ExitError> = match role {
        Role::Sim => quadstate_proc_sim::run(&config, &shutdown, &link),
        Role::Imu => quadstate_proc_imu::run(&config, &shutdown, &link),
        Role::Mocap => quadstate_proc_mocap::run(&config, &shutdown, &link),
        Role::Estimator => quadstate_proc_estimator::run(&config, &shutdown, &link),
        Role::Gait => quadstate_proc_gait::run(&config, &shutdown, &link),
        Role::Record => {
            let dir = record_dir.unwrap_or_else(|| config.record.dir.clone());
            quadstate_proc_record::run_into(&config, dir, &shutdown, &link)
        }
        Role::View => quadstate_proc_view::run(&config, &shutdown, &link),
        // Its own binary (`up::bridge_exe`); run_role hands over to it before this.
        Role::Bridge => Err(ExitError::config(
            "the Zenoh bridge is its own binary, quadstate-bridge",
        )),
    };
    match result {
        Ok(()) => exit_code::OK,
        Err(e) => {
            eprintln!("quadstate-{}: {e}", role.name());
            e.code
        }
    }
}

/// The real-time settings of `[realtime]` for the 1 kHz roles besides the estimator (which
/// applies its own on its loop's thread), and the timer slack of every role. A refusal is
/// said once and the process runs on (`quadstate up` reports what was in force).
fn apply_realtime(role: Role, config: &quadstate_config::Config) {
    let rt = &config.realtime;
    if rt.timer_slack_ns > 0 {
        if let Err(e) = quadstate_rt::set_timer_slack_ns(rt.timer_slack_ns) {
            eprintln!(
                "quadstate-{}: warning: timer slack not set: {e}",
                role.name()
            );
        }
    }
    let fifo = match role {
        Role::Sim => rt.sim_fifo_priority,
        Role::Imu => rt.imu_fifo_priority,
        Role::Gait => rt.gait_fifo_priority,
        Role::Mocap | Role::Estimator | Role::Record | Role::View | Role::Bridge => return,
    };
    let report = quadstate_rt::setup_realtime(&quadstate_rt::RtRequest {
        core: None,
        fifo_priority: (fifo > 0).then_some(fifo),
        lock_memory: rt.lock_memory,
        stack_prefault_bytes: quadstate_rt::LOOP_STACK_BYTES,
    });
    for w in report.warnings() {
        eprintln!(
            "quadstate-{}: warning: {w}; running on without it",
            role.name()
        );
    }
}

fn main() -> ExitCode {
    let mut argv: Vec<String> = std::env::args().collect();
    // Multi-call: argv[0] = quadstate-<role> runs that role.
    let arg0 = argv.first().cloned().unwrap_or_default();
    let base = std::path::Path::new(&arg0)
        .file_name()
        .map(|f| f.to_string_lossy().to_string())
        .unwrap_or_default();
    if let Some(role) = base.strip_prefix("quadstate-").and_then(Role::from_name) {
        argv[0] = "quadstate".into();
        argv.insert(1, role.name().into());
    }
    let cli = match Cli::try_parse_from(&argv) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() {
                exit_code::CONFIG as u8
            } else {
                0
            });
        }
    };
    let code = match cli.command {
        None => up::run(&up::UpArgs::default()),
        Some(Command::Up(a)) => up::run(&a),
        Some(Command::Estimate(a)) => offline::estimate(
            &a.input,
            a.config.as_deref(),
            a.mag,
            a.smooth,
            a.out.as_deref(),
            a.metrics.as_deref(),
            a.report.as_deref(),
        ),
        Some(Command::Sim(a)) => match &a.scenario {
            Some(name) => offline::run_scenario(&offline::ScenarioRun {
                name,
                config: &a.config,
                seed: a.seed,
                duration: a.duration,
                effects: &a.effect,
                controller_feedback: match a.controller_feedback {
                    Some(ControllerFeedbackArg::Truth) => {
                        quadstate_scenario::ControllerFeedback::Truth
                    }
                    Some(ControllerFeedbackArg::Estimate) | None => {
                        quadstate_scenario::ControllerFeedback::Estimate
                    }
                },
                metrics: a.metrics.as_deref(),
                out: a.out.as_deref(),
                report: a.report.as_deref(),
            }),
            // An effect is the offline scenarios' (the simulator role takes its effects from
            // the configuration's keys): refused rather than ignored.
            None if !a.effect.is_empty() => {
                eprintln!("quadstate sim: --effect needs --scenario");
                exit_code::CONFIG
            }
            None if a.controller_feedback.is_some() => {
                eprintln!("quadstate sim: --controller-feedback needs --scenario");
                exit_code::CONFIG
            }
            None => run_role(
                Role::Sim,
                &RoleArgs {
                    config: a.config.clone(),
                },
            ),
        },
        Some(Command::Assess(a)) => assess::run(&a),
        Some(Command::Bench(a)) => bench::run(&a),
        Some(Command::Install(a)) => install::run(&a),
        Some(Command::MocapSend(a)) => mocap_send::run(&a),
        Some(Command::MocapNet(a)) => mocap_net::run(&a),
        Some(Command::Schema(a)) => match schema::run(&a) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("quadstate schema: {e:#}");
                1
            }
        },
        Some(Command::Top(a)) => top::run(&a),
        Some(Command::Replay(a)) => replay::run(&a),
        Some(Command::Imu(a)) => run_role(Role::Imu, &a),
        Some(Command::Mocap(a)) => run_role(Role::Mocap, &a),
        Some(Command::Estimator(a)) => run_role(Role::Estimator, &a),
        Some(Command::Gait(a)) => run_role(Role::Gait, &a),
        Some(Command::View(a)) => run_role(Role::View, &a),
        Some(Command::Bridge(a)) => run_role(Role::Bridge, &a),
        Some(Command::Record(a)) => run_role_with(
            Role::Record,
            &RoleArgs {
                config: a.config.clone(),
            },
            a.out.clone(),
        ),
    };
    ExitCode::from(code.clamp(0, 255) as u8)
}
