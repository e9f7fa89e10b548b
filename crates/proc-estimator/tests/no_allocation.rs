//! The estimator's steady state allocates nothing on the heap: a counting global allocator
//! watches a second of cycles (IMU, motion capture with delayed fusion, legs) after warm-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use quadstate_proc_estimator::workload::run_cycle;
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
    // Motion capture 4 ms late: fused in the past, re-propagated; both legs in stance.
    assert!(run_cycle(e, k, [1, 1]).is_some());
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
