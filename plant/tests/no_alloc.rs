//! The hot paths allocate nothing after construction: `Physics::step`, and the simulated
//! machine's `handle_frame` + `advance_to` (ECUs, codecs, noise). A counting global allocator
//! sees every allocation of this test binary; the test runs single-threaded on its own.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use drivers::Joint;
use plant::{Inputs, MachineTables, Physics, SimulatedMachine};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn tables() -> MachineTables {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/excavator-22t.toml");
    MachineTables::load(&path).unwrap()
}

#[test]
fn physics_and_machine_hot_paths_do_not_allocate() {
    let t = tables();
    let mut ph = Physics::new(&t.plant, &t.kinematics).unwrap();
    let dt = ph.dt();
    let mut machine = SimulatedMachine::new(&t).unwrap();
    let bus = *machine.bus();
    let mut counter = drivers::engine::RollingCounter::default();
    let mut emitted = 0u64;

    let before = ALLOCS.load(Ordering::Relaxed);
    // 10 s with every valve moving over its full range, the relief and end stops included.
    for i in 0..20_000 {
        let s = i as f64 * dt;
        let valves = [(0.7 * s).sin(), (1.3 * s).sin(), -(0.9 * s).sin()];
        ph.step(
            &Inputs {
                valves,
                engine_speed_rpm: 1750.0,
            },
            dt,
        );
        if i == 10_000 {
            ph.set_payload(1500.0);
        }
    }
    let mut now = 0u64;
    for k in 0..500u64 {
        let s = k as f64 * 0.02;
        for (j, joint) in Joint::ALL.into_iter().enumerate() {
            machine.handle_frame(now, &bus.encode_u(joint, (s + j as f64).sin()));
        }
        machine.handle_frame(now, &bus.encode_speed_request(1450.0, counter.next_value()));
        now += 20_000_000;
        machine.advance_to(now, &mut |_f| emitted += 1);
    }
    let after = ALLOCS.load(Ordering::Relaxed);
    assert!(emitted > 3000, "{emitted}");
    assert!(machine.counters().applied >= 2000);
    assert_eq!(after - before, 0, "allocations in the hot paths");
}
