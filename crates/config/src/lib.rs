//! The quadstate configuration (TOML).
//!
//! Contract:
//! - One file configures the whole process set; every process reads the same file and uses
//!   its own sections. `config/sim.toml` documents every key with a comment.
//! - Unknown keys, wrong types and impossible values are refused with a [`ConfigError`] that
//!   names the file (with the key's line and column), the key (`section.key`) and the
//!   problem; processes exit with code 2. Every numeric key has a range ([`RANGES`]):
//!   non-finite and out-of-range values are refused with the value and the range.
//! - Units are in the key names, as in the code.
//!
//! # Example
//!
//! Parse a minimal configuration (every section left out takes its defaults), then see a
//! mistake refused with the key it is in:
//!
//! ```
//! use std::path::Path;
//! use quadstate_config::Config;
//!
//! let text = r#"
//! [bus]
//! namespace = "lab"
//!
//! [estimator]
//! core = 0
//!
//! [imu]
//! rate_hz = 500.0
//! "#;
//! let config = Config::parse(text, Path::new("lab.toml"))?;
//! assert_eq!(config.bus.namespace, "lab");
//! assert_eq!(config.imu.rate_hz, 500.0);
//! assert_eq!(config.mocap.rate_hz, 480.0); // a default
//!
//! let error = Config::parse(&text.replace("500.0", "-500.0"), Path::new("lab.toml"))
//!     .unwrap_err();
//! assert_eq!(error.key, "imu.rate_hz");
//! assert_eq!(error.at, Some((9, 1))); // line and column of the key in the file
//! assert_eq!(
//!     error.to_string(),
//!     "lab.toml:9:1: key `imu.rate_hz`: -500 is outside the allowed range [1, 10000]"
//! );
//! # Ok::<(), quadstate_config::ConfigError>(())
//! ```

use std::path::{Path, PathBuf};

use quadstate_ekf::FilterParams;
use quadstate_gait::{ContactParams, GaitParams};
use quadstate_sim::imu_model::ImuModelParams;
use quadstate_sim::leg_sensor_model::LegSensorParams;
use quadstate_sim::mocap_model::MocapModelParams;
use quadstate_sim::PlantParams;
use serde::Deserialize;

mod ranges;
pub use ranges::{range_of, Range, RANGES};

/// A configuration error: file (with the key's line and column where the file has it), key,
/// problem.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}{}: key `{key}`: {problem}", file.display(), at.map_or_else(String::new, |(l, c)| format!(":{l}:{c}")))]
pub struct ConfigError {
    pub file: PathBuf,
    pub key: String,
    pub problem: String,
    /// Line and column of the key in the file (1-based), when it is written there.
    pub at: Option<(usize, usize)>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub bus: BusSection,
    #[serde(default)]
    pub scenario: ScenarioSection,
    #[serde(default)]
    pub sim: SimSection,
    #[serde(default)]
    pub imu: ImuSection,
    #[serde(default)]
    pub mocap: MocapSection,
    #[serde(default)]
    pub estimator: EstimatorSection,
    #[serde(default)]
    pub gait: GaitSection,
    #[serde(default)]
    pub health: HealthSection,
    #[serde(default)]
    pub fault_injection: FaultInjectionSection,
    #[serde(default)]
    pub realtime: RealtimeSection,
    #[serde(default)]
    pub record: RecordSection,
    #[serde(default)]
    pub view: ViewSection,
    #[serde(default)]
    pub bridge: BridgeSection,
}

/// The Zenoh bridge (its own binary `quadstate-bridge`, started by `quadstate up --bridge`,
/// `quadstate bridge` or its systemd unit): chosen topics of the bus out to
/// Zenoh as `<key_prefix>/<namespace>/<topic>`, and motion capture in.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeSection {
    /// The Zenoh session: a peer or a client.
    pub mode: ZenohMode,
    /// Endpoints this side listens on (`tcp/ADDRESS:PORT`).
    pub listen: Vec<String>,
    /// Endpoints this side connects to, retried until they answer.
    pub connect: Vec<String>,
    /// Multicast scouting (peers finding each other on the LAN); off: only the endpoints.
    pub multicast_scouting: bool,
    /// The first part of every key expression.
    pub key_prefix: String,
    /// Bus topics forwarded out (`health/*` is every role's health; `ros/imu`, `ros/mocap`,
    /// `ros/odometry` are the standard ROS 2 views of `imu`, `mocap`, `estimate`).
    pub out_topics: Vec<String>,
    /// Take motion capture from Zenoh (`<key_prefix>/<namespace>/mocap`) and publish it as
    /// `mocap` on the bus; needs `mocap.source = "external"` (the set then runs no receiver).
    pub mocap_in: bool,
    /// Outbound messages waiting for the Zenoh side at most; past that the oldest is dropped
    /// (and counted).
    pub queue_messages: u64,
    /// The bus subscribers are drained every this long, ms (in a batch, as the recorder
    /// does: a sample taken in a batch costs its publisher least).
    pub drain_ms: f64,
    /// A peer whose link takes nothing for this long is disconnected, ms (it reconnects on
    /// its own). Until then the Zenoh thread waits for it, and what the bus side queues
    /// meanwhile goes through `queue_messages`, oldest first, counted.
    pub stalled_peer_close_ms: f64,
}

impl Default for BridgeSection {
    fn default() -> Self {
        Self {
            mode: ZenohMode::Peer,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast_scouting: false,
            key_prefix: "quadstate".into(),
            out_topics: vec!["estimate".into(), "legs".into(), "health/*".into()],
            mocap_in: false,
            queue_messages: 4096,
            drain_ms: 10.0,
            stalled_peer_close_ms: 1000.0,
        }
    }
}

/// The live view (`quadstate view`, started by `quadstate up --view`): every topic to
/// Foxglove over WebSocket.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewSection {
    /// Address the WebSocket server listens on (Foxglove: "Open connection", ws://ADDR).
    pub listen: String,
    /// Messages a client's queue holds; past that a new message is dropped (and counted).
    pub queue_messages: u64,
}

impl Default for ViewSection {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8765".into(),
            queue_messages: 4096,
        }
    }
}

/// The recorder (`quadstate record`, started by `quadstate up --record DIR` or its systemd
/// unit): every topic of the namespace to MCAP files.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordSection {
    /// Where the files go (`up --record DIR` overrides it).
    pub dir: std::path::PathBuf,
    /// A file is closed and the next one opened past this size, MB (10⁶ bytes).
    pub rotate_mb: f64,
    /// … or this long after it was opened, s.
    pub rotate_s: f64,
    /// A chunk is written at least this often, ms: the most a SIGKILL of the recorder loses.
    pub flush_ms: f64,
    /// Chunk compression: "zstd" or "none".
    pub compression: RecordCompression,
    /// Also write the standard ROS 2 views (`sensor_msgs/msg/Imu`,
    /// `geometry_msgs/msg/PoseWithCovarianceStamped`, `nav_msgs/msg/Odometry`).
    pub ros_views: bool,
    /// Samples the receiving thread may hand to the writer before it drops (and counts) them.
    pub queue_samples: u64,
}

impl Default for RecordSection {
    fn default() -> Self {
        Self {
            dir: std::path::PathBuf::from("recordings"),
            rotate_mb: 512.0,
            rotate_s: 600.0,
            flush_ms: 500.0,
            compression: RecordCompression::Zstd,
            ros_views: true,
            queue_samples: 16_384,
        }
    }
}

/// Real-time settings of the 1 kHz processes besides the estimator (whose own are in
/// `[estimator]`): they run off the estimator's core (`estimator.exclusive_core`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeSection {
    /// SCHED_FIFO priorities, 1..=99; 0 = the default scheduler. The producer above its
    /// consumer on the shared core: the simulator (a stand-in for hardware) above the IMU
    /// reader above the gait controller, so a controller polling for its estimate never
    /// holds off the processes that make it.
    pub sim_fifo_priority: i32,
    pub imu_fifo_priority: i32,
    pub gait_fifo_priority: i32,
    /// `mlockall` in those processes.
    pub lock_memory: bool,
    /// Timer slack of every process of the set, ns (1 = the kernel's minimum; 0 keeps the
    /// default 50 µs).
    pub timer_slack_ns: u64,
}

impl Default for RealtimeSection {
    fn default() -> Self {
        Self {
            sim_fifo_priority: 0,
            imu_fifo_priority: 0,
            gait_fifo_priority: 0,
            lock_memory: false,
            timer_slack_ns: 1,
        }
    }
}

/// The test hook that stalls a process's real-time loop (`quadstate_rt::fault`): off
/// (`stall_ms = 0`) on the robot.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultInjectionSection {
    /// With a positive value, SIGUSR1 makes the loop sleep this long, ms.
    pub stall_ms: f64,
    /// Turns of the loop stalled per SIGUSR1.
    pub stall_cycles: u32,
    /// With `imu.spi_device = "simulated"` and a positive value: the modelled part's MISO
    /// line sticks at `imu_stuck_miso_word` this long after start (a data line stuck
    /// mid-run), ms.
    pub imu_stuck_miso_after_ms: f64,
    pub imu_stuck_miso_word: u16,
    /// With `imu.source = "sim"`: the probability that the reader spoils a sample it
    /// publishes (NaN, a value beyond the sensor's words, a `SENSOR_ERROR` flag, in turn).
    pub imu_bad_sample_probability: f64,
}

impl FaultInjectionSection {
    /// The loop's stall hook (SIGUSR1 armed only when `stall_ms > 0`).
    pub fn hook(&self) -> Result<quadstate_rt::fault::StallHook, quadstate_rt::ExitError> {
        quadstate_rt::fault::StallHook::from_config(self.stall_ms, self.stall_cycles).map_err(|e| {
            quadstate_rt::ExitError::config(format!(
                "fault_injection.stall_ms: cannot arm SIGUSR1: {e}"
            ))
        })
    }
}

impl Default for FaultInjectionSection {
    fn default() -> Self {
        Self {
            stall_ms: 0.0,
            stall_cycles: 1,
            imu_stuck_miso_after_ms: 0.0,
            imu_stuck_miso_word: 0,
            imu_bad_sample_probability: 0.0,
        }
    }
}

/// One entry of `mocap.allowed_sources`: an address, and the port when one is given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AllowedSource {
    pub ip: std::net::IpAddr,
    pub port: Option<u16>,
}

impl AllowedSource {
    /// Whether a datagram from `from` is from this source.
    pub fn admits(&self, from: &std::net::SocketAddr) -> bool {
        from.ip() == self.ip && self.port.is_none_or(|p| p == from.port())
    }
}

/// An entry of `mocap.allowed_sources` that is not an address.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not an address (\"ip\" or \"ip:port\")")]
pub struct BadSource(pub String);

impl MocapSection {
    /// `allowed_sources`, parsed.
    pub fn allowed_sources(&self) -> Result<Vec<AllowedSource>, BadSource> {
        self.allowed_sources
            .iter()
            .map(|s| {
                if let Ok(a) = s.parse::<std::net::SocketAddr>() {
                    Ok(AllowedSource {
                        ip: a.ip(),
                        port: Some(a.port()),
                    })
                } else if let Ok(ip) = s.parse::<std::net::IpAddr>() {
                    Ok(AllowedSource { ip, port: None })
                } else {
                    Err(BadSource(s.clone()))
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct BusSection {
    pub namespace: String,
    /// The directory of the namespaces' iceoryx2 roots (the robot's: `/run/quadstate`, made
    /// by the tmpfiles.d entry `quadstate install` writes, mode 0770 for the set's group).
    #[serde(default = "default_root_dir")]
    pub root_dir: PathBuf,
}

/// The longest root directory and namespace together, bytes (see `validate`).
const ROOT_AND_NAMESPACE_MAX: usize =
    quadstate_bus::ROOT_DIR_MAX_LEN + quadstate_bus::Namespace::MAX_LEN;

fn default_root_dir() -> PathBuf {
    PathBuf::from(quadstate_bus::DEFAULT_ROOT_DIR)
}

impl BusSection {
    /// The namespace, with its root under `root_dir`.
    pub fn namespace(&self) -> Result<quadstate_bus::Namespace, quadstate_bus::InvalidNamespace> {
        Ok(quadstate_bus::Namespace::new(&self.namespace)?.with_root_dir(&self.root_dir))
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioSection {
    pub name: String,
    pub seed: u64,
}

impl Default for ScenarioSection {
    fn default() -> Self {
        Self {
            name: "bounding".into(),
            seed: 1,
        }
    }
}

/// Named scenarios the live set can run.
pub const SCENARIOS: [&str; 2] = ["bounding", "rest"];

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSection {
    pub rate_hz: f64,
    /// The simulated actuators' command timeout: with no `command` for this long the plant's
    /// legs go to their safe state (zero hip torque, rest length, no thrust), as a real
    /// actuator driver must (docs/decisions.md, "The actuator contract"), ms.
    pub command_timeout_ms: f64,
    pub plant: PlantParams,
    pub imu: ImuModelParams,
    pub mocap: MocapModelParams,
    pub legs: LegSensorParams,
}

impl Default for SimSection {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            command_timeout_ms: 10.0,
            plant: PlantParams::default(),
            imu: ImuModelParams::default(),
            mocap: MocapModelParams::default(),
            legs: LegSensorParams::default(),
        }
    }
}

/// A config choice: its TOML spelling, one variant per value this build knows. A new
/// variant fails to compile at every `match` that must handle it; an unknown spelling is a
/// config error naming the key and the values known.
macro_rules! choice {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $text:literal),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
        pub enum $name {
            $($(#[$vm])* #[serde(rename = $text)] $var),+
        }

        impl $name {
            /// The TOML spelling.
            pub fn as_str(self) -> &'static str {
                match self {
                    $(Self::$var => $text),+
                }
            }
        }

        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

choice! {
    /// How the recorder compresses its chunks (`record.compression`).
    RecordCompression {
        Zstd = "zstd",
        None = "none",
    }
}

choice! {
    /// Where IMU samples come from (`imu.source`).
    ImuSource {
        /// The ADIS16354 model applied to `sim/truth`.
        Sim = "sim",
        /// The part on Linux spidev (or its register-level model, `spi_device = "simulated"`).
        Adis16354 = "adis16354",
    }
}

choice! {
    /// Where motion-capture frames come from (`mocap.source`).
    MocapSource {
        /// The camera model applied to `sim/truth`.
        Sim = "sim",
        /// The marker stream over UDP (packet format v2 of `quadstate-mocap-wire`).
        Udp = "udp",
        /// The camera system's text export.
        Replay = "replay",
        /// The marker stream as `quadstate mocap-net` (the network side, another user, no
        /// bus) hands it over on `mocap.relay_socket`.
        Relay = "relay",
        /// Another program publishes `mocap` itself (a lab's own camera bridge, e.g. in Python
        /// with `python/quadstate`): the set runs no motion-capture receiver, and the
        /// estimator checks those poses as it checks any.
        External = "external",
    }
}

choice! {
    /// The Zenoh session's mode (`bridge.mode`).
    ZenohMode {
        /// A peer: it listens and connects as configured, and talks to other peers directly.
        Peer = "peer",
        /// A client of one router (`bridge.connect`).
        Client = "client",
    }
}

/// The ROS 2 views the bridge can forward besides the bus topics (the recorder's
/// `/ros/...` channels, without the leading slash).
pub const BRIDGE_VIEWS: [&str; 3] = ["ros/imu", "ros/mocap", "ros/odometry"];

/// Whether `t` is a name `bridge.out_topics` takes: a bus topic, `health/*`, or a view.
pub fn bridge_out_topic_known(t: &str) -> bool {
    t == "health/*"
        || BRIDGE_VIEWS.contains(&t)
        || quadstate_bus::topics::all().iter().any(|x| x.name == t)
}

choice! {
    /// Where the leg encoders come from (`gait.legs_source`).
    LegsSource {
        /// The joint readings of `sim/truth` plus encoder noise.
        Sim = "sim",
        /// No leg hardware interface: the controller holds its safe behaviour.
        None = "none",
    }
}

choice! {
    /// How the estimator waits for the next IMU sample (`estimator.wait`).
    EstimatorWait {
        /// Busy-poll `imu` (lowest latency; uses the core).
        Spin = "spin",
        /// Sleep on the `imu/event` the reader sends.
        Event = "event",
        /// Sleep on a timer phase-locked to the `imu` stream until `wake_guard_us` before
        /// the next sample is due, then busy-poll: the spin's latency without holding the
        /// core (nothing for the kernel's real-time throttling to take).
        Phase = "phase",
    }
}

choice! {
    /// The process model of the published estimate (`estimator.model`).
    ProcessModel {
        /// The 3D error-state EKF.
        Eskf = "eskf",
        /// The thesis's planar bounding model (`[estimator.planar]`).
        Planar = "planar",
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuSection {
    pub source: ImuSource,
    pub rate_hz: f64,
    /// adis16354: the spidev device, or "simulated" for the register-level model.
    pub spi_device: String,
    pub spi_speed_hz: u32,
    /// Failed SPI transfers retried before the reader exits 4.
    pub spi_retries: u32,
    /// 75, 150 or 300 (SENS_AVG range).
    pub gyro_range_dps: f64,
    /// SENS_AVG filter: 2^n taps, n = 0 ..= 7.
    pub filter_taps_log2: u8,
    /// Run the self-test at start-up (MSC_CTRL).
    pub self_test: bool,
    /// Scale factors: gyro at ±300 °/s, accelerometer.
    pub gyro_lsb_dps: f64,
    pub accel_lsb_mg: f64,
    /// adis16354: no new sample (or the same output words on every read) for this long is
    /// a part that stopped (a stuck data line or sample clock): exit 4, ms.
    pub stuck_after_ms: f64,
}

impl Default for ImuSection {
    fn default() -> Self {
        Self {
            source: ImuSource::Sim,
            rate_hz: 1000.0,
            spi_device: "/dev/spidev0.0".into(),
            spi_speed_hz: 300_000,
            spi_retries: 3,
            gyro_range_dps: 300.0,
            filter_taps_log2: 2,
            self_test: true,
            gyro_lsb_dps: 0.07326,
            accel_lsb_mg: 0.4672,
            stuck_after_ms: 20.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocapSection {
    pub source: MocapSource,
    pub rate_hz: f64,
    /// udp: the address to receive on.
    pub udp_bind: String,
    /// udp: the only senders taken, "ip" or "ip:port" each (the motion-capture computer);
    /// a packet from any other address is refused (`foreign_source`).
    pub allowed_sources: Vec<String>,
    /// udp: the tracked body that is this robot (the packet's rigid body id); another
    /// body's frames are refused (`foreign_source`).
    pub rigid_body_id: u32,
    /// relay: the Unix socket `quadstate mocap-net` sends to and the receiver reads.
    pub relay_socket: String,
    /// udp / replay: capture → delivery latency; a frame is stamped receive time − this, s.
    pub latency_s: f64,
    /// replay: the export file and its column map (TOML).
    pub replay_file: String,
    pub replay_columns: String,
    /// Marker positions in the body frame, m.
    pub markers_body_m: Vec<[f64; 3]>,
    /// Camera-to-world rotation as roll, pitch, yaw (rad).
    pub world_from_camera_rpy_rad: [f64; 3],
    pub camera_origin_world_m: [f64; 3],
    /// Fits with a larger RMS residual are rejected (marker swap, reflections), m.
    pub max_fit_rms_m: f64,
    /// Marker position noise per coordinate (1σ), m: scales each fit's covariance.
    pub marker_sigma_m: f64,
}

impl Default for MocapSection {
    fn default() -> Self {
        Self {
            source: MocapSource::Sim,
            rate_hz: 480.0,
            udp_bind: "0.0.0.0:7801".into(),
            allowed_sources: Vec::new(),
            rigid_body_id: 1,
            relay_socket: "/run/quadstate-mocap/relay.sock".into(),
            latency_s: 0.004,
            replay_file: String::new(),
            replay_columns: String::new(),
            markers_body_m: vec![
                [0.25, 0.05, 0.05],
                [-0.25, 0.05, 0.05],
                [0.0, -0.08, 0.06],
                [0.1, 0.0, 0.12],
            ],
            world_from_camera_rpy_rad: [0.0, 0.053, 0.0],
            camera_origin_world_m: [0.0, 0.0, 0.0],
            max_fit_rms_m: 0.005,
            marker_sigma_m: 0.0005,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorSection {
    /// Core the estimator loop is pinned to.
    pub core: usize,
    /// The other processes of the set (and `quadstate up`) keep off `core`, so nothing
    /// time-shares the estimator's core with it (when the machine has another core).
    pub exclusive_core: bool,
    pub wait: EstimatorWait,
    /// With `wait = "phase"`: how long before the next IMU sample is due the loop wakes, µs.
    pub wake_guard_us: f64,
    /// SCHED_FIFO priority 1..=99; 0 keeps the default scheduler.
    pub fifo_priority: i32,
    pub lock_memory: bool,
    /// Exit 2 when pinning, memory locking or SCHED_FIFO is refused (else warn and go on).
    pub require_realtime: bool,
    /// An IMU gap longer than this many periods is a deadline miss.
    pub imu_deadline_periods: f64,
    pub compute_budget_us: f64,
    pub mocap_stale_ms: f64,
    pub legs_stale_ms: f64,
    /// With the IMU silent this long the estimate is marked invalid.
    pub invalid_after_ms: f64,
    /// IMU sequence gaps up to this many samples are tolerated silently (counted above it).
    pub seq_gap_tolerance: u64,
    /// IMU samples with a rate or specific force beyond these are refused (`out_of_range`):
    /// more than the sensor's words can hold (the ADIS16354's 14-bit words end at ±600 °/s
    /// and ±3.83 g), rad/s and m/s².
    pub imu_gyro_limit_radps: f64,
    pub imu_accel_limit_mps2: f64,
    /// Samples of rest used for the static alignment.
    pub init_samples: u32,
    /// Exit 70 after this many deadline misses in a row (0 = never).
    pub max_consecutive_misses: u64,
    /// Exit 70 after this many compute-budget overruns in a row (0 = never).
    pub max_consecutive_overruns: u64,
    /// Fixed-lag smoother: the lag (0 = off) and how often it runs and publishes, ms.
    pub fixed_lag_ms: f64,
    pub fixed_lag_every_ms: f64,
    /// The gravity and stance-leg updates run on one cycle in this many (1 = every cycle),
    /// their noise divided by √n; the prediction runs on every one.
    pub updates_every_cycles: u32,
    /// Robot geometry the leg update needs: hip separation (2d) and leg free length, m.
    pub hip_separation_m: f64,
    pub leg_free_length_m: f64,
    /// The motion-capture frame levelled from the stance feet's footholds
    /// (`quadstate_ekf::aiding::mocap_frame`): the prior 1σ of its tilt against gravity, rad
    /// (0 = off: the frame is taken as calibrated), and the footholds' scatter about a level
    /// floor, m: a patch's, whose footholds (those taken while the body stays within
    /// `foothold_patch_m` of where it stood at the first) are one observation.
    pub mocap_tilt_prior_sigma_rad: f64,
    pub foothold_sigma_m: f64,
    pub foothold_patch_m: f64,
    /// At rest with no stance leg (a robot that fell and lies still, one held still in
    /// the air): zero velocity with this 1σ, m/s, on each update cycle (σ/√
    /// `updates_every_cycles`; 0 = off). Rest: the rate as read and the specific force,
    /// low-passed over `rest_s`/4, the rate's norm below `rest_gyro_radps` and the force's
    /// within `rest_accel_dev_mps2` of g, for `rest_s`.
    pub rest_velocity_sigma_mps: f64,
    /// At the same rest, on a leg or not (a body at rest does not turn): the gyro reads its
    /// bias, a zero-rate update of the cycle's rate with this 1σ, rad/s, on each update
    /// cycle (not divided by √`updates_every_cycles`: one sample is read; 0 = off;
    /// `quadstate_ekf::aiding::zero_rate`). The honest σ is one sample's white noise: the
    /// ADIS16354's 0.02 rad/s per axis at 1 kHz. A slow sway below `rest_gyro_radps` goes
    /// into the bias.
    pub rest_zero_rate_sigma_radps: f64,
    pub rest_gyro_radps: f64,
    pub rest_accel_dev_mps2: f64,
    pub rest_s: f64,
    /// The IMU's output lags the motion by this much, s (its own filter's group delay):
    /// each 3D estimate published on `estimate/state` is the filter's carried this far ahead
    /// with the sample's rate and the velocity (`quadstate_ekf::latency`; 0 = as the filter
    /// has it). The filter runs as the samples come; motion capture and legs are still
    /// matched by stamp to its state, τ behind, and the planar model's and the smoother's
    /// estimates are not carried (docs/decisions.md, "The IMU's delay").
    pub imu_delay_s: f64,
    /// The process model of the published estimate.
    pub model: ProcessModel,
    pub filter: FilterSection,
    pub planar: PlanarSection,
}

/// The planar model's robot constants and noise (the thesis's table by default).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlanarSection {
    pub mass_kg: f64,
    pub inertia_kgm2: f64,
    pub leg_stiffness_npm: f64,
    pub leg_damping_nspm: f64,
    pub accel_noise_mps2_rthz: f64,
    pub angular_accel_noise_radps2_rthz: f64,
    pub gyro_sigma_radps: f64,
    pub mocap_pos_sigma_m: f64,
    pub mocap_pitch_sigma_rad: f64,
}

impl Default for PlanarSection {
    fn default() -> Self {
        let p = quadstate_ekf::planar::PlanarParams::default();
        Self {
            mass_kg: p.mass_kg,
            inertia_kgm2: p.inertia_kgm2,
            leg_stiffness_npm: p.leg_stiffness_npm,
            leg_damping_nspm: p.leg_damping_nspm,
            accel_noise_mps2_rthz: p.accel_noise_mps2_rthz,
            angular_accel_noise_radps2_rthz: p.angular_accel_noise_radps2_rthz,
            gyro_sigma_radps: p.gyro_sigma_radps,
            mocap_pos_sigma_m: p.mocap_pos_sigma_m,
            mocap_pitch_sigma_rad: p.mocap_pitch_sigma_rad,
        }
    }
}

impl EstimatorSection {
    /// The planar model's parameters (geometry from the estimator section).
    pub fn planar_params(&self) -> quadstate_ekf::planar::PlanarParams {
        let p = &self.planar;
        quadstate_ekf::planar::PlanarParams {
            mass_kg: p.mass_kg,
            inertia_kgm2: p.inertia_kgm2,
            leg_stiffness_npm: p.leg_stiffness_npm,
            leg_damping_nspm: p.leg_damping_nspm,
            leg_free_length_m: self.leg_free_length_m,
            hip_half_separation_m: self.hip_separation_m / 2.0,
            accel_noise_mps2_rthz: p.accel_noise_mps2_rthz,
            angular_accel_noise_radps2_rthz: p.angular_accel_noise_radps2_rthz,
            gyro_sigma_radps: p.gyro_sigma_radps,
            mocap_pos_sigma_m: p.mocap_pos_sigma_m,
            mocap_pitch_sigma_rad: p.mocap_pitch_sigma_rad,
        }
    }
}

impl Default for EstimatorSection {
    fn default() -> Self {
        Self {
            core: 1,
            exclusive_core: true,
            wait: EstimatorWait::Spin,
            wake_guard_us: 150.0,
            fifo_priority: 0,
            lock_memory: false,
            require_realtime: false,
            imu_deadline_periods: 1.5,
            compute_budget_us: 200.0,
            mocap_stale_ms: 50.0,
            legs_stale_ms: 20.0,
            invalid_after_ms: 100.0,
            seq_gap_tolerance: 2,
            imu_gyro_limit_radps: 12.0,
            imu_accel_limit_mps2: 40.0,
            init_samples: 500,
            max_consecutive_misses: 0,
            max_consecutive_overruns: 0,
            fixed_lag_ms: 50.0,
            fixed_lag_every_ms: 20.0,
            updates_every_cycles: 1,
            hip_separation_m: 0.54,
            leg_free_length_m: 0.33,
            mocap_tilt_prior_sigma_rad: 0.0,
            foothold_sigma_m: 0.02,
            foothold_patch_m: 0.5,
            rest_velocity_sigma_mps: 0.0,
            rest_zero_rate_sigma_radps: 0.0,
            rest_gyro_radps: 0.05,
            rest_accel_dev_mps2: 0.3,
            rest_s: 0.2,
            imu_delay_s: 0.0,
            model: ProcessModel::Eskf,
            filter: FilterSection::default(),
            planar: PlanarSection::default(),
        }
    }
}

/// What one IMU sample is (`estimator.filter.imu_samples`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ImuSamples {
    /// The mean over the interval before it (an IMU that averages internally).
    IntervalMean,
    /// The value at its instant (the simulator's IMU model).
    Instant,
}

/// How a stance leg aids the filter (`estimator.filter.stance_model`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StanceModel {
    /// The foot is on a flat floor (z = 0) and at rest: its height and x, z velocity from
    /// the encoders and their rates, every cycle (`leg_height_sigma_m`, `leg_vel_sigma_mps`).
    FootVelocity,
    /// The stance feet are states: placed at touchdown (with `ground_height_sigma_m` as a
    /// prior on the floor), then held where they landed from the encoders' positions alone
    /// (`foot_kinematics_sigma_m`, `foot_walk_m_rthz`); a gated foot has slipped (or lifted)
    /// and is not trusted again before its next touchdown.
    FootPosition,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSection {
    pub imu_samples: ImuSamples,
    pub stance_model: StanceModel,
    pub foot_kinematics_sigma_m: f64,
    pub ground_height_sigma_m: f64,
    pub foot_walk_m_rthz: f64,
    /// A treadmill's belt speed (the ground moves at −this along world x), m/s.
    pub belt_speed_mps: f64,
    pub gyro_noise_radps_rthz: f64,
    pub accel_noise_mps2_rthz: f64,
    pub accel_step_fraction: f64,
    pub gyro_bias_walk_radps2_rthz: f64,
    pub accel_bias_walk_mps3_rthz: f64,
    pub mocap_pos_extra_sigma_m: f64,
    pub mocap_att_extra_sigma_rad: f64,
    pub leg_height_sigma_m: f64,
    pub leg_vel_sigma_mps: f64,
    pub gravity_sigma_mps2: f64,
    pub gravity_max_dev_mps2: f64,
    /// Gyro scale factors estimated beside the filter with this prior 1σ per axis, a
    /// fraction; 0: not estimated (`quadstate_ekf::FilterParams::gyro_scale_sigma`, which
    /// recorded data's 6D runs with at 0.005, its 9D at 0).
    pub gyro_scale_sigma: f64,
    /// Velocity noise per unit of linear acceleration, √s; 0: none
    /// (`quadstate_ekf::FilterParams::linear_accel_velocity_noise_rts`, 0.005 on recorded
    /// data).
    pub linear_accel_velocity_noise_rts: f64,
}

impl Default for FilterSection {
    fn default() -> Self {
        let f = FilterParams::default();
        Self {
            imu_samples: match f.imu_sampling {
                quadstate_ekf::ImuSampling::IntervalMean => ImuSamples::IntervalMean,
                quadstate_ekf::ImuSampling::Instantaneous => ImuSamples::Instant,
            },
            stance_model: StanceModel::FootVelocity,
            foot_kinematics_sigma_m: f.foot_kinematics_sigma_m,
            ground_height_sigma_m: f.ground_height_sigma_m,
            foot_walk_m_rthz: f.foot_walk_m_rthz,
            belt_speed_mps: f.belt_speed_mps,
            gyro_noise_radps_rthz: f.gyro_noise_radps_rthz,
            accel_noise_mps2_rthz: f.accel_noise_mps2_rthz,
            accel_step_fraction: f.accel_step_fraction,
            gyro_bias_walk_radps2_rthz: f.gyro_bias_walk_radps2_rthz,
            accel_bias_walk_mps3_rthz: f.accel_bias_walk_mps3_rthz,
            mocap_pos_extra_sigma_m: f.mocap_pos_extra_sigma_m,
            mocap_att_extra_sigma_rad: f.mocap_att_extra_sigma_rad,
            leg_height_sigma_m: f.leg_height_sigma_m,
            leg_vel_sigma_mps: f.leg_vel_sigma_mps,
            gravity_sigma_mps2: f.gravity_sigma_mps2,
            gravity_max_dev_mps2: f.gravity_max_dev_mps2,
            gyro_scale_sigma: f.gyro_scale_sigma,
            linear_accel_velocity_noise_rts: f.linear_accel_velocity_noise_rts,
        }
    }
}

impl FilterSection {
    pub fn params(&self) -> FilterParams {
        FilterParams {
            imu_sampling: match self.imu_samples {
                ImuSamples::IntervalMean => quadstate_ekf::ImuSampling::IntervalMean,
                ImuSamples::Instant => quadstate_ekf::ImuSampling::Instantaneous,
            },
            gyro_noise_radps_rthz: self.gyro_noise_radps_rthz,
            accel_noise_mps2_rthz: self.accel_noise_mps2_rthz,
            accel_step_fraction: self.accel_step_fraction,
            gyro_bias_walk_radps2_rthz: self.gyro_bias_walk_radps2_rthz,
            accel_bias_walk_mps3_rthz: self.accel_bias_walk_mps3_rthz,
            mocap_pos_extra_sigma_m: self.mocap_pos_extra_sigma_m,
            mocap_att_extra_sigma_rad: self.mocap_att_extra_sigma_rad,
            leg_height_sigma_m: self.leg_height_sigma_m,
            leg_vel_sigma_mps: self.leg_vel_sigma_mps,
            gravity_sigma_mps2: self.gravity_sigma_mps2,
            gravity_max_dev_mps2: self.gravity_max_dev_mps2,
            foot_kinematics_sigma_m: self.foot_kinematics_sigma_m,
            ground_height_sigma_m: self.ground_height_sigma_m,
            foot_walk_m_rthz: self.foot_walk_m_rthz,
            belt_speed_mps: self.belt_speed_mps,
            gyro_scale_sigma: self.gyro_scale_sigma,
            linear_accel_velocity_noise_rts: self.linear_accel_velocity_noise_rts,
            ..FilterParams::default()
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaitSection {
    /// Leg encoders (with `none` the controller holds its safe behaviour and publishes no
    /// `legs`).
    pub legs_source: LegsSource,
    /// The controller's own rate: its timer when `cycle = "timer"`, and its fallback when
    /// estimates stop with `cycle = "estimate"`.
    pub rate_hz: f64,
    /// What starts a cycle.
    pub cycle: GaitCycle,
    /// With `cycle = "estimate"`: the controller sleeps until this long before the next
    /// estimate is due (a timer phase-locked to the estimate stream), then polls, µs.
    pub wake_guard_us: f64,
    /// An estimate older than this (or invalid) sends the controller to its safe behaviour.
    pub estimate_stale_ms: f64,
    /// 1σ of the leg-angle encoder noise, rad.
    pub encoder_noise_rad: f64,
    pub controller: GaitParams,
    /// How the controller tells stance from flight.
    pub contact: ContactParams,
}

/// What starts a gait-controller cycle (`gait.cycle`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GaitCycle {
    /// Each fresh estimate (woken `wake_guard_us` before it is due, then polling); the
    /// controller's own `rate_hz` timer when estimates stop.
    Estimate,
    /// The controller's own `rate_hz` timer, unsynchronised with the estimates.
    Timer,
}

impl Default for GaitSection {
    fn default() -> Self {
        Self {
            legs_source: LegsSource::Sim,
            rate_hz: 1000.0,
            cycle: GaitCycle::Estimate,
            wake_guard_us: 150.0,
            estimate_stale_ms: 4.0,
            encoder_noise_rad: 0.0005,
            controller: GaitParams::default(),
            contact: ContactParams::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct HealthSection {
    pub rate_hz: f64,
}

impl Default for HealthSection {
    fn default() -> Self {
        Self { rate_hz: 10.0 }
    }
}

/// Line and column (1-based) of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
    (line, col)
}

/// The key a TOML error points at: `section.key` from the span's line and the last header.
fn key_at(text: &str, offset: usize) -> String {
    let before = &text[..offset.min(text.len())];
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[line_start..]
        .find('\n')
        .map_or(text.len(), |i| line_start + i);
    let line = &text[line_start..line_end];
    let key = line.split('=').next().unwrap_or("").trim().to_string();
    let section = before[..line_start]
        .lines()
        .rev()
        .find_map(|l| {
            let l = l.trim();
            (l.starts_with('[') && l.ends_with(']'))
                .then(|| l.trim_matches(['[', ']']).trim().to_string())
        })
        .unwrap_or_default();
    let named = match (section.is_empty(), key.starts_with('[')) {
        (_, true) => key.trim_matches(['[', ']']).trim().to_string(),
        (true, false) => key,
        (false, false) if key.is_empty() => section.clone(),
        (false, false) => format!("{section}.{key}"),
    };
    // A line that names nothing (a lone `[`, an `= 1`): the table it is in, or "-" before
    // any, so that an error always names where it is.
    match (named.is_empty(), section.is_empty()) {
        (false, _) => named,
        (true, false) => section,
        (true, true) => "-".to_string(),
    }
}

impl Config {
    /// Reads, parses and validates a configuration file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            at: None,
            file: path.to_path_buf(),
            key: "-".into(),
            problem: format!("cannot read the file: {e}"),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates TOML text (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| {
            let key = e
                .span()
                .map_or_else(|| "-".to_string(), |s| key_at(text, s.start));
            let at = e.span().map(|s| line_col(text, s.start));
            ConfigError {
                at,
                file: path.to_path_buf(),
                key,
                problem: e.message().to_string(),
            }
        })?;
        config
            .check_ranges(path)
            .and_then(|()| config.validate(path))
            .map_err(|mut e| {
                e.at = e.at.or_else(|| ranges::locate(text, &e.key));
                e
            })?;
        Ok(config)
    }

    /// Every number of the configuration (the file over the defaults) against its range
    /// ([`RANGES`]): non-finite and out-of-range values are refused, naming key, value and
    /// range.
    fn check_ranges(&self, path: &Path) -> Result<(), ConfigError> {
        let err = |key: &str, problem: String| ConfigError {
            at: None,
            file: path.to_path_buf(),
            key: key.to_string(),
            problem,
        };
        let value = toml::Value::try_from(self)
            .map_err(|e| err("-", format!("cannot be written back as TOML: {e}")))?;
        let mut leaves = Vec::new();
        ranges::numeric_leaves("", &value, &mut leaves);
        for (key, v) in leaves {
            let range = range_of(&key).ok_or_else(|| {
                err(
                    &key,
                    "has no range in quadstate_config::RANGES (a bug)".into(),
                )
            })?;
            if !range.contains(v) {
                return Err(err(
                    &key,
                    format!("{v} is outside the allowed range {range}"),
                ));
            }
        }
        Ok(())
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let err = |key: &str, problem: String| ConfigError {
            at: None,
            file: path.to_path_buf(),
            key: key.to_string(),
            problem,
        };
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(err(key, format!("must be a positive number, got {v}")))
            }
        };
        let non_negative = |key: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(err(key, format!("must be zero or positive, got {v}")))
            }
        };
        let probability = |key: &str, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(err(
                    key,
                    format!("must be a probability in [0, 1], got {v}"),
                ))
            }
        };
        quadstate_bus::Namespace::new(&self.bus.namespace)
            .map_err(|e| err("bus.namespace", e.to_string()))?;
        self.view
            .listen
            .parse::<std::net::SocketAddr>()
            .map_err(|e| {
                err(
                    "view.listen",
                    format!("{:?} is not an address:port ({e})", self.view.listen),
                )
            })?;
        // An event listener's socket path (108 bytes) holds the root, the namespace and
        // hashes: measured to fit up to a 23-byte root with a 19-byte namespace.
        let root = self.bus.root_dir.to_str().unwrap_or("");
        if !self.bus.root_dir.is_absolute()
            || root.is_empty()
            || root.len() + self.bus.namespace.len() > ROOT_AND_NAMESPACE_MAX
        {
            return Err(err(
                "bus.root_dir",
                format!(
                    "{:?} must be an absolute UTF-8 path of at most {} bytes with namespace {:?}",
                    self.bus.root_dir,
                    ROOT_AND_NAMESPACE_MAX.saturating_sub(self.bus.namespace.len()),
                    self.bus.namespace
                ),
            ));
        }
        if !SCENARIOS.contains(&self.scenario.name.as_str()) {
            return Err(err(
                "scenario.name",
                format!(
                    "unknown scenario {:?}; known: {SCENARIOS:?}",
                    self.scenario.name
                ),
            ));
        }
        positive("sim.rate_hz", self.sim.rate_hz)?;
        positive("sim.command_timeout_ms", self.sim.command_timeout_ms)?;
        let pl = &self.sim.plant;
        for (k, v) in [
            ("sim.plant.mass_kg", pl.mass_kg),
            ("sim.plant.inertia_kgm2", pl.inertia_kgm2),
            ("sim.plant.leg_stiffness_npm", pl.leg_stiffness_npm),
            ("sim.plant.leg_free_length_m", pl.leg_free_length_m),
            ("sim.plant.hip_separation_m", pl.hip_separation_m),
            ("sim.plant.leg_servo_tau_s", pl.leg_servo_tau_s),
            ("sim.plant.thrust_rate_mps", pl.thrust_rate_mps),
            ("sim.plant.step_s", pl.step_s),
        ] {
            positive(k, v)?;
        }
        non_negative("sim.plant.leg_damping_nspm", pl.leg_damping_nspm)?;
        let im = &self.sim.imu;
        for (k, v) in [
            ("sim.imu.gyro_range_dps", im.gyro_range_dps),
            ("sim.imu.gyro_lsb_dps", im.gyro_lsb_dps),
            ("sim.imu.accel_range_g", im.accel_range_g),
            ("sim.imu.accel_lsb_mg", im.accel_lsb_mg),
        ] {
            positive(k, v)?;
        }
        for (k, v) in [
            ("sim.imu.gyro_noise_radps_rthz", im.gyro_noise_radps_rthz),
            ("sim.imu.accel_noise_mps2_rthz", im.accel_noise_mps2_rthz),
            ("sim.imu.jitter_sigma_s", im.jitter_sigma_s),
            ("sim.mocap.marker_noise_m", self.sim.mocap.marker_noise_m),
            ("sim.mocap.latency_s", self.sim.mocap.latency_s),
        ] {
            non_negative(k, v)?;
        }
        probability(
            "sim.mocap.occlusion_probability",
            self.sim.mocap.occlusion_probability,
        )?;
        probability(
            "sim.mocap.frame_drop_probability",
            self.sim.mocap.frame_drop_probability,
        )?;
        if ![75.0, 150.0, 300.0].contains(&self.imu.gyro_range_dps) {
            return Err(err("imu.gyro_range_dps", "must be 75, 150 or 300".into()));
        }
        if self.imu.filter_taps_log2 > 7 {
            return Err(err("imu.filter_taps_log2", "must be 0 ..= 7".into()));
        }
        positive("imu.gyro_lsb_dps", self.imu.gyro_lsb_dps)?;
        positive("imu.accel_lsb_mg", self.imu.accel_lsb_mg)?;
        positive("imu.stuck_after_ms", self.imu.stuck_after_ms)?;
        // The reader's early reads find no new sample by design (the phase lock): the limit
        // must cover several periods, or a slow part is taken for a stuck one.
        let periods = self.imu.stuck_after_ms * 1e-3 * self.imu.rate_hz;
        if self.imu.source == ImuSource::Adis16354 && periods < 4.0 {
            return Err(err(
                "imu.stuck_after_ms",
                format!(
                    "{} ms is {periods:.1} sample periods at imu.rate_hz {}: at least 4",
                    self.imu.stuck_after_ms, self.imu.rate_hz
                ),
            ));
        }
        if self.imu.source == ImuSource::Adis16354 && self.imu.spi_speed_hz == 0 {
            return Err(err("imu.spi_speed_hz", "must be positive".into()));
        }
        positive("imu.rate_hz", self.imu.rate_hz)?;
        if self.imu.source == ImuSource::Adis16354 {
            quadstate_adis16354::smpl_prd_for(self.imu.rate_hz)
                .map_err(|e| err("imu.rate_hz", e.to_string()))?;
        }
        let ratio = self.sim.rate_hz / self.imu.rate_hz;
        if self.imu.source == ImuSource::Sim && (ratio.round() - ratio).abs() > 1e-9 {
            return Err(err(
                "imu.rate_hz",
                format!(
                    "must divide sim.rate_hz ({}) with the sim source",
                    self.sim.rate_hz
                ),
            ));
        }
        non_negative("mocap.latency_s", self.mocap.latency_s)?;
        if self.mocap.source == MocapSource::Udp
            && self.mocap.udp_bind.parse::<std::net::SocketAddr>().is_err()
        {
            return Err(err(
                "mocap.udp_bind",
                format!("{:?} is not an address:port", self.mocap.udp_bind),
            ));
        }
        if self.mocap.source == MocapSource::Relay
            && !Path::new(&self.mocap.relay_socket).is_absolute()
        {
            return Err(err(
                "mocap.relay_socket",
                format!("{:?} must be an absolute path", self.mocap.relay_socket),
            ));
        }
        if matches!(self.mocap.source, MocapSource::Udp | MocapSource::Relay) {
            let sources = self
                .mocap
                .allowed_sources()
                .map_err(|e| err("mocap.allowed_sources", e.to_string()))?;
            if sources.is_empty() {
                return Err(err(
                    "mocap.allowed_sources",
                    "is empty: name the motion-capture computer's address (nothing else is taken)"
                        .into(),
                ));
            }
        }
        if self.mocap.source == MocapSource::Replay {
            for (k, v) in [
                ("mocap.replay_file", &self.mocap.replay_file),
                ("mocap.replay_columns", &self.mocap.replay_columns),
            ] {
                if !Path::new(v).is_file() {
                    return Err(err(k, format!("{v:?} is not a readable file")));
                }
            }
        }
        if self.bridge.mocap_in && self.mocap.source != MocapSource::External {
            return Err(err(
                "bridge.mocap_in",
                format!(
                    "needs mocap.source = \"external\" (it is {:?}): one publisher per topic",
                    self.mocap.source.as_str()
                ),
            ));
        }
        for t in &self.bridge.out_topics {
            if !bridge_out_topic_known(t) {
                return Err(err(
                    "bridge.out_topics",
                    format!("{t:?} is not a bus topic, `health/*` or a ros/ view"),
                ));
            }
        }
        if self.bridge.key_prefix.is_empty()
            || self.bridge.key_prefix.contains(['*', '$', '?', '#'])
            || self.bridge.key_prefix.starts_with('/')
            || self.bridge.key_prefix.ends_with('/')
        {
            return Err(err(
                "bridge.key_prefix",
                format!(
                    "{:?} is not a plain key expression (no wildcards, no leading or trailing /)",
                    self.bridge.key_prefix
                ),
            ));
        }
        positive("mocap.rate_hz", self.mocap.rate_hz)?;
        if self.mocap.markers_body_m.len() < 3
            || self.mocap.markers_body_m.len() > quadstate_markers::MAX_MARKERS
        {
            return Err(err(
                "mocap.markers_body_m",
                format!(
                    "needs 3 to {} markers, got {}",
                    quadstate_markers::MAX_MARKERS,
                    self.mocap.markers_body_m.len()
                ),
            ));
        }
        positive("mocap.max_fit_rms_m", self.mocap.max_fit_rms_m)?;
        positive("mocap.marker_sigma_m", self.mocap.marker_sigma_m)?;
        let es = &self.estimator;
        // The machine's cores, not this process's affinity: a unit pinned to core 0 still
        // reads the estimator's core 1 from the same file.
        let cores = quadstate_rt::online_cores();
        if !cores.contains(&es.core) {
            return Err(err(
                "estimator.core",
                format!(
                    "core {} does not exist here (available: {cores:?})",
                    es.core
                ),
            ));
        }
        if !(0..=99).contains(&es.fifo_priority) {
            return Err(err(
                "estimator.fifo_priority",
                format!("must be 0 (off) or 1..=99, got {}", es.fifo_priority),
            ));
        }
        if !(es.imu_deadline_periods > 1.0 && es.imu_deadline_periods.is_finite()) {
            return Err(err(
                "estimator.imu_deadline_periods",
                format!("must be above 1, got {}", es.imu_deadline_periods),
            ));
        }
        for (k, v) in [
            ("estimator.compute_budget_us", es.compute_budget_us),
            ("estimator.mocap_stale_ms", es.mocap_stale_ms),
            ("estimator.legs_stale_ms", es.legs_stale_ms),
            ("estimator.invalid_after_ms", es.invalid_after_ms),
            ("estimator.imu_gyro_limit_radps", es.imu_gyro_limit_radps),
            ("estimator.imu_accel_limit_mps2", es.imu_accel_limit_mps2),
            ("estimator.hip_separation_m", es.hip_separation_m),
            ("estimator.leg_free_length_m", es.leg_free_length_m),
            ("estimator.foothold_sigma_m", es.foothold_sigma_m),
            ("estimator.foothold_patch_m", es.foothold_patch_m),
            ("estimator.rest_gyro_radps", es.rest_gyro_radps),
            ("estimator.rest_accel_dev_mps2", es.rest_accel_dev_mps2),
            ("estimator.rest_s", es.rest_s),
        ] {
            positive(k, v)?;
        }
        if es.init_samples == 0 {
            return Err(err("estimator.init_samples", "must be at least 1".into()));
        }
        // The history holds 64 cycles: the lag must fit in it.
        if !(0.0..=60.0).contains(&es.fixed_lag_ms) {
            return Err(err(
                "estimator.fixed_lag_ms",
                format!("must be 0 (off) ..= 60, got {}", es.fixed_lag_ms),
            ));
        }
        positive("estimator.fixed_lag_every_ms", es.fixed_lag_every_ms)?;
        if es.updates_every_cycles == 0 {
            return Err(err(
                "estimator.updates_every_cycles",
                "must be at least 1, got 0".into(),
            ));
        }
        let pl = &es.planar;
        for (k, v) in [
            ("estimator.planar.mass_kg", pl.mass_kg),
            ("estimator.planar.inertia_kgm2", pl.inertia_kgm2),
            ("estimator.planar.leg_stiffness_npm", pl.leg_stiffness_npm),
            (
                "estimator.planar.accel_noise_mps2_rthz",
                pl.accel_noise_mps2_rthz,
            ),
            (
                "estimator.planar.angular_accel_noise_radps2_rthz",
                pl.angular_accel_noise_radps2_rthz,
            ),
            ("estimator.planar.gyro_sigma_radps", pl.gyro_sigma_radps),
            ("estimator.planar.mocap_pos_sigma_m", pl.mocap_pos_sigma_m),
            (
                "estimator.planar.mocap_pitch_sigma_rad",
                pl.mocap_pitch_sigma_rad,
            ),
        ] {
            positive(k, v)?;
        }
        if !(pl.leg_damping_nspm >= 0.0 && pl.leg_damping_nspm.is_finite()) {
            return Err(err(
                "estimator.planar.leg_damping_nspm",
                format!("must be ≥ 0, got {}", pl.leg_damping_nspm),
            ));
        }
        let f = &es.filter;
        for (k, v) in [
            (
                "estimator.filter.gyro_noise_radps_rthz",
                f.gyro_noise_radps_rthz,
            ),
            (
                "estimator.filter.accel_noise_mps2_rthz",
                f.accel_noise_mps2_rthz,
            ),
            (
                "estimator.filter.mocap_pos_extra_sigma_m",
                f.mocap_pos_extra_sigma_m,
            ),
            (
                "estimator.filter.mocap_att_extra_sigma_rad",
                f.mocap_att_extra_sigma_rad,
            ),
            ("estimator.filter.leg_height_sigma_m", f.leg_height_sigma_m),
            ("estimator.filter.leg_vel_sigma_mps", f.leg_vel_sigma_mps),
            ("estimator.filter.gravity_sigma_mps2", f.gravity_sigma_mps2),
            (
                "estimator.filter.gravity_max_dev_mps2",
                f.gravity_max_dev_mps2,
            ),
        ] {
            positive(k, v)?;
        }
        non_negative(
            "estimator.filter.gyro_bias_walk_radps2_rthz",
            f.gyro_bias_walk_radps2_rthz,
        )?;
        non_negative(
            "estimator.filter.accel_bias_walk_mps3_rthz",
            f.accel_bias_walk_mps3_rthz,
        )?;
        positive("gait.rate_hz", self.gait.rate_hz)?;
        positive("gait.estimate_stale_ms", self.gait.estimate_stale_ms)?;
        non_negative("gait.encoder_noise_rad", self.gait.encoder_noise_rad)?;
        // The sliding foot is integrated explicitly: its step must be short against the legs'
        // stiffness over the slip damping (a pair's stiffness is twice a leg's).
        let plant = &self.sim.plant;
        let slip_rate = plant.step_s * 2.0 * plant.leg_stiffness_npm / plant.slip_damping_nspm;
        if slip_rate >= 0.5 {
            return Err(err(
                "sim.plant.slip_damping_nspm",
                format!(
                    "must exceed 4 × step_s × leg_stiffness_npm ({} N·s/m) for the sliding foot to integrate stably, got {}",
                    4.0 * plant.step_s * plant.leg_stiffness_npm,
                    plant.slip_damping_nspm
                ),
            ));
        }
        // The foot's own velocity enters the leg's damper one step late: that loop must stay
        // well inside its stability (a pair's damping is twice a leg's).
        let pair_damping = 2.0 * plant.leg_damping_nspm;
        for (key, damping, on) in [
            (
                "sim.plant.ground_damping_nspm",
                plant.ground_damping_nspm,
                plant.ground == quadstate_sim::plant::Ground::Compliant,
            ),
            (
                "sim.plant.slip_damping_nspm",
                plant.slip_damping_nspm,
                plant.feet == quadstate_sim::plant::Feet::Coulomb,
            ),
        ] {
            if on && damping < 2.0 * pair_damping {
                return Err(err(
                    key,
                    format!(
                        "must be at least 4 × sim.plant.leg_damping_nspm ({} N·s/m) for the moving foot to integrate stably, got {damping}",
                        2.0 * pair_damping
                    ),
                ));
            }
        }
        if plant.belt_speed_mps != 0.0
            && (plant.terrain_undulation_m != 0.0 || plant.terrain_step_m != 0.0)
        {
            return Err(err(
                "sim.plant.belt_speed_mps",
                "a treadmill has no terrain: set sim.plant.terrain_undulation_m and terrain_step_m to 0 with a belt".into(),
            ));
        }
        let contact = &self.gait.contact;
        if contact.liftoff_compression_m >= contact.touchdown_compression_m {
            return Err(err(
                "gait.contact.liftoff_compression_m",
                format!(
                    "must be below gait.contact.touchdown_compression_m ({} m: the hysteresis), got {}",
                    contact.touchdown_compression_m, contact.liftoff_compression_m
                ),
            ));
        }
        positive(
            "gait.controller.hop_height_m",
            self.gait.controller.hop_height_m,
        )?;
        non_negative(
            "gait.controller.stand_time_s",
            self.gait.controller.stand_time_s,
        )?;
        positive(
            "gait.controller.torque_limit_nm",
            self.gait.controller.torque_limit_nm,
        )?;
        positive("health.rate_hz", self.health.rate_hz)?;
        non_negative("gait.wake_guard_us", self.gait.wake_guard_us)?;
        for (key, p) in [
            (
                "realtime.sim_fifo_priority",
                self.realtime.sim_fifo_priority,
            ),
            (
                "realtime.imu_fifo_priority",
                self.realtime.imu_fifo_priority,
            ),
            (
                "realtime.gait_fifo_priority",
                self.realtime.gait_fifo_priority,
            ),
        ] {
            if !(0..=99).contains(&p) {
                return Err(err(
                    key,
                    format!("must be 0 (default scheduler) or 1..=99, got {p}"),
                ));
            }
        }
        // On the shared core the producer runs above its consumer (a controller polling for
        // its estimate must not hold off what makes it), and all below the estimator's loop.
        let rt = &self.realtime;
        let fifo: Vec<(&str, i32)> = [
            ("realtime.sim_fifo_priority", rt.sim_fifo_priority),
            ("realtime.imu_fifo_priority", rt.imu_fifo_priority),
            ("realtime.gait_fifo_priority", rt.gait_fifo_priority),
        ]
        .into_iter()
        .filter(|(_, p)| *p > 0)
        .collect();
        for w in fifo.windows(2) {
            if w[0].1 <= w[1].1 {
                return Err(err(
                    w[1].0,
                    format!(
                        "must be below {} ({}): the producer runs above its consumer on the shared core",
                        w[0].0, w[0].1
                    ),
                ));
            }
        }
        if self.estimator.fifo_priority > 0 {
            if let Some((key, p)) = fifo
                .iter()
                .find(|(_, p)| *p >= self.estimator.fifo_priority)
            {
                return Err(err(
                    key,
                    format!(
                        "must be below estimator.fifo_priority ({}), got {p}",
                        self.estimator.fifo_priority
                    ),
                ));
            }
        }
        if !(self.estimator.wake_guard_us >= 0.0
            && self.estimator.wake_guard_us < 1e6 / self.imu.rate_hz / 2.0)
        {
            return Err(err(
                "estimator.wake_guard_us",
                format!(
                    "must be under half the IMU period ({:.0} µs), got {}",
                    1e6 / self.imu.rate_hz / 2.0,
                    self.estimator.wake_guard_us
                ),
            ));
        }
        // A guard of half an estimate period or more has the controller busy-poll most of
        // every period: on the shared core that starves the processes that make the estimate.
        let estimate_period_us = 1e6 / self.imu.rate_hz;
        if self.gait.wake_guard_us >= estimate_period_us / 2.0 {
            return Err(err(
                "gait.wake_guard_us",
                format!(
                    "must be under half the estimate period ({:.0} µs at imu.rate_hz = {}), got {}",
                    estimate_period_us / 2.0,
                    self.imu.rate_hz,
                    self.gait.wake_guard_us
                ),
            ));
        }
        non_negative("fault_injection.stall_ms", self.fault_injection.stall_ms)?;
        if self.fault_injection.stall_cycles == 0 {
            return Err(err(
                "fault_injection.stall_cycles",
                "must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_line_that_names_nothing_is_refused_naming_the_table_it_is_in() {
        // A lone `[` (a fuzzed config found it named no key at all).
        for (text, key) in [
            ("[gait]\nrate_hz = 500.0\n[\n", "gait"),
            ("[\n", "-"),
            ("[gait]\n= 1\n", "gait"),
        ] {
            let e = Config::parse(text, Path::new("t.toml")).unwrap_err();
            assert_eq!(e.key, key, "{text:?}: {e}");
        }
    }

    #[test]
    fn every_numeric_key_has_a_range_and_each_is_enforced() {
        let text = include_str!("../../../config/sim.toml");
        let base = Config::parse(text, Path::new("sim.toml")).unwrap();
        // Every number the config structs have (the defaults, written back as TOML).
        let full = toml::Value::try_from(&base).unwrap();
        let mut leaves = Vec::new();
        ranges::numeric_leaves("", &full, &mut leaves);
        let mut keys: Vec<String> = leaves.iter().map(|(k, _)| k.clone()).collect();
        keys.dedup();
        let missing: Vec<_> = keys.iter().filter(|k| range_of(k).is_none()).collect();
        assert!(missing.is_empty(), "keys without a range: {missing:?}");
        let stale: Vec<_> = RANGES
            .iter()
            .filter(|(k, _)| !keys.iter().any(|x| x == k))
            .collect();
        assert!(
            stale.is_empty(),
            "ranges of keys that do not exist: {stale:?}"
        );
        let mut cases = 0;
        for key in &keys {
            let range = range_of(key).unwrap();
            let path: Vec<&str> = key.split('.').collect();
            let leaf = {
                let mut v = &full;
                for p in &path {
                    v = &v[*p];
                }
                v.clone()
            };
            let integer = matches!(&leaf, toml::Value::Integer(_))
                || matches!(&leaf, toml::Value::Array(a) if a.iter().any(|x| matches!(x, toml::Value::Integer(_))));
            let mut bad = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
            bad.push(if range.min_open {
                range.min
            } else {
                range.min - 1.0
            });
            if range.max < 9e18 {
                bad.push(range.max + range.max.abs().max(1.0));
            }
            for v in bad {
                let value = if integer && v.is_finite() {
                    toml::Value::Integer(v as i64)
                } else {
                    toml::Value::Float(v)
                };
                let mut doc = full.clone();
                let mut slot = &mut doc;
                for p in &path {
                    slot = slot.get_mut(*p).unwrap();
                }
                // One element of an array key, or the key itself.
                match slot {
                    toml::Value::Array(a) => match a.first_mut() {
                        Some(toml::Value::Array(inner)) => inner[0] = value,
                        Some(first) => *first = value,
                        None => unreachable!("{key}: an empty array"),
                    },
                    other => *other = value,
                }
                let text = toml::to_string(&doc).unwrap();
                let e = Config::parse(&text, Path::new("t.toml"))
                    .err()
                    .unwrap_or_else(|| panic!("{key} = {v} was accepted"));
                assert_eq!(&e.key, key, "{key} = {v}: {e}");
                assert!(e.at.is_some(), "{key} = {v}: no line and column: {e}");
                let said = e.to_string();
                assert!(said.starts_with("t.toml:"), "{key} = {v}: {said}");
                let by_range = said.contains(&format!("outside the allowed range {range}"));
                if integer && v.is_finite() {
                    // Refused by the range, or by the integer type's own (serde: "invalid
                    // value"), never for another reason.
                    assert!(
                        by_range || said.contains("invalid value"),
                        "{key} = {v}: {said}"
                    );
                } else if !integer {
                    assert!(by_range, "{key} = {v}: {said}");
                }
                cases += 1;
            }
        }
        eprintln!(
            "{} keys, {cases} bad values, each refused naming its key",
            keys.len()
        );
        assert!(keys.len() >= 127, "{} keys", keys.len());
    }

    #[test]
    fn an_error_names_the_file_line_and_column_of_the_key() {
        let text = "[bus]\nnamespace = \"lab\"\n\n[gait]\nrate_hz = 2e9\n";
        let e = Config::parse(text, Path::new("lab.toml")).unwrap_err();
        assert_eq!(e.key, "gait.rate_hz");
        assert_eq!(e.at, Some((5, 1)));
        assert!(
            e.to_string()
                .starts_with("lab.toml:5:1: key `gait.rate_hz`: 2000000000 is outside"),
            "{e}"
        );
        // A rate the ADIS16354 cannot give is a config error (exit 2), not a hardware one.
        let e = Config::parse(
            "[bus]\nnamespace = \"lab\"\n[imu]\nsource = \"adis16354\"\nrate_hz = 5000.0\n",
            Path::new("lab.toml"),
        )
        .unwrap_err();
        assert_eq!(e.key, "imu.rate_hz");
        assert!(e.to_string().contains("SMPL_PRD"), "{e}");
    }

    use super::*;

    const MIN: &str = "[bus]\nnamespace = \"t\"\n[estimator]\ncore = 0\n";

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::parse(text, Path::new("test.toml"))
    }

    #[test]
    fn real_time_priorities_out_of_data_order_and_a_guard_of_half_a_period_are_refused() {
        let e = parse(&format!(
            "{MIN}[realtime]\nimu_fifo_priority = 40\ngait_fifo_priority = 50\n"
        ))
        .unwrap_err();
        assert_eq!(e.key, "realtime.gait_fifo_priority", "{e}");
        let e = parse(
            "[bus]\nnamespace = \"t\"\n[estimator]\ncore = 0\nfifo_priority = 55\n[realtime]\nimu_fifo_priority = 60\n",
        )
        .unwrap_err();
        assert_eq!(e.key, "realtime.imu_fifo_priority", "{e}");
        let e = parse(&format!("{MIN}[gait]\nwake_guard_us = 500.0\n")).unwrap_err();
        assert_eq!(e.key, "gait.wake_guard_us", "{e}");
        assert!(parse(&format!("{MIN}[gait]\nwake_guard_us = 150.0\n")).is_ok());
    }

    #[test]
    fn the_shipped_sim_config_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
        Config::load(&path).unwrap();
    }

    #[test]
    fn a_minimal_config_takes_the_defaults() {
        let c = parse(MIN).unwrap();
        assert_eq!(c.imu.rate_hz, 1000.0);
        assert_eq!(c.scenario.name, "bounding");
    }

    #[test]
    fn an_unknown_key_is_named_with_its_section() {
        let e = parse(&format!("{MIN}colour = 3\n")).unwrap_err();
        assert_eq!(e.key, "estimator.colour");
        assert!(e.problem.contains("unknown field"), "{e}");
        let said = e.to_string();
        assert!(said.starts_with("test.toml:"), "{said}");
        assert!(said.contains(": key `estimator.colour`"), "{said}");
    }

    #[test]
    fn a_wrong_type_is_named_with_its_key() {
        let e = parse("[bus]\nnamespace = \"t\"\n[imu]\nrate_hz = \"fast\"\n").unwrap_err();
        assert_eq!(e.key, "imu.rate_hz");
        assert!(e.problem.contains("invalid type"), "{e}");
    }

    #[test]
    fn a_core_that_does_not_exist_is_refused() {
        let e = parse("[bus]\nnamespace = \"t\"\n[estimator]\ncore = 1000\n").unwrap_err();
        assert_eq!(e.key, "estimator.core");
        assert!(e.problem.contains("does not exist"));
    }

    #[test]
    fn the_imu_sample_kind_is_read_and_an_unknown_one_is_refused() {
        let with = |v: &str| {
            parse(&format!(
                "[bus]\nnamespace = \"t\"\n[estimator.filter]\nimu_samples = \"{v}\"\n"
            ))
        };
        assert_eq!(
            with("instant").unwrap().estimator.filter.imu_samples,
            ImuSamples::Instant
        );
        assert_eq!(
            with("interval_mean")
                .unwrap()
                .estimator
                .filter
                .params()
                .imu_sampling,
            quadstate_ekf::ImuSampling::IntervalMean
        );
        let e = with("averaged").unwrap_err();
        assert_eq!(e.key, "estimator.filter.imu_samples");
        assert!(e.problem.contains("unknown variant"), "{e}");
    }

    #[test]
    fn updates_on_no_cycle_at_all_are_refused() {
        let e = parse(&format!("{MIN}updates_every_cycles = 0\n")).unwrap_err();
        assert_eq!(e.key, "estimator.updates_every_cycles");
        assert!(parse(&format!("{MIN}updates_every_cycles = 2\n")).is_ok());
    }

    #[test]
    fn an_unknown_process_model_and_a_negative_planar_inertia_are_refused() {
        let e = parse(&format!("{MIN}model = \"kalman\"\n")).unwrap_err();
        assert_eq!(e.key, "estimator.model");
        let c = parse(&format!("{MIN}model = \"planar\"\n")).unwrap();
        assert_eq!(c.estimator.model, ProcessModel::Planar);
        let e = parse(&format!("{MIN}[estimator.planar]\ninertia_kgm2 = -1.0\n")).unwrap_err();
        assert_eq!(e.key, "estimator.planar.inertia_kgm2");
    }

    #[test]
    fn a_negative_rate_is_refused() {
        let e = parse(&format!("{MIN}[imu]\nrate_hz = -5.0\n")).unwrap_err();
        assert_eq!(e.key, "imu.rate_hz");
    }

    #[test]
    fn a_bad_namespace_and_an_unknown_scenario_are_refused() {
        let e = parse("[bus]\nnamespace = \"../x\"\n[estimator]\ncore = 0\n").unwrap_err();
        assert_eq!(e.key, "bus.namespace");
        let e = parse(&format!("{MIN}[scenario]\nname = \"moonwalk\"\n")).unwrap_err();
        assert_eq!(e.key, "scenario.name");
    }
}
