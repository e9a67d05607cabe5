//! Shared fixtures of the plant's integration tests: the shipped machine TOML and small
//! scenario runners in simulated time.
#![allow(dead_code)]

use plant::{Inputs, MachineTables, Outputs, Physics};

/// The shipped `configs/excavator-22t.toml`.
pub fn tables() -> MachineTables {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/excavator-22t.toml");
    MachineTables::load(&path).expect("shipped machine TOML loads")
}

pub fn physics() -> Physics {
    let t = tables();
    Physics::new(&t.plant, &t.kinematics).expect("physics from the shipped TOML")
}

pub const LOW: f64 = 1150.0;
pub const HIGH: f64 = 1750.0;

/// Holds `pose` with `payload_kg`, valves closed, engine at `rpm`, for `settle_s`.
pub fn settled(pose_deg: [f64; 3], payload_kg: f64, rpm: f64, settle_s: f64) -> Physics {
    let mut ph = physics();
    ph.reset(pose_deg.map(f64::to_radians), payload_kg);
    run(&mut ph, [0.0; 3], rpm, settle_s, |_| false);
    ph.reset_energy();
    ph
}

/// Steps with constant inputs until `stop` or `max_s`; returns the simulated time taken.
pub fn run(
    ph: &mut Physics,
    valves: [f64; 3],
    rpm: f64,
    max_s: f64,
    mut stop: impl FnMut(&Outputs) -> bool,
) -> f64 {
    let dt = ph.dt();
    let inputs = Inputs {
        valves,
        engine_speed_rpm: rpm,
    };
    let t0 = ph.outputs().time_s;
    let n = (max_s / dt).round() as usize;
    for _ in 0..n {
        ph.step(&inputs, dt);
        if stop(ph.outputs()) {
            break;
        }
    }
    ph.outputs().time_s - t0
}

pub fn deg(x: f64) -> f64 {
    x.to_degrees()
}
