//! Loading the machine TOML: the shipped file is valid; unknown keys, NaN, out-of-range
//! values and missing files fail with errors that name the field (or file) and the value.

use plant::{Error, MachineTables};

fn shipped() -> String {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/excavator-22t.toml");
    std::fs::read_to_string(path).unwrap()
}

#[test]
fn shipped_file_loads_and_physics_builds() {
    let t = MachineTables::from_toml_str(&shipped()).unwrap();
    plant::Physics::new(&t.plant, &t.kinematics).unwrap();
    plant::SimulatedMachine::new(&t).unwrap();
}

#[test]
fn unknown_key_is_rejected_with_its_name() {
    let text = shipped().replace("[plant.pump]\n", "[plant.pump]\nmax_pressure_bar = 350.0\n");
    let e = MachineTables::from_toml_str(&text).unwrap_err().to_string();
    assert!(e.contains("max_pressure_bar"), "{e}");
}

#[test]
fn nan_and_out_of_range_name_the_path_and_value() {
    let text = shipped().replace(
        "dead_zone = 0.2              # [D] notes",
        "dead_zone = nan              # [D] notes",
    );
    let e = MachineTables::from_toml_str(&text).unwrap_err();
    assert!(matches!(e, Error::Config { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("plant.valves.swing.dead_zone") && msg.contains("NaN"),
        "{msg}"
    );

    let text = shipped().replace("max_displacement_cc = 238.0", "max_displacement_cc = -5.0");
    let msg = MachineTables::from_toml_str(&text).unwrap_err().to_string();
    assert!(
        msg.contains("plant.pump.max_displacement_cc") && msg.contains("-5"),
        "{msg}"
    );
}

#[test]
fn initial_pose_outside_the_stroke_is_rejected() {
    let text = shipped().replace("boom_deg = 35.0", "boom_deg = 80.0");
    let t = MachineTables::from_toml_str(&text).unwrap();
    let msg = plant::Physics::new(&t.plant, &t.kinematics)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("plant.initial.boom_deg") && msg.contains("80"),
        "{msg}"
    );
}

#[test]
fn missing_file_names_the_path() {
    let e = MachineTables::load(std::path::Path::new("/nonexistent/machine.toml")).unwrap_err();
    assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("/nonexistent/machine.toml"));
}
