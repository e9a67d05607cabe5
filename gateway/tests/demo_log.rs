//! `gateway demo` end to end on the embedded config: the task completes, the MCAP log it
//! writes reads back with the mcap crate (channels, JSON schemas, message counts consistent
//! with the run), the PNG exists, and `gateway replay` of that log through the same
//! deterministic controller reproduces every recorded command exactly.

use std::collections::BTreeMap;

use gateway_core::config::GatewayConfig;
use gateway_core::logging::reader::LogReader;

#[test]
fn demo_log_reads_back_and_replays_bit_for_bit() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut cfg = GatewayConfig::embedded_demo(&configs).unwrap();
    // The PID baseline: deterministic and independent of whether a trained model ships.
    cfg.controller.mode = controller::config::Mode::Pid;
    let out = std::env::temp_dir().join(format!("gw-demo-{}", std::process::id()));
    let r = gateway::demo::run(&cfg, &out).unwrap();
    assert!(r.task.completed, "{}", gateway::demo::table(&r));
    assert!(r.task.waypoints.iter().all(|w| w.final_error_rad <= 0.02));
    assert!(r.png.is_file());

    // The PID at each gear beside it: the run at the configured gear is this very run
    // (deterministic lockstep), so its figures must match exactly.
    let names: Vec<_> = r.baselines.iter().map(|b| b.name).collect();
    assert_eq!(names, ["pid_low", "pid_medium", "pid_high"]);
    assert!(r.baselines.iter().all(|b| b.task.completed));
    let gear = cfg.controller.pid.as_ref().unwrap().gear;
    let same = &r.baselines[controller::config::Gear::ALL
        .iter()
        .position(|g| *g == gear)
        .unwrap()];
    assert_eq!(same.task.duration_s, r.task.duration_s);
    assert_eq!(same.task.engine_energy_j, r.task.engine_energy_j);
    let table = gateway::demo::table(&r);
    assert!(
        table.contains("pid_low") && table.contains("pid_high"),
        "{table}"
    );

    // JSON line: the documented keys.
    let j: serde_json::Value = serde_json::from_str(&gateway::demo::json(&r)).unwrap();
    for k in [
        "task_completed",
        "waypoints",
        "flow_efficiency",
        "engine_energy",
        "tick_ms_p50",
        "tick_ms_p99",
        "faults",
        "mcap",
        "max_final_error_rad",
        "baselines",
    ] {
        assert!(j.get(k).is_some(), "missing {k}");
    }
    assert_eq!(j["baselines"].as_array().unwrap().len(), 3);
    for w in j["waypoints"].as_array().unwrap() {
        assert!(w["final_error_rad"].is_number() && w["settle_s"].is_number());
    }

    // The mcap crate: a finished, indexed file.
    let bytes = std::fs::read(&r.log.path).unwrap();
    let s = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let mut topics = BTreeMap::new();
    for c in s.channels.values() {
        let sc = c.schema.as_ref().unwrap();
        assert_eq!(c.message_encoding, "json");
        assert_eq!(sc.encoding, "jsonschema");
        let _: serde_json::Value = serde_json::from_slice(&sc.data).unwrap();
        topics.insert(c.topic.clone(), c.id);
    }
    for t in [
        "/can/sim0/rx",
        "/can/sim0/tx",
        "/state",
        "/reference",
        "/command",
        "/nmpc",
        "/safety",
        "/udp/link",
        "/task",
    ] {
        assert!(topics.contains_key(t), "no channel {t}: {topics:?}");
    }
    let stats = s.stats.unwrap();
    let count = |t: &str| {
        stats
            .channel_message_counts
            .get(&topics[t])
            .copied()
            .unwrap_or(0)
    };
    let ticks = count("/state");
    assert_eq!(count("/command"), ticks, "one /command per tick");
    let expect_ticks =
        ((r.task.duration_s + cfg.sim.as_ref().unwrap().settle_s) * 50.0).round() as u64;
    assert!(
        ticks.abs_diff(expect_ticks) <= 2,
        "{ticks} ticks, expected ≈{expect_ticks}"
    );
    // Three valve sections every tick, TSC1 while commanding (a few release frames at rest);
    // ≥ 7 frames in per tick (2 inclinometers and the encoder at 10 ms, EEC1 at 20 ms, flow
    // at 100 ms).
    let tx = count("/can/sim0/tx");
    assert!(
        (3 * ticks..=4 * ticks).contains(&tx),
        "{tx} tx for {ticks} ticks"
    );
    assert!(
        count("/can/sim0/rx") >= 7 * ticks,
        "{} rx",
        count("/can/sim0/rx")
    );
    assert_eq!(
        count("/task") as usize,
        r.task.waypoints.len() + 1 + 2,
        "waypoints, completion, grasp and release"
    );
    assert_eq!(stats.message_count, r.log.total_messages());
    assert_eq!(r.log.dropped_queue_full, 0);

    // Ticks through the gateway's reader: as many as /state messages, in order.
    let mut n = 0u64;
    let mut last = 0;
    for t in LogReader::open(&r.log.path).unwrap().ticks() {
        let t = t.unwrap();
        assert!(t.state.t_ns > last);
        last = t.state.t_ns;
        n += 1;
    }
    assert_eq!(n, ticks);

    // Replay through the same controller: identical commands.
    let law = gateway_core::control::ControlLaw::Pid(
        gateway_core::control::ControlLaw::pid(&cfg).unwrap(),
    );
    let rep = gateway_core::replay::replay(&r.log.path, &cfg, law).unwrap();
    assert_eq!(rep.ticks_replayed, ticks);
    assert!(rep.controller_ticks > 1000, "{rep:?}");
    assert_eq!(rep.compared_ticks, rep.controller_ticks, "{rep:?}");
    assert_eq!(rep.valves.max_abs, [0.0; 3], "{rep:?}");
    assert_eq!(rep.safe_state_mismatch_ticks, 0, "{rep:?}");
    assert_eq!(rep.mode_mismatch_ticks, 0, "{rep:?}");
    assert_eq!(rep.engine_mismatch_ticks, 0, "{rep:?}");

    // The log records the config it ran with and which controller that was.
    let logged = gateway_core::replay::log_config(&r.log.path, &configs).unwrap();
    assert_eq!(logged.machine.start_pose_deg, cfg.machine.start_pose_deg);
    let reader = LogReader::open(&r.log.path).unwrap();
    assert_eq!(
        reader.metadata_named("controller").unwrap()["controller"],
        "pid"
    );
    assert!(
        reader
            .metadata_named("build")
            .unwrap()
            .contains_key("version")
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// The acceptance run: the embedded demo as shipped (the NMPC with the model in
/// `configs/models/`, 1.5 t picked up at the grasp point) reaches every waypoint within
/// 0.02 rad without a fault, and really ran the NMPC (no fallback to the PID).
#[test]
fn demo_with_the_shipped_model_completes_the_task() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let cfg = GatewayConfig::embedded_demo(&configs).unwrap();
    assert_eq!(cfg.controller.mode, controller::config::Mode::Nmpc);
    let out = std::env::temp_dir().join(format!("gw-demo-nmpc-{}", std::process::id()));
    let r = gateway::demo::run(&cfg, &out).unwrap();
    let table = gateway::demo::table(&r);
    assert_eq!(r.controller, "nmpc", "{table}");
    assert!(r.controller_fallback.is_none(), "{table}");
    assert!(r.task.completed, "{table}");
    assert_eq!(r.task.waypoints.len(), 5, "{table}");
    for w in &r.task.waypoints {
        assert!(w.final_error_rad <= 0.02, "{table}");
    }
    let j: serde_json::Value = serde_json::from_str(&gateway::demo::json(&r)).unwrap();
    assert_eq!(j["faults"].as_array().map(Vec::len), Some(0), "{table}");
    println!("{table}");
    let _ = std::fs::remove_dir_all(&out);
}

/// `gateway demo --live --realtime`: the live view is served (on a free port here) and fed
/// every record without a drop, and the simulation runs at 1x wall-clock speed.
#[test]
fn demo_live_realtime_runs_at_wall_clock_speed_and_feeds_the_live_view() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut cfg = GatewayConfig::embedded_demo(&configs).unwrap();
    cfg.controller.mode = controller::config::Mode::Pid;
    cfg.live.listen = "127.0.0.1:0".into();
    // Three simulated seconds: enough to measure the pace, not the whole task.
    if let Some(s) = cfg.sim.as_mut() {
        s.max_duration_s = 3.0;
        s.settle_s = 0.5;
    }
    let out = std::env::temp_dir().join(format!("gw-demo-live-{}", std::process::id()));
    let wall = std::time::Instant::now();
    let r = gateway::demo::run_with(
        &cfg,
        &out,
        gateway::demo::DemoOptions {
            live: true,
            realtime: true,
        },
    )
    .unwrap();
    let wall_s = wall.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&out);
    // Paced: the settle and the task took at least their simulated time of wall time.
    assert!(wall_s >= 0.5 + r.task.duration_s, "{wall_s} s wall");
    assert!(
        (0.8..=1.05).contains(&r.task.realtime_factor),
        "real-time factor {}",
        r.task.realtime_factor
    );
    let (url, c) = r.live.clone().expect("the live view was served");
    assert!(url.starts_with("ws://127.0.0.1:"), "{url}");
    // 3.5 simulated seconds at 50 Hz: states, references, commands and CAN frames.
    assert!(c.received > 4 * 150, "{c:?}");
    assert_eq!(c.dropped_queue_full, 0, "{c:?}");
    assert!(gateway::demo::table(&r).contains("live view"));
}
