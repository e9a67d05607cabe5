//! Issue 14, item 5: `[logging] max_file_mb` / `max_file_s`. A run's log moves on to new
//! files by size and by time; each file reads on its own (header, schemas, channels, the
//! config, a `log_part` record naming the previous file with the mode and the faults latched
//! at its start, its own summary section), the files chain through `log_continues`, and no
//! message is lost or duplicated across a rotation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use drivers::CanFrame;
use gateway_core::config::Compression;
use gateway_core::logging::reader::LogReader;
use gateway_core::logging::{LogOptions, LogWriter, Rotation};
use gateway_core::record::{CanRecord, Mode, Record, SafetyEvent, SafetyRecord};
use gateway_core::safety::Fault;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gw-rotate-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn options(path: &Path) -> LogOptions {
    LogOptions {
        path: path.to_path_buf(),
        compression: Compression::None,
        chunk_period_ms: 50,
        queue_records: 1 << 16,
        bus_names: vec!["vcan0".into()],
        unix_offset_ns: 1_767_225_600_000_000_000,
        metadata: vec![
            gateway_core::logging::build_metadata(),
            gateway_core::logging::config_metadata("[bus]\n# test\n", None),
        ],
    }
}

fn frame(k: u64) -> Record {
    Record::CanRx(CanRecord {
        t_ns: k * 1_000_000,
        kernel_ts_ns: None,
        bus: 0,
        frame: CanFrame::new_extended(0x0CF0_29E2, &k.to_le_bytes()).unwrap(),
    })
}

/// Every CAN frame's counter in file order, per file; and each file's reader.
fn read_all(files: &[PathBuf]) -> Vec<(Vec<u64>, LogReader)> {
    files
        .iter()
        .map(|p| {
            let mut r = LogReader::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let mut ks = Vec::new();
            while let Some(m) = r.next_message() {
                let m = m.unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                if m.topic == "/can/vcan0/rx" {
                    let d: Vec<u8> = m.body["data"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_u64().unwrap() as u8)
                        .collect();
                    ks.push(u64::from_le_bytes(d.try_into().unwrap()));
                }
            }
            (ks, r)
        })
        .collect()
}

fn check_chain(files: &[PathBuf], n: u64) -> Vec<(Vec<u64>, LogReader)> {
    let read = read_all(files);
    let all: Vec<u64> = read.iter().flat_map(|(k, _)| k.iter().copied()).collect();
    assert_eq!(
        all,
        (0..n).collect::<Vec<_>>(),
        "lost or duplicated messages"
    );
    for (i, (ks, r)) in read.iter().enumerate() {
        assert!(!ks.is_empty(), "file {i} empty");
        assert!(
            r.metadata_named("config").is_some(),
            "file {i} has no config"
        );
        assert!(r.metadata_named("build").is_some(), "file {i} has no build");
        let name = |p: &PathBuf| p.file_name().unwrap().to_string_lossy().into_owned();
        if i > 0 {
            let part = r.metadata_named("log_part").expect("log_part");
            assert_eq!(part["part"], (i + 1).to_string());
            assert_eq!(part["previous"], name(&files[i - 1]));
        }
        if i + 1 < files.len() {
            assert_eq!(
                r.metadata_named("log_continues").expect("log_continues")["next"],
                name(&files[i + 1])
            );
        }
    }
    read
}

#[test]
fn a_log_rotates_by_size_and_every_file_reads_on_its_own() {
    let d = dir("size");
    let path = d.join("gateway-20260101T000000Z.mcap");
    let w = LogWriter::create_rotating(
        options(&path),
        0,
        Rotation {
            max_file_bytes: 64 << 10,
            max_file_s: 0,
        },
    )
    .unwrap();
    let sink = w.sink();
    let n = 6000;
    for k in 0..n {
        assert!(sink.log_blocking(&frame(k)));
        if k % 500 == 0 {
            std::thread::sleep(Duration::from_millis(60));
        }
    }
    let s = w.finish(Vec::new()).unwrap();
    assert!(s.files.len() >= 3, "{:?}", s.files);
    assert_eq!(s.files[0], path);
    assert_eq!(s.error, None);
    let read = check_chain(&s.files, n);
    // Each file but the last is closed at the first chunk boundary past the size.
    for p in &s.files[..s.files.len() - 1] {
        let len = std::fs::metadata(p).unwrap().len();
        assert!(
            (64 << 10..512 << 10).contains(&len),
            "{}: {len}",
            p.display()
        );
    }
    // Named by their own start time, in the same directory.
    for p in &s.files[1..] {
        let n = p.file_name().unwrap().to_string_lossy().into_owned();
        assert!(n.starts_with("gateway-") && n.ends_with(".mcap"), "{n}");
        assert_eq!(p.parent(), Some(d.as_path()));
    }
    eprintln!(
        "log_rotation: {n} frames in {} files, {} bytes, parts {:?}",
        s.files.len(),
        s.bytes,
        read.iter().map(|(k, _)| k.len()).collect::<Vec<_>>()
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_log_rotates_by_time_and_carries_the_mode_and_faults_into_the_next_file() {
    let d = dir("time");
    let path = d.join("run.mcap");
    let w = LogWriter::create_rotating(
        options(&path),
        0,
        Rotation {
            max_file_bytes: 0,
            max_file_s: 1,
        },
    )
    .unwrap();
    let sink = w.sink();
    // Faulted on the workspace early in the first file.
    let safety = |event, faults| {
        Record::Safety(SafetyRecord {
            t_ns: 1,
            event,
            faults,
        })
    };
    sink.log_blocking(&safety(
        SafetyEvent::Tripped {
            fault: Fault::Workspace,
            value: 0.5,
            limit: 0.0,
        },
        Fault::Workspace.bit(),
    ));
    sink.log_blocking(&safety(
        SafetyEvent::ModeChanged {
            from: Mode::Idle,
            to: Mode::Faulted,
        },
        Fault::Workspace.bit(),
    ));
    let n = 250;
    for k in 0..n {
        sink.log_blocking(&frame(k));
        std::thread::sleep(Duration::from_millis(10));
    }
    let s = w.finish(Vec::new()).unwrap();
    // About 2.5 s at one file a second (at chunk boundaries).
    assert!((2..=4).contains(&s.files.len()), "{:?}", s.files);
    let read = check_chain(&s.files, n);
    let part = read[1].1.metadata_named("log_part").unwrap();
    assert_eq!(part["mode"], "faulted");
    assert_eq!(part["faults"], "workspace");
    assert_eq!(part["reason"], "time");
    // A name without a time stamp goes on with a part number.
    assert_eq!(s.files[1].file_name().unwrap(), "run-002.mcap");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn no_rotation_by_default() {
    let d = dir("none");
    let path = d.join("one.mcap");
    let w = LogWriter::create_guarded(options(&path), 0).unwrap();
    let sink = w.sink();
    for k in 0..3000 {
        sink.log_blocking(&frame(k));
    }
    let s = w.finish(Vec::new()).unwrap();
    assert_eq!(s.files, vec![path]);
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(&d).unwrap() {
        m.insert(e.unwrap().file_name(), ());
    }
    assert_eq!(m.len(), 1);
    let _ = std::fs::remove_dir_all(&d);
}
