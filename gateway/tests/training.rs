//! The training pipeline end to end (the CI smoke of issue 6) and its bad inputs.
//!
//! Smoke: `gateway collect` for one simulated minute, `gateway train` for a few hundred steps
//! of a small model, then the model loads into the controller and predicts held-out data
//! better than holding the last angle. Bad inputs: a truncated log, a foreign MCAP file, logs
//! without usable ticks, and a model whose metadata does not match the controller
//! configuration, each refused with an error naming the file and the problem.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use controller::config::Gear;
use controller::model::{JOINTS, SsmpWeights};
use controller::train::data::compensate_dead_zone;
use controller::train::eval::ssmp_armse;
use controller::train::fit::{FitConfig, Silent};
use gateway::training::collect::{CollectOptions, collect};
use gateway::training::eval::{PayloadPlan, generate, load_models};
use gateway::training::logs::{TickFilter, read_logs};
use gateway::training::train::{TrainOptions, train};
use gateway_core::config::{Compression, GatewayConfig};
use gateway_core::logging::{LogOptions, LogWriter};
use gateway_core::record::{CommandRecord, CommandSource, Mode, Record, StateRecord};

fn configs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn cfg() -> GatewayConfig {
    GatewayConfig::load(&configs().join("collect.toml")).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gw-training-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// One simulated minute of collect mode, in two files (shared by the tests).
fn logs() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tmp("logs");
        let opts = CollectOptions {
            duration_s: 60.0,
            out_dir: dir.clone(),
            chunk_s: 30.0,
            seed: Some(7),
            prefix: "smoke".into(),
            ..CollectOptions::default()
        };
        let mut last = 0.0;
        // Both phases (open-loop sines, PID-tracked references) within the minute.
        let mut c = cfg();
        c.collect.phase_s = 20.0;
        let r = collect(&c, &opts, &mut |s| last = s).unwrap();
        assert_eq!(r.files.len(), 2);
        assert!(r.collect_ticks > 2500, "{r:?}");
        assert!(
            r.sources[0] > 0 && r.sources[1] > 0,
            "both phases ran: {r:?}"
        );
        assert!((last - 60.0).abs() < 1e-9);
        dir
    })
}

fn options(out: &Path, steps: u64) -> TrainOptions {
    let c = cfg();
    let fit = FitConfig {
        steps,
        batch: 64,
        eval_every: 50,
        patience: 0,
        seed: 3,
        ..FitConfig::default()
    };
    TrainOptions {
        logs: logs().to_path_buf(),
        out: out.to_path_buf(),
        history_len: 8,
        horizon: 5,
        hidden: 32,
        baseline: Some(fit.clone()),
        fit,
        validation_fraction: 0.2,
        segment_s: 10.0,
        filter: TickFilter {
            period_ns: c.period_ns(),
            ..TickFilter::default()
        },
        gears_rpm: c.controller.gears.rpm.to_vec(),
        period_ms: c.controller.period_ms,
        command: "test".into(),
        init: None,
        valve_dead_zone: c.machine.valve_dead_zone.map(|d| d as f32),
    }
}

#[test]
fn smoke_collect_train_evaluate() {
    let out = tmp("model");
    let s = train(&options(&out, 300), &mut Silent, &mut Silent).unwrap();
    assert!(s.split.0 > 0 && s.split.1 > 0, "{:?}", s.split);
    // The loss falls.
    let first = s.ssmp.history.first().unwrap().validation_loss;
    assert!(
        s.ssmp.best_validation_loss < 0.5 * first,
        "validation loss {first} -> {}",
        s.ssmp.best_validation_loss
    );
    let b = s.baseline.as_ref().unwrap();
    assert!(
        b.best_validation_loss < 0.9 * b.history[0].validation_loss,
        "baseline validation loss {} -> {}",
        b.history[0].validation_loss,
        b.best_validation_loss
    );
    for f in [
        "ssmp.safetensors",
        "ssmp.json",
        "baseline.safetensors",
        "baseline.json",
        "training.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    assert!(out.join("checkpoints/checkpoint.json").is_file());
    // Provenance.
    let w = SsmpWeights::load(&out.join("ssmp.safetensors"), &out.join("ssmp.json")).unwrap();
    let p = &w.meta.provenance;
    assert!(
        p.dataset
            .as_deref()
            .is_some_and(|d| d.contains("sha256") && d.contains('7')),
        "{p:?}"
    );
    assert_eq!((p.seed, p.batch), (Some(3), Some(64)));
    assert!(p.steps.is_some() && p.validation_loss.is_some() && p.train_loss.is_some());

    // It loads into the controller configured for its dimensions.
    let mut c = cfg();
    c.controller.model.history_len = 8;
    c.controller.model.horizon = 5;
    c.controller.model.hidden = 32;
    controller::nmpc::Nmpc::new(&c.controller, &w).unwrap();
    let m = load_models(&c, &out, true).unwrap();

    // Held-out data (another seed): the trained weights predict it better than the same
    // network and normalisation before training.
    let mut ho = generate(&c, "smoke", Gear::Medium, 4242, 20.0, PayloadPlan::None).unwrap();
    assert!(ho.traj.cells.len() > 900);
    // Trained on the dead-zone-compensated openings, and says so.
    assert_eq!(w.meta.valve_dead_zone, [0.2, 0.2, 0.2]);
    compensate_dead_zone(std::slice::from_mut(&mut ho.traj), w.meta.valve_dead_zone);
    let a = ssmp_armse(&m.ssmp, &ho.traj);
    let untrained = controller::model::Ssmp::new(
        &SsmpWeights::random(w.meta.clone(), 3),
        controller::kernels::Isa::detect(),
    );
    let u = ssmp_armse(&untrained, &ho.traj);
    for j in 0..JOINTS {
        assert!(
            a.armse[j].is_finite() && a.armse[j] < u.armse[j],
            "joint {j}: trained {} vs untrained {}",
            a.armse[j],
            u.armse[j]
        );
    }
}

#[test]
fn truncated_log_is_refused_unless_allowed() {
    let dir = tmp("truncated");
    let src = std::fs::read_dir(logs())
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let bytes = std::fs::read(&src).unwrap();
    let p = dir.join("cut.mcap");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let f = TickFilter::default();
    let e = read_logs(std::slice::from_ref(&p), &f)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cut.mcap") && e.contains("ends early") && e.contains("--allow-truncated"),
        "{e}"
    );
    let ok = read_logs(
        &[p],
        &TickFilter {
            allow_truncated: true,
            ..f
        },
    )
    .unwrap();
    assert!(
        ok.files[0].truncated && ok.files[0].kept > 100,
        "{:?}",
        ok.files[0]
    );
}

#[test]
fn foreign_mcap_is_refused() {
    let dir = tmp("foreign");
    let p = dir.join("other.mcap");
    {
        let mut w =
            mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&p).unwrap())).unwrap();
        let sid = w.add_schema("other.Pose", "jsonschema", b"{}").unwrap();
        let cid = w
            .add_channel(sid, "/pose", "json", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: cid,
                sequence: 1,
                log_time: 1,
                publish_time: 1,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let e = read_logs(&[p], &TickFilter::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("other.mcap") && e.contains("not an excavator-nmpc gateway log"),
        "{e}"
    );
    let q = dir.join("text.mcap");
    std::fs::write(&q, "not a log").unwrap();
    let e = read_logs(&[q], &TickFilter::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("text.mcap") && e.contains("not an MCAP file"),
        "{e}"
    );
}

fn write_log(path: &Path, records: &[Record]) {
    let w = LogWriter::create(LogOptions {
        path: path.to_path_buf(),
        compression: Compression::Zstd,
        chunk_period_ms: 100,
        queue_records: 4096,
        bus_names: vec!["sim0".into()],
        unix_offset_ns: 0,
        metadata: vec![gateway_core::logging::build_metadata()],
    })
    .unwrap();
    let sink = w.sink();
    for r in records {
        sink.log_blocking(r);
    }
    drop(sink);
    w.finish(Vec::new()).unwrap();
}

fn state(k: u64, mode: Mode) -> StateRecord {
    StateRecord {
        t_ns: k * 20_000_000,
        mode,
        x: [0.1; 9],
        valid: [true; 3],
        u_prev: [0.0, 0.0, 0.0, 1450.0],
        engine_rpm_measured: 1450.0,
        grapple_pin_m: [6.0, 0.0, 2.0],
        payload_attached: false,
        payload_kg: 0.0,
        faults: 0,
    }
}

fn command(k: u64) -> CommandRecord {
    CommandRecord {
        t_ns: k * 20_000_000,
        source: CommandSource::Safe,
        u_raw: [f64::NAN; 3],
        u: [0.0, 0.0, 0.0, f64::NAN],
        safe: true,
        limited: false,
    }
}

#[test]
fn logs_without_usable_ticks_are_refused() {
    let dir = tmp("unusable");
    // /state only: no control ticks.
    let p = dir.join("state-only.mcap");
    let recs: Vec<Record> = (0..50)
        .map(|k| Record::State(state(k, Mode::Collect)))
        .collect();
    write_log(&p, &recs);
    let e = read_logs(&[p], &TickFilter::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("state-only.mcap") && e.contains("no control ticks"),
        "{e}"
    );
    // Complete ticks, but idle the whole time.
    let q = dir.join("idle.mcap");
    let recs: Vec<Record> = (0..50)
        .flat_map(|k| {
            [
                Record::State(state(k, Mode::Idle)),
                Record::Command(command(k)),
            ]
        })
        .collect();
    write_log(&q, &recs);
    let e = read_logs(&[q], &TickFilter::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("idle.mcap") && e.contains("none usable") && e.contains("50 not in mode"),
        "{e}"
    );
}

#[test]
fn a_model_that_does_not_match_the_controller_is_refused() {
    let out = tmp("mismatch");
    train(
        &TrainOptions {
            baseline: None,
            ..options(&out, 20)
        },
        &mut Silent,
        &mut Silent,
    )
    .unwrap();
    // The machine config expects h = 20, N = 10, j = 128.
    let e = load_models(&cfg(), &out, true).unwrap_err().to_string();
    assert!(
        e.contains("ssmp.json") && e.contains("history_len = 8") && e.contains("20"),
        "{e}"
    );
    // Another control period.
    let mut c = cfg();
    c.controller.period_ms = 10;
    let e = load_models(&c, &out, false).unwrap_err().to_string();
    assert!(e.contains("ssmp.json") && e.contains("period_ms"), "{e}");
    // Broken metadata.
    let meta = out.join("ssmp.json");
    let text = std::fs::read_to_string(&meta).unwrap();
    std::fs::write(
        &meta,
        text.replacen("\"hidden\"", "\"hiden\": 1, \"hidden\"", 1),
    )
    .unwrap();
    let e = load_models(&cfg(), &out, false).unwrap_err().to_string();
    assert!(e.contains("ssmp.json") && e.contains("hiden"), "{e}");
}
