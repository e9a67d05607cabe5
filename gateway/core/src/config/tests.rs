use std::path::Path;

use super::*;

fn configs() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs"))
}

fn machine_text() -> String {
    std::fs::read_to_string(configs().join("excavator-22t.toml")).unwrap()
}

fn parse(text: &str) -> Result<GatewayConfig, ConfigError> {
    GatewayConfig::from_toml_str(text, configs())
}

#[test]
fn shipped_configs_load_and_validate() {
    for f in ["excavator-22t.toml", "demo.toml", "bench-vcan.toml"] {
        let c = GatewayConfig::load(&configs().join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(c.machine.period_ms, 20);
        assert!(c.plant.is_some(), "{f}");
    }
    let demo = GatewayConfig::embedded_demo(configs()).unwrap();
    assert_eq!(demo.transport.kind, TransportKind::InProcess);
    assert!(!demo.link.enabled);
    assert_eq!(demo.task.payload_kg, 1500.0);
    assert_eq!(demo.task.file.as_deref(), Some("tasks/scrap-handling.toml"));
    // The include kept the machine's tables.
    assert_eq!(demo.bus.gateway_address, 0x27);
    assert_eq!(demo.logging.compression, Compression::Zstd);
    assert!(demo.source.merged_text.contains("[machine]"));
    let bench = GatewayConfig::load(&configs().join("bench-vcan.toml")).unwrap();
    assert_eq!(bench.transport.interface, "vcan0");
    assert_eq!(
        bench.resolve_path(&bench.link.key_file),
        configs().join("bench-link.key")
    );
}

#[test]
fn calibration_agrees_with_the_simulated_machine() {
    // The gateway's mount offsets are its calibration; the plant's are the truth. In the
    // shipped file they agree, so the simulated machine reads true angles.
    let c = GatewayConfig::load(&configs().join("excavator-22t.toml")).unwrap();
    let p = c.plant.as_ref().unwrap();
    assert_eq!(
        c.sensors.boom_mount_offset_deg,
        p.sensors.boom_inclinometer.mount_offset_deg
    );
    assert_eq!(
        c.sensors.arm_mount_offset_deg,
        p.sensors.arm_inclinometer.mount_offset_deg
    );
    for j in 0..3 {
        assert_eq!(
            c.machine.valve_dead_zone[j],
            [
                p.valves.swing.dead_zone,
                p.valves.boom.dead_zone,
                p.valves.arm.dead_zone
            ][j]
        );
    }
}

#[test]
fn unknown_keys_fail_at_every_level_with_the_key_named() {
    for (table, key) in [
        ("[machine]", "colour"),
        ("[safety.reset]", "speed"),
        ("[workspace.cab_keep_out]", "w_m"),
        ("[collect.closed_loop]", "x"),
        ("[live]", "port"),
    ] {
        let t = machine_text().replacen(table, &format!("{table}\n{key} = 1"), 1);
        let e = parse(&t).unwrap_err().to_string();
        assert!(e.contains(key), "{table}: {e}");
    }
    let e = parse(&format!("{}\n[bogus]\na = 1\n", machine_text()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bogus"), "{e}");
}

#[test]
fn errors_name_the_field_path_and_the_value() {
    let cases = [
        (
            "link_timeout_ms = 500",
            "link_timeout_ms = 5",
            "safety.link_timeout_ms = 5",
        ),
        (
            "rate_margin = 1.5",
            "rate_margin = nan",
            "safety.rate_margin = NaN",
        ),
        (
            "height_max_m = 8.5",
            "height_max_m = -1.0",
            "workspace.height_max_m = -1",
        ),
        (
            "velocity_window_ms = 100",
            "velocity_window_ms = 10",
            "sensors.velocity_window_ms = 10",
        ),
        (
            "start_pose_deg = [0.0, 35.0, -100.0]",
            "start_pose_deg = [0.0, 60.0, -100.0]",
            "machine.start_pose_deg",
        ),
        (
            "reach_tolerance_rad = 0.02",
            "reach_tolerance_rad = 0.0",
            "task.reach_tolerance_rad = 0",
        ),
        (
            "segment_s = [3.0, 10.0]",
            "segment_s = [10.0, 3.0]",
            "collect.segment_s",
        ),
        (
            "telemetry_period_ms = 50",
            "telemetry_period_ms = 5",
            "link.telemetry_period_ms = 5",
        ),
        (
            "interface = \"can0\"",
            "interface = \"can 0\"",
            "transport.interface = can 0",
        ),
        (
            "gears_rpm = [1150.0, 1450.0, 1750.0]",
            "gears_rpm = [1150.0, 1450.0, 1800.0]",
            "gears",
        ),
        (
            "max_overruns = 3",
            "max_overruns = 60",
            "safety.max_overruns = 60",
        ),
        (
            "link_flood_sustain_s = 2",
            "link_flood_sustain_s = 0",
            "safety.link_flood_sustain_s = 0",
        ),
        (
            "link_flood_rate_per_s = 1000",
            "link_flood_rate_per_s = 20000000",
            "safety.link_flood_rate_per_s = 20000000",
        ),
        (
            "min_free_mb = 512",
            "min_free_mb = 2000000",
            "logging.min_free_mb = 2000000",
        ),
        (
            "listen = \"127.0.0.1:8765\"",
            "listen = \"localhost:8765\"",
            "live.listen = \"localhost:8765\"",
        ),
        (
            "max_rate_hz = 50.0",
            "max_rate_hz = 0.0",
            "live.max_rate_hz = 0",
        ),
        (
            "client_backlog_messages = 1024",
            "client_backlog_messages = 2",
            "live.client_backlog_messages = 2",
        ),
    ];
    for (from, to, want) in cases {
        let t = machine_text();
        assert!(t.contains(from), "{from}");
        let e = parse(&t.replacen(from, to, 1)).unwrap_err().to_string();
        assert!(e.contains(want), "{to}: {e}");
    }
    // Another crate's table: its own validation, its field path.
    assert!(machine_text().contains("step_size = 2.5"));
    let e = parse(&machine_text().replacen("step_size = 2.5", "step_size = -1.0", 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("controller.nmpc.step_size"), "{e}");
    let e = parse(&machine_text().replacen("gateway_address = 0x27", "gateway_address = 0xFF", 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bus.gateway_address"), "{e}");
}

#[test]
fn missing_files_and_bad_includes_are_clear_errors() {
    let e = GatewayConfig::load(Path::new("/nonexistent/gw.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/gw.toml"), "{e}");
    let e = parse("include = \"nope.toml\"\n").unwrap_err().to_string();
    assert!(e.contains("nope.toml"), "{e}");
    let e = parse("include = 3\n").unwrap_err().to_string();
    assert!(e.contains("include"), "{e}");
    let e = parse("[machine\n").unwrap_err().to_string();
    assert!(e.contains("<text>"), "{e}");
}

/// Issue 13, finding 8: a link key included by mistake as a config must not be echoed by the
/// parse error (the parser quotes the offending line).
#[test]
fn a_key_file_included_by_mistake_is_not_echoed() {
    let dir = std::env::temp_dir().join(format!("gw-keyinc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key = "a1b2c3d4e5f60718293a4b5c6d7e8f90a1b2c3d4e5f60718293a4b5c6d7e8f90";
    std::fs::write(dir.join("link.key"), format!("{key}\n")).unwrap();
    let e = GatewayConfig::from_toml_str("include = \"link.key\"\n", &dir)
        .unwrap_err()
        .to_string();
    assert!(!e.contains(&key[..16]), "key material in the error: {e}");
    assert!(e.contains("link key"), "{e}");
    let e = GatewayConfig::load(&dir.join("link.key"))
        .unwrap_err()
        .to_string();
    assert!(!e.contains(&key[..16]), "key material in the error: {e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn include_merges_key_by_key() {
    let mut base: toml::Table = "[a]\nx = 1\ny = 2\n[b]\nz = 3\n".parse().unwrap();
    let over: toml::Table = "[a]\ny = 5\n[c]\nw = 1\n".parse().unwrap();
    merge(&mut base, over);
    assert_eq!(base["a"]["x"].as_integer(), Some(1));
    assert_eq!(base["a"]["y"].as_integer(), Some(5));
    assert_eq!(base["b"]["z"].as_integer(), Some(3));
    assert_eq!(base["c"]["w"].as_integer(), Some(1));
}

// Issue 13, finding 3: a single-turn encoder folds the first reading after a start into
// ±180°, so limits beyond that (the range check accepts ±3600°) need a multi-turn encoder.
#[test]
fn swing_limits_beyond_half_a_turn_need_a_multi_turn_encoder() {
    let t = machine_text();
    let limits = "# swing_limits_deg = [-180.0, 180.0]";
    let single = "turns = \"single\"";
    assert!(t.contains(limits) && t.contains(single));
    parse(&t.replacen(limits, "swing_limits_deg = [-180.0, 180.0]", 1)).unwrap();
    let wide = t.replacen(limits, "swing_limits_deg = [-90.0, 3600.0]", 1);
    let e = parse(&wide).unwrap_err().to_string();
    assert!(
        e.contains("machine.swing_limits_deg = [-90.0, 3600.0]") && e.contains("turns = \"multi\""),
        "{e}"
    );
    parse(&wide.replacen(single, "turns = \"multi\"", 1)).unwrap();
}

// Issue 13, finding 4: the safety state file's path.
#[test]
fn state_file_defaults_to_the_log_directory_and_is_validated() {
    let c = parse(&machine_text()).unwrap();
    assert_eq!(c.safety.state_file, None);
    assert_eq!(
        c.state_file_path(),
        Path::new("/var/log/excavator-nmpc").join(STATE_FILE_NAME)
    );
    let set = |v: &str| {
        machine_text().replacen(
            "tsc1_release_frames = 3",
            &format!("tsc1_release_frames = 3\nstate_file = {v}"),
            1,
        )
    };
    let c = parse(&set("\"state/safety.json\"")).unwrap();
    assert_eq!(c.state_file_path(), configs().join("state/safety.json"));
    for bad in ["\"\"", "\"  \"", "\"/var/lib/x/\"", "\"..\""] {
        let e = parse(&set(bad)).unwrap_err().to_string();
        assert!(e.contains("safety.state_file"), "{bad}: {e}");
    }
    let e = parse(&machine_text().replacen(
        "enabled = true\ndir = \"/var/log/excavator-nmpc\"",
        "enabled = false\ndir = \"\"",
        1,
    ))
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(e.contains("safety.state_file"), "{e}");
    // Every shipped config resolves one.
    for f in [
        "excavator-22t.toml",
        "demo.toml",
        "bench-vcan.toml",
        "collect.toml",
    ] {
        let c = GatewayConfig::load(&configs().join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(c.state_file_path().ends_with(STATE_FILE_NAME), "{f}");
    }
}

/// The bench flow (`plant --config configs/excavator-22t.toml` next to `gateway run`) starts
/// the simulated machine where the gateway can arm: inside the workspace and the joint
/// limits, at the start pose (issue 13 finding 12: it started outside, and the first thing a
/// new user saw was a latched `workspace` trip).
#[test]
fn shipped_plant_starts_at_the_start_pose_inside_the_workspace() {
    for f in ["excavator-22t.toml", "bench-vcan.toml"] {
        let c = GatewayConfig::load(&configs().join(f)).unwrap();
        let p = c.plant.as_ref().expect("[plant]");
        let initial = [p.initial.swing_deg, p.initial.boom_deg, p.initial.arm_deg];
        assert_eq!(initial, c.machine.start_pose_deg, "{f}: [plant.initial]");
        let q = initial.map(f64::to_radians);
        let ws = crate::config::limits::Workspace::new(&c.workspace, &c.kinematics);
        assert_eq!(
            ws.violation(q),
            None,
            "{f}: plant starts outside the workspace"
        );
        assert_eq!(
            crate::config::limits::joint_violation(&c.machine, q),
            None,
            "{f}: plant starts outside the joint limits"
        );
    }
}

#[test]
fn the_live_view_is_on_for_the_bench_and_the_demo_and_off_on_the_machine() {
    let on = |f: &str| GatewayConfig::load(&configs().join(f)).unwrap().live;
    assert!(!on("excavator-22t.toml").enabled);
    for f in ["demo.toml", "bench-vcan.toml"] {
        let l = on(f);
        assert!(l.enabled, "{f}");
        assert_eq!(
            l.listen_addr().unwrap().to_string(),
            "127.0.0.1:8765",
            "{f}"
        );
    }
    // Absent table: off, with the defaults.
    let t = machine_text();
    let without = &t[..t.find("[live]").unwrap()];
    let c = parse(without).unwrap();
    assert!(!c.live.enabled);
    assert!((c.live.max_rate_hz - 50.0).abs() < 1e-12);
}
