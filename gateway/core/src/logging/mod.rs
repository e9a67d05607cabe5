//! MCAP field logging (DESIGN.md "Logging"): JSON messages with JSON Schemas so Foxglove plots
//! every field, zstd or lz4 chunks closed at least once a second, a writer thread fed by a
//! bounded queue of the core's `Copy` records, and a reader for the trainer and replay.
//!
//! Channels: `/can/<bus>/rx`, `/can/<bus>/tx`, `/can/<bus>/events`, `/state`, `/reference`,
//! `/command`, `/nmpc`, `/safety`, `/udp/link`, `/task`. Metadata records: `config` (the
//! merged TOML text and its path), `build` (version, git commit if known), `run` (command,
//! start time, controller/model), and at a clean finish `summary` (counters).
//!
//! # Layout
//! - [`json`]: record → JSON.
//! - [`schema`]: the JSON Schemas, and a checker the tests use.
//! - [`topic`]: the channel table (record → topic, schema, JSON) shared with the live view.
//! - [`writer`]: [`LogWriter`] (the thread) and [`LogSink`] (the non-blocking producer).
//! - [`reader`]: [`reader::LogReader`], messages and ticks back out.
//! - [`metadata`]: the `run`, `model` and `summary` metadata records.

pub mod json;
pub mod metadata;
pub mod reader;
pub mod schema;
pub mod topic;
pub mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use metadata::{model_hash, start_metadata, summary_metadata};
pub use writer::{
    LogGuard, LogOptions, LogSink, LogState, LogSummary, LogTarget, LogWriter, Rotation,
    next_file_path,
};

/// The git commit of the build, if known: `EXCAVATOR_GIT_COMMIT` from the environment
/// (packaging sets it), else the commit captured at build time (`build.rs`, the one the J1939
/// software identification reports), else `git rev-parse HEAD` in the directory of the
/// executable (a checkout), else `None`.
#[must_use]
pub fn git_commit() -> Option<String> {
    if let Ok(c) = std::env::var("EXCAVATOR_GIT_COMMIT")
        && !c.trim().is_empty()
    {
        return Some(c.trim().to_string());
    }
    if crate::core::GIT_COMMIT != "unknown" {
        return Some(crate::core::GIT_COMMIT.to_string());
    }
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?;
    let out = std::process::Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(["rev-parse", "HEAD"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let s = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !s.trim().is_empty()).then(|| s.trim().to_string())
}

/// The `build` metadata record.
#[must_use]
pub fn build_metadata() -> (String, BTreeMap<String, String>) {
    let mut m = BTreeMap::new();
    m.insert("crate".into(), "gateway".into());
    m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert(
        "git_commit".into(),
        git_commit().unwrap_or_else(|| "unknown".into()),
    );
    m.insert(
        "profile".into(),
        if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
        .into(),
    );
    ("build".into(), m)
}

/// The `config` metadata record: the merged TOML and where it came from.
#[must_use]
pub fn config_metadata(text: &str, path: Option<&Path>) -> (String, BTreeMap<String, String>) {
    let mut m = BTreeMap::new();
    m.insert("toml".into(), text.to_string());
    m.insert(
        "path".into(),
        path.map_or_else(|| "(embedded)".into(), |p| p.display().to_string()),
    );
    ("config".into(), m)
}

/// A log file name in `dir`: `<prefix>-<UTC yyyymmddThhmmssZ>.mcap`.
#[must_use]
pub fn log_path(dir: &Path, prefix: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    dir.join(format!("{prefix}-{}.mcap", utc_stamp(secs)))
}

/// `yyyymmddThhmmssZ` of a UNIX time (civil-from-days, Howard Hinnant's algorithm).
#[must_use]
pub fn utc_stamp(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let sod = unix_s % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        sod / 3600,
        sod / 60 % 60,
        sod % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        assert_eq!(utc_stamp(1_767_225_600), "20260101T000000Z");
        assert_eq!(utc_stamp(951_782_400 + 3661), "20000229T010101Z");
    }
}
