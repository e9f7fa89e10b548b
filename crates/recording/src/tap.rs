//! A subscriber on every topic of a namespace, typed: what the recorder and the live view
//! take their samples from. Its list is [`Payload`]'s, whose test fails for a bus topic
//! without a payload kind.

use quadstate_bus::{topics, Bus, PortError, Sub, Topic, ZeroCopySend};
use quadstate_messages::Role;
use quadstate_rt::monotonic_now_ns as now_ns;

use crate::Payload;

struct Port<P: core::fmt::Debug + ZeroCopySend + Copy + 'static> {
    sub: Sub<P>,
    wrap: fn(P) -> Payload,
}

impl<P: core::fmt::Debug + ZeroCopySend + Copy + 'static> Port<P> {
    fn open(bus: &Bus, topic: Topic<P>, wrap: fn(P) -> Payload) -> Result<Self, PortError> {
        Ok(Self {
            sub: bus.subscriber(topic)?,
            wrap,
        })
    }

    fn take(&self, f: &mut dyn FnMut(Payload, u64)) -> usize {
        let mut n = 0;
        while let Ok(Some(s)) = self.sub.receive() {
            f((self.wrap)(s), now_ns());
            n += 1;
        }
        n
    }
}

/// Every topic's subscriber (or those of a chosen set).
pub struct Tap {
    imu: Option<Port<quadstate_messages::ImuSample>>,
    mocap: Option<Port<quadstate_messages::MocapSample>>,
    legs: Option<Port<quadstate_messages::LegState>>,
    command: Option<Port<quadstate_messages::LegCommand>>,
    estimate: Option<Port<quadstate_messages::StateEstimate>>,
    smoothed: Option<Port<quadstate_messages::StateEstimate>>,
    truth: Option<Port<quadstate_messages::SimTruth>>,
    aiding: Option<Port<quadstate_messages::AidingStatus>>,
    health: Vec<Port<quadstate_messages::Health>>,
}

impl Tap {
    /// A subscriber on every topic.
    pub fn open(bus: &Bus) -> Result<Self, PortError> {
        Self::open_only(bus, |_| true)
    }

    /// A subscriber on each topic whose name `wanted` takes, and no other: a topic nobody
    /// takes costs its publisher nothing.
    pub fn open_only(bus: &Bus, wanted: impl Fn(&str) -> bool) -> Result<Self, PortError> {
        fn port<P: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
            bus: &Bus,
            topic: Topic<P>,
            wrap: fn(P) -> Payload,
            wanted: &dyn Fn(&str) -> bool,
        ) -> Result<Option<Port<P>>, PortError> {
            if wanted(topic.name()) {
                Port::open(bus, topic, wrap).map(Some)
            } else {
                Ok(None)
            }
        }
        let w: &dyn Fn(&str) -> bool = &wanted;
        let mut health = Vec::new();
        for r in Role::ALL {
            if let Some(p) = port(bus, topics::health(r), Payload::Health, w)? {
                health.push(p);
            }
        }
        Ok(Self {
            imu: port(bus, topics::IMU, Payload::Imu, w)?,
            mocap: port(bus, topics::MOCAP, Payload::Mocap, w)?,
            legs: port(bus, topics::LEGS, Payload::Legs, w)?,
            command: port(bus, topics::COMMAND, Payload::Command, w)?,
            estimate: port(bus, topics::ESTIMATE, Payload::Estimate, w)?,
            smoothed: port(bus, topics::ESTIMATE_SMOOTHED, Payload::Smoothed, w)?,
            truth: port(bus, topics::SIM_TRUTH, Payload::Truth, w)?,
            aiding: port(bus, topics::ESTIMATOR_AIDING, Payload::Aiding, w)?,
            health,
        })
    }

    /// Hands every queued sample, with the time it was taken (CLOCK_MONOTONIC ns), to `f`;
    /// returns how many there were.
    pub fn take_all(&self, f: &mut dyn FnMut(Payload, u64)) -> usize {
        take(&self.imu, f)
            + take(&self.mocap, f)
            + take(&self.legs, f)
            + take(&self.command, f)
            + take(&self.estimate, f)
            + take(&self.smoothed, f)
            + take(&self.truth, f)
            + take(&self.aiding, f)
            + self.health.iter().map(|p| p.take(f)).sum::<usize>()
    }

    /// Every queued sample of the estimator's inputs (IMU, motion capture, legs) only. A
    /// last drain of [`Tap::take_all`] may take an estimate whose IMU sample was published
    /// after that drain took the IMU's queue; this, after it, takes that sample too.
    pub fn take_inputs(&self, f: &mut dyn FnMut(Payload, u64)) -> usize {
        take(&self.imu, f) + take(&self.mocap, f) + take(&self.legs, f)
    }
}

/// Every queued sample of one port, if the tap has it.
fn take<P: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
    p: &Option<Port<P>>,
    f: &mut dyn FnMut(Payload, u64),
) -> usize {
    p.as_ref().map_or(0, |p| p.take(f))
}

/// Samples a tap's subscriber missed, by the sequence numbers each topic's publisher stamps:
/// a jump of more than one is that many lost (its buffer overflowed); a step back is the
/// publisher's restart, which numbers from 1 again, not a loss.
#[derive(Debug, Default)]
pub struct SeqGaps {
    last_seq: std::collections::BTreeMap<&'static str, u64>,
}

impl SeqGaps {
    /// Records `seq` of `topic`; returns how many samples of it were missed just before.
    pub fn lost_before(&mut self, topic: &'static str, seq: u64) -> u64 {
        match self.last_seq.insert(topic, seq) {
            Some(last) if seq > last.saturating_add(1) => seq - last - 1,
            _ => 0,
        }
    }
}

#[cfg(test)]
mod seq_gap_tests {
    use super::SeqGaps;

    #[test]
    fn a_jump_counts_the_missed_samples_and_a_restart_counts_none() {
        let mut g = SeqGaps::default();
        assert_eq!(g.lost_before("imu", 1), 0, "the first sample");
        assert_eq!(g.lost_before("imu", 2), 0);
        assert_eq!(g.lost_before("imu", 6), 3);
        assert_eq!(g.lost_before("estimate", 9), 0, "topics apart");
        assert_eq!(g.lost_before("imu", 1), 0, "the publisher restarted");
        assert_eq!(g.lost_before("imu", 3), 1);
    }
}
