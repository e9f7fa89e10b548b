//! A synthetic 1 kHz workload for timing and checking the estimator: the inputs of cycle k of
//! a robot standing still at 0.32 m, with legs every cycle and a motion-capture frame every
//! other cycle, 4 ms late (so it is fused in the past and the later cycles are re-run).
//! The cost benchmarks, the allocation test and `examples/cycles` share it, so they all run
//! the same cycle.

use quadstate_messages::{Header, ImuSample, LegState, MocapSample, StateEstimate, GRAVITY_MPS2};

use crate::Estimator;

/// Motion-capture latency of the workload, ns.
pub const MOCAP_LATENCY_NS: u64 = 4_000_000;

/// What the estimator receives on cycle k, in delivery order: the frame (every other
/// cycle), the legs, then the IMU sample.
#[derive(Debug, Clone, Copy)]
pub struct CycleInputs {
    pub mocap: Option<MocapSample>,
    pub legs: LegState,
    pub imu: ImuSample,
}

/// The inputs of cycle `k` with the stance pattern `contact`.
pub fn cycle_inputs(k: u64, contact: [u8; 2]) -> CycleInputs {
    let t = 1_000_000_000 + k * 1_000_000;
    let h = |seq| Header {
        seq,
        stamp_ns: t,
        sent_ns: t,
    };
    let mocap = (k % 2 == 0).then(|| MocapSample {
        header: Header {
            stamp_ns: t - MOCAP_LATENCY_NS,
            ..h(k / 2 + 1)
        },
        pos_world_m: [0.0, 0.0, 0.32],
        world_from_body: [1.0, 0.0, 0.0, 0.0],
        ..Default::default()
    });
    CycleInputs {
        mocap,
        legs: LegState {
            header: h(k + 1),
            length_m: [0.322; 2],
            contact,
            ..Default::default()
        },
        imu: ImuSample {
            header: h(k + 1),
            accel_mps2: [0.0, 0.0, GRAVITY_MPS2],
            ..Default::default()
        },
    }
}

/// Cycle `k` as the process runs it: the frame and the legs offered, then one step.
pub fn run_cycle(e: &mut Estimator, k: u64, contact: [u8; 2]) -> Option<StateEstimate> {
    let inputs = cycle_inputs(k, contact);
    if let Some(m) = inputs.mocap {
        e.offer_mocap(m);
    }
    e.offer_legs(inputs.legs);
    e.step(&inputs.imu)
}
