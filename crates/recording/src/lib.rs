//! The recording format of quadstate: every topic of a namespace in MCAP files that the
//! robotics tools open (Foxglove, PlotJuggler, `ros2 bag` with MCAP storage, Python's `mcap`
//! with `mcap-ros2-support`), and that replay reads back bit for bit.
//!
//! Contract:
//! - **Profile `ros2`**: every payload is CDR with a `ros2msg` schema. Each bus topic `t` is
//!   the channel `/t` with the full sample as `quadstate_msgs/msg/<Type>` ([`codec`]: every
//!   field, header included, exact); `imu`, `mocap` and `estimate` also have a standard view
//!   ([`views`]: `/ros/imu`, `/ros/mocap`, `/ros/odometry`).
//! - **Times**: a message's `log_time` is when the recorder received it and its
//!   `publish_time` the sample's `sent_ns`, both CLOCK_MONOTONIC ns; its `sequence` is the
//!   sample's `seq` modulo 2³² (the payload has all 64 bits). The file's `quadstate`
//!   metadata gives the realtime clock's offset to convert them.
//! - **Crash safety**: chunks are compressed in memory and written whole; one is written at
//!   least every flush interval ([`RecordingOptions::flush_ns`]), so a recorder killed by
//!   SIGKILL loses at most that interval and the chunk it was writing out; the file then has
//!   no summary and may end in that chunk cut short, and [`read`] and any linear MCAP reader
//!   read it up to there.
//! - **Rotation** by size and by duration; each file is complete on its own (schemas,
//!   channels, metadata) and closed with the losses counted so far (`quadstate.losses`).
//! - Errors are typed per operation ([`WriteError`], [`ReadError`]).

pub mod cdr;
pub mod codec;
pub mod order;
mod reader;
pub mod tap;

pub mod views;
mod writer;

pub use reader::{read, ReadError, Recording};
pub use writer::{
    civil_utc, Compression, Losses, RecordingOptions, RecordingWriter, TopicLosses, WriteError,
};

use quadstate_bus::topics;
use quadstate_messages::schema::{HasSchema, TypeSchema};
use quadstate_messages::{
    AidingStatus, Health, ImuSample, LegCommand, LegState, MocapSample, Role, SimTruth,
    StateEstimate,
};

/// One sample of any topic, typed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Payload {
    Imu(ImuSample),
    Mocap(MocapSample),
    Legs(LegState),
    Command(LegCommand),
    Estimate(StateEstimate),
    Smoothed(StateEstimate),
    Truth(SimTruth),
    Aiding(AidingStatus),
    Health(Health),
}

/// A sample as the recorder received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Captured {
    /// When the recorder took it from its subscriber, CLOCK_MONOTONIC ns.
    pub rx_ns: u64,
    pub payload: Payload,
}

impl Payload {
    /// The bus topic the sample came on.
    pub fn topic(&self) -> &'static str {
        match self {
            Payload::Imu(_) => topics::IMU.name(),
            Payload::Mocap(_) => topics::MOCAP.name(),
            Payload::Legs(_) => topics::LEGS.name(),
            Payload::Command(_) => topics::COMMAND.name(),
            Payload::Estimate(_) => topics::ESTIMATE.name(),
            Payload::Smoothed(_) => topics::ESTIMATE_SMOOTHED.name(),
            Payload::Truth(_) => topics::SIM_TRUTH.name(),
            Payload::Aiding(_) => topics::ESTIMATOR_AIDING.name(),
            // A record whose role byte no role has is filed under no role's topic.
            Payload::Health(h) => h
                .role()
                .map_or("health/unknown", |r| topics::health(r).name()),
        }
    }

    /// The sample's layout.
    pub fn schema(&self) -> &'static TypeSchema {
        match self {
            Payload::Imu(_) => ImuSample::SCHEMA,
            Payload::Mocap(_) => MocapSample::SCHEMA,
            Payload::Legs(_) => LegState::SCHEMA,
            Payload::Command(_) => LegCommand::SCHEMA,
            Payload::Estimate(_) | Payload::Smoothed(_) => StateEstimate::SCHEMA,
            Payload::Truth(_) => SimTruth::SCHEMA,
            Payload::Aiding(_) => AidingStatus::SCHEMA,
            Payload::Health(_) => Health::SCHEMA,
        }
    }

    pub fn header(&self) -> quadstate_messages::Header {
        match self {
            Payload::Imu(s) => s.header,
            Payload::Mocap(s) => s.header,
            Payload::Legs(s) => s.header,
            Payload::Command(s) => s.header,
            Payload::Estimate(s) | Payload::Smoothed(s) => s.header,
            Payload::Truth(s) => s.header,
            Payload::Aiding(s) => s.header,
            Payload::Health(s) => s.header,
        }
    }

    /// The full-fidelity CDR message, into `buf` (reused).
    pub fn encode_into(&self, buf: Vec<u8>) -> Vec<u8> {
        match self {
            Payload::Imu(s) => codec::encode_into(s, buf),
            Payload::Mocap(s) => codec::encode_into(s, buf),
            Payload::Legs(s) => codec::encode_into(s, buf),
            Payload::Command(s) => codec::encode_into(s, buf),
            Payload::Estimate(s) | Payload::Smoothed(s) => codec::encode_into(s, buf),
            Payload::Truth(s) => codec::encode_into(s, buf),
            Payload::Aiding(s) => codec::encode_into(s, buf),
            Payload::Health(s) => codec::encode_into(s, buf),
        }
    }

    /// The sample of channel `/topic`'s message `data`, or why not (`Ok(None)`: a topic this
    /// version does not know, or a standard view).
    pub fn decode(topic: &str, data: &[u8]) -> Result<Option<Payload>, cdr::CdrError> {
        let Some(t) = topic.strip_prefix('/') else {
            return Ok(None);
        };
        let p = if t == topics::IMU.name() {
            Payload::Imu(codec::decode(data)?)
        } else if t == topics::MOCAP.name() {
            Payload::Mocap(codec::decode(data)?)
        } else if t == topics::LEGS.name() {
            Payload::Legs(codec::decode(data)?)
        } else if t == topics::COMMAND.name() {
            Payload::Command(codec::decode(data)?)
        } else if t == topics::ESTIMATE.name() {
            Payload::Estimate(codec::decode(data)?)
        } else if t == topics::ESTIMATE_SMOOTHED.name() {
            Payload::Smoothed(codec::decode(data)?)
        } else if t == topics::SIM_TRUTH.name() {
            Payload::Truth(codec::decode(data)?)
        } else if t == topics::ESTIMATOR_AIDING.name() {
            Payload::Aiding(codec::decode(data)?)
        } else if Role::ALL.iter().any(|r| topics::health(*r).name() == t) {
            Payload::Health(codec::decode(data)?)
        } else {
            return Ok(None);
        };
        Ok(Some(p))
    }
}

/// The channel topic of a bus topic in a recording (`imu` → `/imu`).
pub fn channel_topic(bus_topic: &str) -> String {
    format!("/{bus_topic}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_of_the_set_has_a_payload_that_decodes_on_its_channel() {
        // One sample of each payload kind, with the health of every role.
        let mut samples = vec![
            Payload::Imu(ImuSample::default()),
            Payload::Mocap(MocapSample::default()),
            Payload::Legs(LegState::default()),
            Payload::Command(LegCommand::default()),
            Payload::Estimate(StateEstimate::default()),
            Payload::Smoothed(StateEstimate::default()),
            Payload::Truth(SimTruth::default()),
            Payload::Aiding(AidingStatus::default()),
        ];
        samples.extend(Role::ALL.iter().map(|r| Payload::Health(Health::of(*r))));
        let covered: Vec<&str> = samples.iter().map(|p| p.topic()).collect();
        for t in topics::all() {
            assert!(
                covered.contains(&t.name),
                "topic {} is not recorded",
                t.name
            );
        }
        for p in samples {
            let topic = channel_topic(p.topic());
            let bytes = p.encode_into(Vec::new());
            let back = Payload::decode(&topic, &bytes)
                .expect("decodes")
                .expect("known topic");
            // Compared as bytes: NaN fields (an unused aiding source's NIS) are not `==`.
            assert_eq!(back.encode_into(Vec::new()), bytes, "{topic}");
            assert_eq!(back.topic(), p.topic());
            assert_eq!(
                p.schema().name,
                topics::all()
                    .iter()
                    .find(|t| t.name == p.topic())
                    .map_or("", |t| t.payload.name)
            );
        }
    }
}
