//! The samples exchanged by the quadstate processes.
//!
//! Contract:
//! - every type is `#[repr(C)]`, `Copy`, [`ZeroCopySend`], holds only fixed-size fields and has
//!   a versioned type name (`quadstate.ImuSample.v1`). iceoryx2 matches a service on type name,
//!   size and alignment only, so **any layout change must bump the version** in the name;
//!   the size of every type is pinned by a compile-time assertion below, which fails the build
//!   when a field is added without thinking about it.
//! - every sample starts with [`Header`]: `seq` (+1 per sample per publisher), `stamp_ns`
//!   (time of validity, CLOCK_MONOTONIC) and `sent_ns` (publish time, CLOCK_MONOTONIC).
//! - units and frames are in the field names. World frame: x forward, y left, z up, gravity
//!   −9.80665 m/s² along z. Rotations are unit quaternions `[w, x, y, z]`; `world_from_body`
//!   maps body-frame vectors into the world frame. The body frame is x forward, y left, z up,
//!   so a positive pitch (rotation about +y) lowers the nose.
//!
//! # Example
//!
//! A health record carries its role's own counters by name, never by position:
//!
//! ```
//! use quadstate_messages::{EstimatorCounters, Health, RejectReason, Rejections, Role, RoleCounters};
//!
//! let mut h = Health::of(Role::Estimator);
//! h.set_counters(RoleCounters::Estimator(EstimatorCounters {
//!     resets: 1,
//!     gate_rejections: 4,
//!     ..Default::default()
//! }));
//! let mut rejections = Rejections::default();
//! rejections.count(RejectReason::StampInFuture);
//! rejections.fill(&mut h);
//! assert_eq!(h.estimator().gate_rejections, 4);
//! assert_eq!(h.gait().strides, 0, "another role's view of this record is empty");
//! assert_eq!(h.rejected_by_reason[RejectReason::StampInFuture.index()], 1);
//! assert_eq!(h.rejected_inputs, 1);
//! ```

#![no_std]

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

pub mod schema;

/// Declares a module of named constants (flag bits or values) and, from the same list,
/// its `ALL` table (name, value), which `schema` exports to other languages: a constant
/// added here reaches them without another list to keep.
macro_rules! constants {
    ($(#[$m:meta])* pub mod $module:ident: $t:ty {
        $($(#[$cm:meta])* $name:ident = $value:expr;)+
    }) => {
        $(#[$m])*
        pub mod $module {
            $($(#[$cm])* pub const $name: $t = $value;)+
            /// Every constant of this module, by name, in declaration order.
            pub const ALL: &[(&str, $t)] = &[$((stringify!($name), $name)),+];
        }
    };
}

/// Standard gravity, m/s².
pub const GRAVITY_MPS2: f64 = 9.80665;

/// Maximum number of motion-capture markers carried in one [`MocapSample`].
pub const MAX_MARKERS: usize = 8;

/// Common header of every sample.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.Header.v1")]
pub struct Header {
    /// Per-publisher sequence number, +1 per sample.
    pub seq: u64,
    /// Time of validity (when the measurement was taken), CLOCK_MONOTONIC ns.
    pub stamp_ns: u64,
    /// When the sample was published, CLOCK_MONOTONIC ns.
    pub sent_ns: u64,
}

constants! {
    /// Status bits of an [`ImuSample`].
    pub mod imu_flags: u32 {
        /// The sensor reported fresh data for this sample.
        NEW_DATA = 1 << 0;
        /// The sensor raised its error/alarm bit.
        SENSOR_ERROR = 1 << 1;
        /// At least one axis is at the end of its range.
        SATURATED = 1 << 2;
    }
}

/// One IMU sample in the IMU frame (which the calibration maps to the body frame).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.ImuSample.v1")]
pub struct ImuSample {
    pub header: Header,
    /// Angular rate, rad/s, IMU frame.
    pub gyro_radps: [f64; 3],
    /// Specific force (gravity included: +9.81 on the up axis at rest), m/s², IMU frame.
    pub accel_mps2: [f64; 3],
    /// Sensor temperature, °C.
    pub temperature_c: f64,
    /// Bits of [`imu_flags`].
    pub flags: u32,
    pub _pad: u32,
}

constants! {
    /// Status bits of a [`MocapSample`].
    pub mod mocap_flags: u32 {
        /// The pose was solved from three or more markers (full 6-DoF pose).
        FULL_POSE = 1 << 0;
        /// The pose came from the two-marker fallback (pitch/yaw only).
        TWO_MARKER_FALLBACK = 1 << 1;
    }
}

/// One motion-capture body pose, already mapped from the camera frame into the world frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.MocapSample.v2")]
pub struct MocapSample {
    pub header: Header,
    /// Frame number of the camera system.
    pub frame: u64,
    /// Body position (the CoM), world frame, m.
    pub pos_world_m: [f64; 3],
    /// Body orientation, unit quaternion w, x, y, z.
    pub world_from_body: [f64; 4],
    /// RMS residual of the rigid-body fit, m.
    pub fit_rms_m: f64,
    /// Markers used in the fit.
    pub markers_used: u32,
    /// Bits of [`mocap_flags`].
    pub flags: u32,
    /// Covariance of the pose's error, from the fit's marker geometry and the configured
    /// marker noise: rows and columns 0–2 the attitude error in the body frame (rad,
    /// `q_true = q ⊗ exp(δθ)`), 3–5 the position in the world frame (m). All zero: not given.
    pub pose_covariance: [[f64; 6]; 6],
}

/// Leg pair index: 0 = back, 1 = front.
pub const LEG_BACK: usize = 0;
pub const LEG_FRONT: usize = 1;

/// Measured leg data from the gait controller (per leg pair: back, front).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.LegState.v1")]
pub struct LegState {
    pub header: Header,
    /// Leg angle relative to the body's −z axis, about +y, rad (positive swings the foot backwards).
    pub angle_body_rad: [f64; 2],
    /// Leg length hip to foot, m.
    pub length_m: [f64; 2],
    /// Leg length rate, m/s.
    pub length_rate_mps: [f64; 2],
    /// Leg angle rate relative to the body, rad/s.
    pub angle_rate_body_radps: [f64; 2],
    /// Hip torque the controller applied (on the leg, about +y), N·m.
    pub hip_torque_nm: [f64; 2],
    /// 1 when the leg pair is in stance.
    pub contact: [u8; 2],
    pub _pad: [u8; 6],
}

/// Actuator command from the gait controller.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.LegCommand.v3")]
pub struct LegCommand {
    pub header: Header,
    /// `stamp_ns` of the estimate the command was computed from (0: none, safe behaviour):
    /// `header.sent_ns − estimate_stamp_ns` is the age of the state (from the IMU sample's
    /// time of validity) when the command goes out.
    pub estimate_stamp_ns: u64,
    /// `sent_ns` of that estimate (0: none): `header.sent_ns − estimate_sent_ns` is how long
    /// the estimate waited for the controller (its age at use).
    pub estimate_sent_ns: u64,
    /// Hip torque on the leg (reaction on the body), about +y, N·m.
    pub hip_torque_nm: [f64; 2],
    /// Leg angle target in flight, relative to the body's −z axis, rad.
    pub angle_target_body_rad: [f64; 2],
    /// Leg rest-length offset from the free length (thrust actuator), m.
    pub rest_length_offset_m: [f64; 2],
    /// 1 while the controller is in its safe behaviour.
    pub safe_mode: u8,
    pub _pad: [u8; 7],
}

constants! {
    /// Flag bits of a [`StateEstimate`].
    pub mod estimate_flags: u32 {
        /// The estimate may be used for control.
        VALID = 1 << 0;
        /// No IMU sample within the input deadline: prediction only.
        IMU_STALE = 1 << 1;
        /// No motion-capture frame within its staleness limit.
        MOCAP_STALE = 1 << 2;
        /// No leg data within its staleness limit.
        LEGS_STALE = 1 << 3;
        /// The filter was re-initialised this cycle.
        RESET = 1 << 4;
        /// A measurement was rejected by the innovation gate this cycle.
        MEAS_REJECTED = 1 << 5;
        /// The filter is still initialising (static alignment).
        INITIALISING = 1 << 6;
        /// A fixed-lag smoothed estimate (topic `estimate/smoothed`): the state at its stamp,
        /// `estimator.fixed_lag_ms` in the past, with every measurement up to now.
        SMOOTHED = 1 << 7;
        /// This cycle broke the deadline contract: its compute time (IMU sample received →
        /// estimate ready) was over `estimator.compute_budget_us`, or its IMU sample came after
        /// a missed input deadline.
        DEADLINE_TROUBLE = 1 << 8;
        /// Any input stale.
        DEGRADED = IMU_STALE | MOCAP_STALE | LEGS_STALE;
    }
}

/// The estimator's body state, one per IMU sample.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.StateEstimate.v1")]
pub struct StateEstimate {
    /// `stamp_ns` is the time of validity (the IMU sample's stamp).
    pub header: Header,
    pub world_from_body: [f64; 4],
    pub pos_world_m: [f64; 3],
    pub vel_world_mps: [f64; 3],
    /// Angular rate, body frame, bias removed (and the scale, with the estimator's gyro scale
    /// stage), rad/s.
    pub gyro_body_radps: [f64; 3],
    pub gyro_bias_radps: [f64; 3],
    pub accel_bias_mps2: [f64; 3],
    /// Error-state covariance diagonal: attitude (rad²), position, velocity, gyro bias, accel
    /// bias (with the gyro scale stage, its share included).
    pub cov_diag: [f64; 15],
    /// Sequence numbers of the inputs used: imu, mocap, legs.
    pub imu_seq: u64,
    pub mocap_seq: u64,
    pub legs_seq: u64,
    /// Time from receiving the IMU sample to publishing this estimate, ns.
    pub compute_ns: u32,
    /// Bits of [`estimate_flags`].
    pub flags: u32,
    pub resets: u32,
    pub rejected: u32,
}

impl StateEstimate {
    pub fn is_valid(&self) -> bool {
        self.flags & estimate_flags::VALID != 0
    }

    /// Whether every value a controller acts on is finite (rotation, position, velocity,
    /// body rate) and the rotation a unit quaternion.
    pub fn is_finite(&self) -> bool {
        let q = &self.world_from_body;
        let norm2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
        q.iter()
            .chain(&self.pos_world_m)
            .chain(&self.vel_world_mps)
            .chain(&self.gyro_body_radps)
            .all(|v| v.is_finite())
            && (norm2 - 1.0).abs() < 1e-6
    }
}

/// Process roles, used for `health/<role>` and process names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Role {
    Sim = 0,
    Imu = 1,
    Mocap = 2,
    Estimator = 3,
    Gait = 4,
    /// The recorder (`quadstate record`): every topic to MCAP files.
    Record = 5,
    /// The live view (`quadstate view`): every topic to Foxglove over WebSocket.
    View = 6,
    /// The Zenoh bridge (`quadstate bridge`): chosen topics to and from other computers.
    Bridge = 7,
}

impl Role {
    pub const ALL: [Role; 8] = [
        Role::Sim,
        Role::Imu,
        Role::Mocap,
        Role::Estimator,
        Role::Gait,
        Role::Record,
        Role::View,
        Role::Bridge,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Role::Sim => "sim",
            Role::Imu => "imu",
            Role::Mocap => "mocap",
            Role::Estimator => "estimator",
            Role::Gait => "gait",
            Role::Record => "record",
            Role::View => "view",
            Role::Bridge => "bridge",
        }
    }

    pub fn from_name(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == name)
    }

    /// The role of a `Role as u8` byte.
    pub fn from_u8(v: u8) -> Option<Role> {
        Role::ALL.into_iter().find(|r| *r as u8 == v)
    }
}

constants! {
    /// Process state bits of [`Health`].
    pub mod health_flags: u32 {
        /// The process's main loop is running.
        RUNNING = 1 << 0;
        /// An input is stale.
        INPUT_STALE = 1 << 1;
        /// The gait controller is in its safe behaviour.
        SAFE_MODE = 1 << 2;
        /// The deadline contract is being broken.
        DEADLINE_TROUBLE = 1 << 3;
        /// The hardware reports a fault (IMU: a DIAG_STAT fault bit; the word is in the counters).
        HARDWARE_FAULT = 1 << 4;
        /// The process's output cannot be written (the recorder: a full disk, an I/O error).
        IO_FAULT = 1 << 5;
    }
}

/// Health of one process, 10 Hz and on every change.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.Health.v5")]
pub struct Health {
    pub header: Header,
    /// `Role as u8`.
    pub role: u8,
    /// The reason of the latest rejected input: a [`RejectReason`] index + 1 (0: none yet).
    pub last_reject_reason: u8,
    pub _pad: [u8; 2],
    /// Bits of [`health_flags`].
    pub flags: u32,
    /// Main-loop cycles since start.
    pub cycles: u64,
    /// Samples published since start (main output).
    pub published: u64,
    /// Input samples rejected (bad values, bad stamps, bad sequence numbers) since start.
    pub rejected_inputs: u64,
    /// Input deadline misses since start.
    pub deadline_misses: u64,
    /// Compute budget overruns since start.
    pub overruns: u64,
    /// Dead nodes swept since start.
    pub dead_nodes_swept: u64,
    /// The role's own counters, by role: read and written through [`Health::counters`] and
    /// [`Health::set_counters`] ([`RoleCounters`]), never by position.
    role_words: [u64; ROLE_WORDS],
    /// Latency percentiles over the last report window, ns: p50, p99, p999, max.
    pub latency_ns: [u64; 4],
    /// Cycle/compute-time percentiles over the last report window, ns: p50, p99, p999, max.
    pub compute_ns: [u64; 4],
    /// Rejected inputs since start, by [`RejectReason::index`]; they sum to `rejected_inputs`.
    pub rejected_by_reason: [u64; reject_reason::COUNT],
}

/// Words of [`Health`] that carry the role's own counters.
const ROLE_WORDS: usize = 6;

/// Defines a role's counters struct and, from the same list, the order its fields take in
/// [`Health`]'s role words (`NAMES`), so the wire order and the names never drift apart.
macro_rules! role_counters {
    ($(#[$m:meta])* $name:ident { $($(#[$fm:meta])* $field:ident),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
        pub struct $name {
            $($(#[$fm])* pub $field: u64,)+
        }

        impl $name {
            /// The counters' names in the order of [`Health`]'s role words.
            pub const NAMES: &'static [&'static str] = &[$(stringify!($field)),+];

            fn to_words(self) -> [u64; ROLE_WORDS] {
                let mut w = [0; ROLE_WORDS];
                let mut i = 0;
                $(w[i] = self.$field; i += 1;)+
                let _ = i;
                w
            }

            fn from_words(w: [u64; ROLE_WORDS]) -> Self {
                let mut i = 0;
                $(let $field = w[i]; i += 1;)+
                let _ = i;
                Self { $($field),+ }
            }
        }

        const _: () = assert!($name::NAMES.len() <= ROLE_WORDS);
    };
}

role_counters! {
    /// `health/sim`'s own counters.
    SimCounters {
        /// Lapses of `command` past `sim.command_timeout_ms`, each sending the simulated
        /// actuators to their safe state.
        command_timeouts,
    }
}

role_counters! {
    /// `health/imu`'s own counters.
    ImuCounters {
        /// The last DIAG_STAT word read (0: no fault bit).
        diag_stat,
        /// SPI transfers retried.
        retried_transfers,
        /// Reads that found no new sample.
        stale_reads,
        /// Alarm bits seen set.
        alarms,
        /// Bad samples published on purpose (`fault_injection.imu_bad_sample_probability`, a
        /// test hook; 0 on the robot).
        injected_bad_samples,
    }
}

role_counters! {
    /// `health/mocap`'s own counters.
    MocapCounters {
        /// Frames taken in, before the fit (source `udp`: with a fresh frame number; `replay`:
        /// read from the file); a fit refused is counted in `rejected_by_reason` (`bad_fit`).
        accepted,
        /// Frames lost (gaps in the sender's frame numbers).
        lost,
        /// Frames dropped as late (reordered) or duplicate.
        late,
        /// Sender restarts seen (its frame numbers starting again).
        sender_restarts,
        /// Source `file`: frames in the file (the replay ends at this many accepted).
        frames_in_file,
    }
}

role_counters! {
    /// `health/estimator`'s own counters.
    EstimatorCounters {
        /// State resets from motion capture.
        resets,
        /// Measurements refused by the filter's innovation gate.
        gate_rejections,
        /// Gaps in the IMU's sequence numbers.
        seq_gaps,
        /// IMU samples flagged saturated (fused with inflated noise).
        saturated_samples,
        /// Times the filter's own state failed its check and the filter was started again.
        numeric_faults,
        /// Good motion-capture frames passed over while the IMU was silent: only the newest
        /// is held, to start from when the IMU comes back (a stale pose cannot be fused).
        mocap_superseded,
    }
}

role_counters! {
    /// `health/gait`'s own counters.
    GaitCounters {
        /// Strides completed.
        strides,
        /// Entries into the safe behaviour.
        safe_entries,
        /// Falls detected.
        falls,
    }
}

role_counters! {
    /// `health/record`'s own counters (`published` counts the messages written).
    RecordCounters {
        /// Samples the publishers sent that the recorder never saw (gaps in their sequence
        /// numbers: its subscriber buffer overflowed, or the publisher restarted mid-gap).
        lost_in_gaps,
        /// Samples received but dropped because the writer thread was behind (its queue full).
        queue_drops,
        /// Samples received but not written because the file could not be (full disk, I/O
        /// error); each such failure also sets `IO_FAULT` until a chunk reaches the disk again.
        unwritten,
        /// I/O errors (opening, writing, flushing or closing a file).
        io_errors,
        /// Files opened (rotation by size and duration).
        files,
    }
}

role_counters! {
    /// `health/view`'s own counters (`published` counts the messages sent to clients).
    ViewCounters {
        /// Clients connected now.
        clients,
        /// Their subscriptions now.
        subscriptions,
        /// Messages dropped because a client's queue was full (a slow client).
        dropped,
        /// Clients that connected since start.
        connections,
        /// Connections refused or ended by an error (a bad handshake, a broken socket).
        connection_errors,
    }
}

role_counters! {
    /// `health/bridge`'s own counters (`published` counts the messages put to Zenoh).
    BridgeCounters {
        /// Messages lost in the bridge's own queues: dropped by a full one, the oldest first
        /// (outbound: the network does not take what is put; inbound: frames come faster
        /// than the bus side publishes them), refused by the bus (inbound), or discarded
        /// while a client's session waits for its router. (Zenoh's own drops under
        /// congestion are not reported to the putter: they are not in here.)
        dropped,
        /// Samples the bus's publishers sent that the bridge's subscribers never saw (gaps
        /// in their sequence numbers: the bridge's own bus side was behind, a host that did
        /// not run it for longer than a subscriber buffer lasts, or a publisher restarted).
        lost_in_gaps,
        /// Inbound messages received from Zenoh (motion capture).
        in_received,
        /// Inbound messages refused: not decodable as their type, or the wrong size.
        in_refused,
        /// Puts that Zenoh refused (an error from the session).
        put_errors,
        /// Zenoh peers (or routers) connected now.
        peers,
    }
}

/// The role-specific part of [`Health`], one variant per role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoleCounters {
    Sim(SimCounters),
    Imu(ImuCounters),
    Mocap(MocapCounters),
    Estimator(EstimatorCounters),
    Gait(GaitCounters),
    Record(RecordCounters),
    View(ViewCounters),
    Bridge(BridgeCounters),
}

impl RoleCounters {
    /// The role these counters belong to.
    pub fn role(&self) -> Role {
        match self {
            Self::Sim(_) => Role::Sim,
            Self::Imu(_) => Role::Imu,
            Self::Mocap(_) => Role::Mocap,
            Self::Estimator(_) => Role::Estimator,
            Self::Gait(_) => Role::Gait,
            Self::Record(_) => Role::Record,
            Self::View(_) => Role::View,
            Self::Bridge(_) => Role::Bridge,
        }
    }

    /// The counters' values in the order of [`RoleCounters::names`] (the words past the
    /// role's names are 0).
    pub fn values(&self) -> [u64; ROLE_WORDS] {
        self.to_words()
    }

    /// The names of `role`'s counters, in the order of [`Health`]'s role words.
    pub fn names(role: Role) -> &'static [&'static str] {
        match role {
            Role::Sim => SimCounters::NAMES,
            Role::Imu => ImuCounters::NAMES,
            Role::Mocap => MocapCounters::NAMES,
            Role::Estimator => EstimatorCounters::NAMES,
            Role::Gait => GaitCounters::NAMES,
            Role::Record => RecordCounters::NAMES,
            Role::View => ViewCounters::NAMES,
            Role::Bridge => BridgeCounters::NAMES,
        }
    }

    fn to_words(self) -> [u64; ROLE_WORDS] {
        match self {
            Self::Sim(c) => c.to_words(),
            Self::Imu(c) => c.to_words(),
            Self::Mocap(c) => c.to_words(),
            Self::Estimator(c) => c.to_words(),
            Self::Gait(c) => c.to_words(),
            Self::Record(c) => c.to_words(),
            Self::View(c) => c.to_words(),
            Self::Bridge(c) => c.to_words(),
        }
    }

    fn from_words(role: Role, w: [u64; ROLE_WORDS]) -> Self {
        match role {
            Role::Sim => Self::Sim(SimCounters::from_words(w)),
            Role::Imu => Self::Imu(ImuCounters::from_words(w)),
            Role::Mocap => Self::Mocap(MocapCounters::from_words(w)),
            Role::Estimator => Self::Estimator(EstimatorCounters::from_words(w)),
            Role::Gait => Self::Gait(GaitCounters::from_words(w)),
            Role::Record => Self::Record(RecordCounters::from_words(w)),
            Role::View => Self::View(ViewCounters::from_words(w)),
            Role::Bridge => Self::Bridge(BridgeCounters::from_words(w)),
        }
    }
}

impl Health {
    /// A record of `role` with its counters at zero.
    pub fn of(role: Role) -> Self {
        Self {
            role: role as u8,
            ..Default::default()
        }
    }

    /// The sender's role (`None`: a `role` byte no role has).
    pub fn role(&self) -> Option<Role> {
        Role::from_u8(self.role)
    }

    /// The role's own counters (`None`: an unknown role byte).
    pub fn counters(&self) -> Option<RoleCounters> {
        self.role()
            .map(|r| RoleCounters::from_words(r, self.role_words))
    }

    /// Sets the role's own counters, and the role with them.
    pub fn set_counters(&mut self, c: RoleCounters) {
        self.role = c.role() as u8;
        self.role_words = c.to_words();
    }

    /// The estimator's counters (zero for another role's record).
    pub fn estimator(&self) -> EstimatorCounters {
        match self.counters() {
            Some(RoleCounters::Estimator(c)) => c,
            _ => EstimatorCounters::default(),
        }
    }

    /// The IMU reader's counters (zero for another role's record).
    pub fn imu(&self) -> ImuCounters {
        match self.counters() {
            Some(RoleCounters::Imu(c)) => c,
            _ => ImuCounters::default(),
        }
    }

    /// The motion-capture receiver's counters (zero for another role's record).
    pub fn mocap(&self) -> MocapCounters {
        match self.counters() {
            Some(RoleCounters::Mocap(c)) => c,
            _ => MocapCounters::default(),
        }
    }

    /// The gait controller's counters (zero for another role's record).
    pub fn gait(&self) -> GaitCounters {
        match self.counters() {
            Some(RoleCounters::Gait(c)) => c,
            _ => GaitCounters::default(),
        }
    }

    /// The live view's counters (zero for another role's record).
    pub fn view(&self) -> ViewCounters {
        match self.counters() {
            Some(RoleCounters::View(c)) => c,
            _ => ViewCounters::default(),
        }
    }

    /// The bridge's counters (zero for another role's record).
    pub fn bridge(&self) -> BridgeCounters {
        match self.counters() {
            Some(RoleCounters::Bridge(c)) => c,
            _ => BridgeCounters::default(),
        }
    }

    /// The recorder's counters (zero for another role's record).
    pub fn record(&self) -> RecordCounters {
        match self.counters() {
            Some(RoleCounters::Record(c)) => c,
            _ => RecordCounters::default(),
        }
    }
}

/// The estimator's aiding sources as `estimator/aiding` carries them: how many there are and
/// their names by index (the filter's `AidSource` order).
pub mod aid_source {
    pub const COUNT: usize = 7;
    pub const NAMES: [&str; COUNT] = [
        "mocap_attitude",
        "mocap_position",
        "stance_leg",
        "gravity",
        "magnetometer",
        "zero_velocity",
        "zero_rate",
    ];
}

constants! {
    /// What became of an aiding source's last measurement ([`AidRecord::last_outcome`]).
    pub mod aid_outcome: u8 {
        NONE = 0;
        FUSED = 1;
        GATED = 2;
        SINGULAR = 3;
        NOT_APPLICABLE = 4;
    }
}

/// One aiding source's status record (the filter's `AidStatus` on the wire).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.AidRecord.v1")]
pub struct AidRecord {
    /// An [`aid_outcome`] value.
    pub last_outcome: u8,
    /// How many elements of `innovation` the last measurement had (0: not computed).
    pub innovation_dim: u8,
    pub _pad: [u8; 6],
    /// The last measurement's innovation z − h(x), in the source's units.
    pub innovation: [f64; 3],
    /// Its normalised innovation squared (NaN when not computed).
    pub nis: f64,
    /// Measurements by outcome since the filter (re)started.
    pub fused: u64,
    pub gated: u64,
    pub singular: u64,
    pub not_applicable: u64,
    /// The filter's state time when the last measurement was fused: the time of validity of
    /// the IMU sample of that cycle (for motion capture, fused in the past, the cycle at the
    /// frame's stamp), CLOCK_MONOTONIC ns; 0: none fused yet.
    pub last_fused_ns: u64,
}

impl Default for AidRecord {
    /// No measurement yet: outcome none, NIS not computed (NaN).
    fn default() -> Self {
        Self {
            last_outcome: aid_outcome::NONE,
            innovation_dim: 0,
            _pad: [0; 6],
            innovation: [0.0; 3],
            nis: f64::NAN,
            fused: 0,
            gated: 0,
            singular: 0,
            not_applicable: 0,
            last_fused_ns: 0,
        }
    }
}

/// The estimator's aiding status, one record per source (`estimator/aiding`, handed over
/// with each health record; stamped when the loop hands it over).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.AidingStatus.v2")]
pub struct AidingStatus {
    pub header: Header,
    /// By [`aid_source`] index.
    pub sources: [AidRecord; aid_source::COUNT],
}

/// Why an input was rejected; [`RejectReason::index`] is its place in
/// [`Health::rejected_by_reason`] (the wire keeps counts by index).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum RejectReason {
    /// NaN or ±Inf in a value.
    NonFinite = 0,
    /// A stamp not after the previous sample's.
    StampNotIncreasing = 1,
    /// A stamp ahead of the receiver's clock (a jump forward).
    StampInFuture = 2,
    /// The sequence number of the previous sample again.
    DuplicateSeq = 3,
    /// A value outside what the sensor or the model can produce.
    OutOfRange = 4,
    /// Rejected by the filter's chi-square innovation gate (an outlier: a jump, a swap).
    Gated = 5,
    /// A motion-capture rigid-body fit with too large a residual, or too few markers.
    BadFit = 6,
    /// Undecodable: a receive error, a malformed packet or record.
    Malformed = 7,
    /// The sensor itself flagged the sample (an IMU sample `SENSOR_ERROR`: a DIAG_STAT
    /// fault of the part).
    SensorFault = 8,
    /// From a source that is not configured: a packet from an address not in
    /// `mocap.allowed_sources`, a rigid body other than `mocap.rigid_body_id`.
    ForeignSource = 9,
    /// A motion-capture stream whose motion disagrees with the IMU's over the
    /// re-initialisation window: it would take over the state, so it is not obeyed.
    Inconsistent = 10,
    /// A motion-capture frame older than the estimator's history of past cycles: it can no
    /// longer be fused at its own time, and fused now it would pull the state to a past pose.
    TooLate = 11,
}

impl RejectReason {
    /// Every reason, in index order.
    pub const ALL: [Self; reject_reason::COUNT] = [
        Self::NonFinite,
        Self::StampNotIncreasing,
        Self::StampInFuture,
        Self::DuplicateSeq,
        Self::OutOfRange,
        Self::Gated,
        Self::BadFit,
        Self::Malformed,
        Self::SensorFault,
        Self::ForeignSource,
        Self::Inconsistent,
        Self::TooLate,
    ];

    /// Its index into [`Health::rejected_by_reason`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The reason at an index of [`Health::rejected_by_reason`].
    pub fn from_index(i: usize) -> Option<Self> {
        Self::ALL.get(i).copied()
    }

    /// Its name in reports and JSON.
    pub const fn name(self) -> &'static str {
        reject_reason::NAMES[self as usize]
    }
}

/// The wire's view of [`RejectReason`]: how many there are and their names by index.
pub mod reject_reason {
    pub const COUNT: usize = 12;
    pub const NAMES: [&str; COUNT] = [
        "non_finite",
        "stamp_not_increasing",
        "stamp_in_future",
        "duplicate_seq",
        "out_of_range",
        "gated",
        "bad_fit",
        "malformed",
        "sensor_fault",
        "foreign_source",
        "inconsistent",
        "too_late",
    ];
}

/// Counts rejected inputs by reason (what a process puts in its [`Health`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections {
    pub by_reason: [u64; reject_reason::COUNT],
    /// Last reason + 1 (0: none).
    pub last: u8,
}

impl Rejections {
    pub fn count(&mut self, reason: RejectReason) {
        if let Some(c) = self.by_reason.get_mut(reason.index()) {
            *c += 1;
            self.last = reason as u8 + 1;
        }
    }

    /// Rejections of one reason.
    pub fn of(&self, reason: RejectReason) -> u64 {
        self.by_reason[reason.index()]
    }

    pub fn total(&self) -> u64 {
        self.by_reason.iter().sum()
    }

    /// Copies the counts into a health sample.
    pub fn fill(&self, h: &mut Health) {
        h.rejected_inputs = self.total();
        h.rejected_by_reason = self.by_reason;
        h.last_reject_reason = self.last;
    }
}

/// Ground-truth of the simulated robot (sim only).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("quadstate.SimTruth.v1")]
pub struct SimTruth {
    pub header: Header,
    pub world_from_body: [f64; 4],
    pub pos_world_m: [f64; 3],
    pub vel_world_mps: [f64; 3],
    pub acc_world_mps2: [f64; 3],
    /// Angular rate, body frame, rad/s.
    pub gyro_body_radps: [f64; 3],
    /// Pitch angle (about +y), rad.
    pub pitch_rad: f64,
    /// Foot positions per leg pair, world frame x, z, m.
    pub foot_world_m: [[f64; 2]; 2],
    /// Leg joint readings as the leg's encoders see them: angle relative to the body's −z
    /// axis (rad), its rate (rad/s), hip-to-foot length (m) and its rate (m/s).
    pub leg_angle_body_rad: [f64; 2],
    pub leg_angle_rate_body_radps: [f64; 2],
    pub leg_length_m: [f64; 2],
    pub leg_length_rate_mps: [f64; 2],
    pub contact: [u8; 2],
    /// 1 while the body is on the floor (a fall).
    pub fallen: u8,
    pub _pad: [u8; 5],
}

// Pin every layout: a change here means a new `.vN` in the type name.
const _: () = assert!(core::mem::size_of::<Header>() == 24);
const _: () = assert!(core::mem::size_of::<ImuSample>() == 24 + 48 + 8 + 8);
const _: () = assert!(core::mem::size_of::<MocapSample>() == 24 + 8 + 24 + 32 + 8 + 8 + 288);
const _: () = assert!(core::mem::size_of::<LegState>() == 24 + 5 * 16 + 8);
const _: () = assert!(core::mem::size_of::<LegCommand>() == 24 + 16 + 3 * 16 + 8);
const _: () = assert!(core::mem::size_of::<StateEstimate>() == 24 + 32 + 5 * 24 + 120 + 24 + 16);
const _: () = assert!(
    core::mem::size_of::<Health>() == 24 + 8 + 6 * 8 + 48 + 32 + 32 + 8 * reject_reason::COUNT
);
const _: () = assert!(core::mem::size_of::<AidRecord>() == 8 + 24 + 8 + 5 * 8);
const _: () = assert!(core::mem::size_of::<AidingStatus>() == 24 + 7 * 80);
const _: () = assert!(core::mem::size_of::<SimTruth>() == 24 + 32 + 4 * 24 + 8 + 32 + 4 * 16 + 8);
const _: () = assert!(core::mem::align_of::<ImuSample>() == 8);
const _: () = assert!(core::mem::align_of::<StateEstimate>() == 8);

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;
    use std::string::ToString;

    fn name_of<T: ZeroCopySend>() -> std::string::String {
        // SAFETY: type_name only reads a static string.
        unsafe { <T as ZeroCopySend>::type_name() }.to_string()
    }

    #[test]
    fn every_sample_type_name_carries_a_version() {
        let names = [
            name_of::<Header>(),
            name_of::<ImuSample>(),
            name_of::<MocapSample>(),
            name_of::<LegState>(),
            name_of::<LegCommand>(),
            name_of::<StateEstimate>(),
            name_of::<Health>(),
            name_of::<SimTruth>(),
            name_of::<AidRecord>(),
            name_of::<AidingStatus>(),
        ];
        for n in &names {
            assert!(n.starts_with("quadstate."), "{n}");
            let version = n.rsplit('.').next().unwrap_or("");
            assert!(
                version.starts_with('v') && version[1..].parse::<u32>().is_ok(),
                "{n}"
            );
        }
    }

    #[test]
    fn every_sample_is_eight_byte_aligned_and_padded_to_a_multiple_of_eight() {
        fn check<T>() {
            assert_eq!(core::mem::align_of::<T>(), 8);
            assert_eq!(core::mem::size_of::<T>() % 8, 0);
        }
        check::<Header>();
        check::<ImuSample>();
        check::<MocapSample>();
        check::<LegState>();
        check::<LegCommand>();
        check::<StateEstimate>();
        check::<Health>();
        check::<SimTruth>();
        check::<AidingStatus>();
    }

    #[test]
    fn header_is_the_first_field_of_every_sample() {
        let imu = ImuSample::default();
        let base = &imu as *const _ as usize;
        assert_eq!(&imu.header as *const _ as usize, base);
        let est = StateEstimate::default();
        assert_eq!(&est.header as *const _ as usize, &est as *const _ as usize);
    }

    #[test]
    fn an_estimate_with_a_nan_or_a_zero_quaternion_is_not_finite() {
        let good = StateEstimate {
            world_from_body: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        assert!(good.is_finite());
        assert!(
            !StateEstimate::default().is_finite(),
            "[0, 0, 0, 0] is no rotation"
        );
        let mut bad = good;
        bad.vel_world_mps[2] = f64::NAN;
        assert!(!bad.is_finite());
        let mut bad = good;
        bad.gyro_body_radps[0] = f64::INFINITY;
        assert!(!bad.is_finite());
    }

    #[test]
    fn roles_round_trip_through_their_names() {
        for r in Role::ALL {
            assert_eq!(Role::from_name(r.name()), Some(r));
        }
        assert_eq!(Role::from_name("nope"), None);
    }

    #[test]
    fn each_role_reads_back_the_counters_it_wrote_and_another_role_reads_zero() {
        let cases = [
            RoleCounters::Sim(SimCounters {
                command_timeouts: 9,
            }),
            RoleCounters::Imu(ImuCounters {
                diag_stat: 0x20,
                retried_transfers: 2,
                stale_reads: 3,
                alarms: 4,
                injected_bad_samples: 5,
            }),
            RoleCounters::Mocap(MocapCounters {
                accepted: 1,
                lost: 2,
                late: 3,
                sender_restarts: 4,
                frames_in_file: 5,
            }),
            RoleCounters::Estimator(EstimatorCounters {
                resets: 1,
                gate_rejections: 2,
                seq_gaps: 3,
                saturated_samples: 4,
                numeric_faults: 5,
                mocap_superseded: 6,
            }),
            RoleCounters::Gait(GaitCounters {
                strides: 7,
                safe_entries: 1,
                falls: 2,
            }),
        ];
        for c in cases {
            let mut h = Health::default();
            h.set_counters(c);
            assert_eq!(h.role(), Some(c.role()));
            assert_eq!(h.counters(), Some(c));
        }
        let mut gait = Health::of(Role::Gait);
        gait.set_counters(cases[4]);
        assert_eq!(gait.estimator(), EstimatorCounters::default());
        assert_eq!(gait.gait().strides, 7);
        let unknown = Health {
            role: 99,
            ..Default::default()
        };
        assert_eq!(unknown.counters(), None);
    }
}
