//! The estimator's steady state allocates nothing on the heap: a counting global allocator
//! watches a second of cycles (IMU, motion capture with delayed fusion, legs) after warm-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use quadstate_messages::{Header, ImuSample, LegState, MocapSample, GRAVITY_MPS2};
use quadstate_proc_estimator::Estimator;

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn cycle(e: &mut Estimator, k: u64) -> bool {
    let t = 1_000_000_000 + k * 1_000_000;
    let h = |seq| Header {
        seq,
        stamp_ns: t,
        sent_ns: t,
    };
    if k % 2 == 0 {
        let mut m = MocapSample {
            header: h(k / 2 + 1),
            pos_world_m: [0.0, 0.0, 0.32],
            world_from_body: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        m.header.stamp_ns = t - 4_000_000; // 4 ms latency: fused in the past, re-propagated
        e.offer_mocap(m);
    }
    e.offer_legs(LegState {
        header: h(k + 1),
        length_m: [0.322; 2],
        contact: [1, 1],
        ..Default::default()
    });
    let imu = ImuSample {
        header: h(k + 1),
        accel_mps2: [0.0, 0.0, GRAVITY_MPS2],
        ..Default::default()
    };
    assert!(e.step(&imu).is_some());
    // The fixed-lag smoother, as the process runs it after each cycle.
    e.smooth_lagged().is_some()
}

#[test]
fn the_estimators_steady_state_does_not_allocate() {
    let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
    for k in 0..1000 {
        cycle(&mut e, k);
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut smoothed = 0;
    for k in 1000..2000 {
        smoothed += usize::from(cycle(&mut e, k));
    }
    // Every 20 ms: the smoother ran in the measured stretch too.
    assert_eq!(smoothed, 50);
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert_eq!(
        after - before,
        0,
        "{} heap allocations in 1000 cycles",
        after - before
    );
}
