//! The live estimator's input order, rebuilt from a recording: what replay feeds the
//! estimator so it computes the estimates the live one published, bit for bit.
//!
//! The live cycle for IMU sample k (`quadstate_proc_estimator::process`): take the queued
//! leg samples, predict with the sample and publish the estimate, apply the cycle's updates,
//! then take the queued motion-capture frames. An estimate carries the sequence numbers of
//! the newest leg sample and motion-capture frame the estimator had accepted when it was
//! made, so:
//! - before estimate k's IMU sample, the leg samples with sequence numbers up to estimate
//!   k's `legs_seq` (those after estimate k−1's);
//! - after it, the frames up to estimate k+1's `mocap_seq` (taken after cycle k);
//! - across an IMU silence the loop re-publishes its last estimate, naming the newest frame
//!   it had taken (the frames cycle k took), and holds only the newest frame that comes
//!   meanwhile, which it offers first when the IMU is back: estimate k+1's `mocap_seq`;
//! - IMU samples with no estimate (refused, or lost from the live estimator's queue) are
//!   not fed.
//!
//! What this cannot rebuild, and so what a replay reports rather than hides: frames lost
//! from the live estimator's own queue, inputs refused by the estimator's clock
//! (`stamp_in_future`), and samples the recording lost.

use quadstate_messages::{ImuSample, LegState, MocapSample, StateEstimate};

use crate::{Captured, Payload};

/// One input to the estimator, in the live order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    Legs(LegState),
    Imu(ImuSample),
    Mocap(MocapSample),
}

/// One estimator run of a recording (a restarted estimator is a new run).
#[derive(Debug, Default)]
pub struct Run {
    pub inputs: Vec<Input>,
    /// The estimates the live estimator published in this run, by cycle (re-publications
    /// during an IMU silence left out), in order.
    pub estimates: Vec<StateEstimate>,
    /// Recorded IMU samples between this run's first and last estimate that have no
    /// estimate (refused live, or lost from the live estimator's queue): not fed.
    pub imu_not_taken: u64,
    /// Estimates whose IMU sample the recording does not have (it lost it): not reproduced.
    pub imu_missing: u64,
}

/// Why a run cannot be rebuilt.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OrderError {
    #[error("the recording has no estimates")]
    NoEstimates,
}

/// The live runs of the estimator in `samples` (a recording's, in file order), each with the
/// inputs it took in the order it took them.
pub fn rebuild(samples: &[Captured]) -> Result<Vec<Run>, OrderError> {
    let mut imu = Vec::new();
    let mut legs = Vec::new();
    let mut mocap = Vec::new();
    // Per run: each cycle's estimate, with the newest frame the re-publications of a silence
    // before it name (the frames the cycle before the silence took).
    let mut runs: Vec<Vec<(StateEstimate, Option<u64>)>> = Vec::new();
    let mut last: Option<StateEstimate> = None;
    let mut silence: Option<u64> = None;
    for c in samples {
        match c.payload {
            Payload::Imu(s) => imu.push(s),
            Payload::Legs(l) => legs.push(l),
            Payload::Mocap(m) => mocap.push(m),
            Payload::Estimate(e) => {
                let restarted = last.is_none_or(|p| e.header.seq <= p.header.seq);
                // A re-publication during an IMU silence repeats the last cycle's state.
                let repeat = last.is_some_and(|p| !restarted && p.imu_seq == e.imu_seq);
                if restarted {
                    runs.push(Vec::new());
                    silence = None;
                }
                last = Some(e);
                if repeat {
                    silence = Some(silence.map_or(e.mocap_seq, |s| s.max(e.mocap_seq)));
                    continue;
                }
                if let Some(r) = runs.last_mut() {
                    r.push((e, silence.take()));
                }
            }
            _ => {}
        }
    }
    if runs.iter().all(|r| r.is_empty()) {
        return Err(OrderError::NoEstimates);
    }
    // Each run takes the streams from where the run before it stopped: inputs that came
    // before its first estimate only set the newest leg sample and frame (a new estimator
    // has no filter yet), as they did live.
    let mut cursor = Cursor::default();
    runs.into_iter()
        .filter(|r| !r.is_empty())
        .map(|cycles| order_run(&imu, &legs, &mocap, cycles, &mut cursor))
        .collect()
}

/// Where the next run starts in each stream.
#[derive(Debug, Default)]
struct Cursor {
    imu: usize,
    legs: usize,
    mocap: usize,
}

fn order_run(
    imu: &[ImuSample],
    legs: &[LegState],
    mocap: &[MocapSample],
    cycles: Vec<(StateEstimate, Option<u64>)>,
    at: &mut Cursor,
) -> Result<Run, OrderError> {
    let mut inputs = Vec::with_capacity(cycles.len() * 3);
    let first = cycles[0].0;
    let mut i = at.imu;
    let mut imu_not_taken = 0u64;
    let mut imu_missing = 0u64;
    // Before the first cycle only the newest frame counts; the frames the estimator took
    // before its first cycle are those it held as newest.
    while at.mocap < mocap.len() && mocap[at.mocap].header.seq <= first.mocap_seq {
        inputs.push(Input::Mocap(mocap[at.mocap]));
        at.mocap += 1;
    }
    for (k, (e, _)) in cycles.iter().enumerate() {
        // After a silence: the loop held only the newest frame, and offers it first.
        if k > 0 {
            if let Some(taken) = cycles[k].1 {
                while at.mocap < mocap.len() && mocap[at.mocap].header.seq < e.mocap_seq {
                    at.mocap += 1;
                }
                if e.mocap_seq > taken
                    && mocap
                        .get(at.mocap)
                        .is_some_and(|m| m.header.seq == e.mocap_seq)
                {
                    inputs.push(Input::Mocap(mocap[at.mocap]));
                    at.mocap += 1;
                }
            }
        }
        while at.legs < legs.len() && legs[at.legs].header.seq <= e.legs_seq {
            inputs.push(Input::Legs(legs[at.legs]));
            at.legs += 1;
        }
        // Samples without an estimate were refused live, or never reached the live
        // estimator (its queue overflowed while it was held off): not fed either way.
        let from = i;
        let mut skipped = 0;
        while i < imu.len() && imu[i].header.seq != e.imu_seq {
            i += 1;
            skipped += 1;
        }
        match imu.get(i) {
            Some(s) => {
                inputs.push(Input::Imu(*s));
                imu_not_taken += skipped;
                i += 1;
            }
            // The recording lost this estimate's sample: the estimate cannot be reproduced
            // (the replay reports it missing), the rest of the run goes on.
            None => {
                i = from;
                imu_missing += 1;
            }
        }
        // The frames taken after this cycle: up to the next cycle's, or, when a silence
        // follows, up to the newest its re-publications name.
        let bound = cycles
            .get(k + 1)
            .map(|(n, silence)| silence.unwrap_or(n.mocap_seq));
        while at.mocap < mocap.len() && bound.is_some_and(|b| mocap[at.mocap].header.seq <= b) {
            inputs.push(Input::Mocap(mocap[at.mocap]));
            at.mocap += 1;
        }
    }
    at.imu = i;
    Ok(Run {
        inputs,
        estimates: cycles.into_iter().map(|(e, _)| e).collect(),
        imu_not_taken,
        imu_missing,
    })
}

/// The fields of an estimate that depend on the live process's timing, not on its inputs:
/// its own sequence number and publish time, the compute time, and the deadline flag.
pub const TIMING_FIELDS: [&str; 2] = ["header", "compute_ns"];

/// The first field in which a replayed estimate differs from the live one, bit for bit,
/// leaving out the timing fields (the header's stamp is compared; its seq and sent_ns are
/// the live publisher's) and the `DEADLINE_TROUBLE` flag. `None`: identical.
pub fn first_difference(live: &StateEstimate, replayed: &StateEstimate) -> Option<&'static str> {
    use quadstate_messages::estimate_flags;
    use quadstate_messages::schema::HasSchema;
    if live.header.stamp_ns != replayed.header.stamp_ns {
        return Some("header.stamp_ns");
    }
    let mask = !estimate_flags::DEADLINE_TROUBLE;
    if live.flags & mask != replayed.flags & mask {
        return Some("flags");
    }
    let (a, b) = (bytemuck::bytes_of(live), bytemuck::bytes_of(replayed));
    StateEstimate::SCHEMA
        .fields
        .iter()
        .filter(|f| !TIMING_FIELDS.contains(&f.name) && f.name != "flags")
        .find(|f| a[f.offset..f.offset + f.size] != b[f.offset..f.offset + f.size])
        .map(|f| f.name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_messages::Header;

    fn h(seq: u64) -> Header {
        Header {
            seq,
            stamp_ns: seq * 1_000_000,
            sent_ns: seq * 1_000_000,
        }
    }

    fn estimate(seq: u64, imu_seq: u64, mocap_seq: u64, legs_seq: u64) -> StateEstimate {
        StateEstimate {
            header: h(seq),
            imu_seq,
            mocap_seq,
            legs_seq,
            ..Default::default()
        }
    }

    #[test]
    fn legs_go_before_their_cycle_and_frames_after_it() {
        let c = |p| Captured {
            rx_ns: 0,
            payload: p,
        };
        let samples = vec![
            c(Payload::Legs(LegState {
                header: h(1),
                ..Default::default()
            })),
            c(Payload::Imu(ImuSample {
                header: h(1),
                ..Default::default()
            })),
            c(Payload::Estimate(estimate(1, 1, 0, 1))),
            c(Payload::Mocap(MocapSample {
                header: h(1),
                ..Default::default()
            })),
            c(Payload::Legs(LegState {
                header: h(2),
                ..Default::default()
            })),
            c(Payload::Imu(ImuSample {
                header: h(2),
                ..Default::default()
            })),
            // The estimator took frame 1 after cycle 1 and legs 2 before cycle 2.
            c(Payload::Estimate(estimate(2, 2, 1, 2))),
            // Re-published during a silence: not a cycle.
            c(Payload::Estimate(estimate(3, 2, 1, 2))),
        ];
        let runs = rebuild(&samples).expect("rebuilds");
        assert_eq!(runs.len(), 1);
        let kinds: Vec<&str> = runs[0]
            .inputs
            .iter()
            .map(|i| match i {
                Input::Legs(_) => "legs",
                Input::Imu(_) => "imu",
                Input::Mocap(_) => "mocap",
            })
            .collect();
        assert_eq!(kinds, ["legs", "imu", "mocap", "legs", "imu"]);
        assert_eq!(runs[0].estimates.len(), 2);
        // The recording lost IMU sample 1: that estimate is not reproducible, the next is.
        let lost: Vec<Captured> = samples
            .iter()
            .filter(|c| !matches!(c.payload, Payload::Imu(s) if s.header.seq == 1))
            .copied()
            .collect();
        let runs = rebuild(&lost).expect("rebuilds without it");
        assert_eq!(runs[0].imu_missing, 1);
        assert_eq!(
            runs[0]
                .inputs
                .iter()
                .filter(|i| matches!(i, Input::Imu(_)))
                .count(),
            1
        );
    }

    #[test]
    fn across_a_silence_only_the_held_frame_is_offered_before_the_next_cycle() {
        let c = |p| Captured {
            rx_ns: 0,
            payload: p,
        };
        let frame = |seq| {
            c(Payload::Mocap(MocapSample {
                header: h(seq),
                ..Default::default()
            }))
        };
        let samples = vec![
            c(Payload::Imu(ImuSample {
                header: h(1),
                ..Default::default()
            })),
            c(Payload::Estimate(estimate(1, 1, 0, 0))),
            frame(1),
            frame(2),
            frame(3),
            frame(4),
            // Silent: cycle 1 had taken frame 1; frames 2 and 3 were overwritten by the hold.
            c(Payload::Estimate(estimate(2, 1, 1, 0))),
            c(Payload::Imu(ImuSample {
                header: h(2),
                ..Default::default()
            })),
            c(Payload::Estimate(estimate(3, 2, 4, 0))),
        ];
        let runs = rebuild(&samples).expect("rebuilds");
        let seqs: Vec<(char, u64)> = runs[0]
            .inputs
            .iter()
            .map(|i| match i {
                Input::Legs(l) => ('l', l.header.seq),
                Input::Imu(s) => ('i', s.header.seq),
                Input::Mocap(m) => ('m', m.header.seq),
            })
            .collect();
        assert_eq!(seqs, [('i', 1), ('m', 1), ('m', 4), ('i', 2)]);
    }

    #[test]
    fn a_restarted_estimator_is_a_run_of_its_own() {
        let c = |p| Captured {
            rx_ns: 0,
            payload: p,
        };
        let samples = vec![
            c(Payload::Imu(ImuSample {
                header: h(1),
                ..Default::default()
            })),
            c(Payload::Estimate(estimate(1, 1, 0, 0))),
            c(Payload::Imu(ImuSample {
                header: h(2),
                ..Default::default()
            })),
            c(Payload::Imu(ImuSample {
                header: h(3),
                ..Default::default()
            })),
            c(Payload::Estimate(estimate(1, 3, 0, 0))),
        ];
        let runs = rebuild(&samples).expect("rebuilds");
        assert_eq!(runs.len(), 2);
        // The second run starts at its first estimate's IMU sample; sample 2 was no one's.
        assert_eq!(runs[1].inputs.len(), 1);
        assert_eq!(rebuild(&samples[..1]).err(), Some(OrderError::NoEstimates));
    }

    #[test]
    fn a_difference_is_named_by_its_field_and_timing_is_left_out() {
        let a = estimate(1, 1, 0, 0);
        let mut b = a;
        b.header.seq = 9;
        b.header.sent_ns += 5;
        b.compute_ns = 77;
        b.flags |= quadstate_messages::estimate_flags::DEADLINE_TROUBLE;
        assert_eq!(first_difference(&a, &b), None);
        b.cov_diag[3] = f64::from_bits(1);
        assert_eq!(first_difference(&a, &b), Some("cov_diag"));
    }
}
