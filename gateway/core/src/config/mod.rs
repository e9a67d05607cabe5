//! [`GatewayConfig`]: the whole machine / deployment TOML, parsed once at start-up.
//!
//! Ownership of the tables (docs/contracts.md): `[bus]` is `drivers::BusConfig`, `[plant]` and
//! `[kinematics]` are the plant crate's, everything else is the gateway's and is defined here:
//! `[machine]` (period, start pose, joint limits, speeds, gears), `[workspace]` (Cartesian
//! volume, ground plane, cab keep-out), `[sensors]` (mount offsets, timeouts, the derivative
//! filter), `[safety]` (every supervisor threshold), `[controller]`, `[task]`, `[collect]`,
//! `[link]`, `[transport]`, `[logging]`, `[live]`, `[sim]`.
//!
//! Every table is `deny_unknown_fields`; [`GatewayConfig::validate`] runs right after parsing
//! and its errors name the field path and the value. Ranges are written as positive
//! containment so NaN fails.
//!
//! A deployment file may start with `include = "excavator-22t.toml"` (relative to itself):
//! the included file is parsed first and the including file's tables are merged over it key by
//! key, so `configs/demo.toml` changes the transport and the task of the machine file without
//! repeating its geometry.

mod deploy;
pub mod limits;
mod machine;
mod safety;

use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use deploy::{
    ClosedLoopCollectConfig, CollectConfig, CollectSchedule, Compression, LinkConfig, LiveConfig,
    LoggingConfig, SimConfig, TaskConfig, TransportConfig, TransportKind,
};
pub use machine::{BoxConfig, Gear, MachineConfig, SensorsConfig, WorkspaceConfig};
pub use safety::{ResetConfig, ResponseCheckConfig, SafetyConfig};

use crate::error::ConfigError;

/// File name of the safety state file in the log directory when `safety.state_file` is not
/// set.
pub const STATE_FILE_NAME: &str = "safety-state.json";

/// The configuration embedded in the binary for `gateway demo` (and its include).
pub const EMBEDDED_DEMO: &str = include_str!("../../../../configs/demo.toml");
/// The machine file `configs/demo.toml` includes.
pub const EMBEDDED_MACHINE: &str = include_str!("../../../../configs/excavator-22t.toml");
/// The waypoint task the demo runs.
pub const EMBEDDED_DEMO_TASK: &str = include_str!("../../../../configs/tasks/scrap-handling.toml");

/// The whole configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// `[bus]`: addresses, PGNs, sections (drivers).
    pub bus: drivers::BusConfig,
    /// `[kinematics]`: front-linkage geometry (plant), used for the workspace checks.
    pub kinematics: plant::KinematicsConfig,
    /// `[plant]`: the simulated machine's physics; only the lockstep shell needs it.
    #[serde(default)]
    pub plant: Option<plant::PlantConfig>,
    /// `[machine]`.
    pub machine: MachineConfig,
    /// `[workspace]`.
    pub workspace: WorkspaceConfig,
    /// `[sensors]`.
    pub sensors: SensorsConfig,
    /// `[safety]`.
    pub safety: SafetyConfig,
    /// `[controller]`: the controller crate's table (mode, model files, NMPC, online model,
    /// PID).
    pub controller: controller::config::ControllerConfig,
    /// `[task]`.
    pub task: TaskConfig,
    /// `[collect]`.
    pub collect: CollectConfig,
    /// `[link]`.
    pub link: LinkConfig,
    /// `[transport]`.
    pub transport: TransportConfig,
    /// `[logging]`.
    pub logging: LoggingConfig,
    /// `[live]`: the Foxglove live view (absent: off).
    #[serde(default)]
    pub live: LiveConfig,
    /// `[sim]`: the lockstep simulation shell.
    #[serde(default)]
    pub sim: Option<SimConfig>,
    /// Where the text came from (not a TOML key).
    #[serde(skip)]
    pub source: ConfigSource,
}

/// Where a configuration was loaded from: relative paths in it resolve against `dir`.
#[derive(Debug, Clone, Default)]
pub struct ConfigSource {
    /// The file, or `None` for embedded text.
    pub path: Option<PathBuf>,
    /// Directory relative paths resolve against.
    pub dir: PathBuf,
    /// The merged TOML text, for the log's metadata.
    pub merged_text: String,
}

/// Resolves `include` names to text (files on disk, or the embedded copies).
trait Resolver {
    fn read(&self, name: &Path) -> Result<(String, PathBuf), ConfigError>;
}

struct Disk;

impl Resolver for Disk {
    fn read(&self, name: &Path) -> Result<(String, PathBuf), ConfigError> {
        let text = std::fs::read_to_string(name).map_err(|e| ConfigError::Read {
            path: name.display().to_string(),
            message: e.to_string(),
        })?;
        Ok((text, name.to_path_buf()))
    }
}

/// The embedded demo files: `include = "excavator-22t.toml"` resolves to [`EMBEDDED_MACHINE`].
struct Embedded;

impl Resolver for Embedded {
    fn read(&self, name: &Path) -> Result<(String, PathBuf), ConfigError> {
        match name.file_name().and_then(|n| n.to_str()) {
            Some("excavator-22t.toml") => Ok((EMBEDDED_MACHINE.to_string(), name.to_path_buf())),
            _ => Err(ConfigError::Read {
                path: name.display().to_string(),
                message: "not one of the embedded files (excavator-22t.toml)".into(),
            }),
        }
    }
}

/// Deep merge: tables merge key by key, any other value in `over` replaces the one in `base`.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_table(text: &str, file: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        // The parser quotes the offending line; a link key included by mistake must not end
        // up in a terminal or a log.
        message: if looks_like_key(text) {
            "not TOML: this looks like a link key file (hex digits only); its content is not shown"
                .to_string()
        } else {
            e.to_string()
        },
    })
}

/// Text that is nothing but hex digits (and whitespace), as `gateway keygen` writes.
fn looks_like_key(text: &str) -> bool {
    let t = text.trim();
    t.len() >= 32 && t.chars().all(|c| c.is_ascii_hexdigit())
}

/// Parses `text` (from `file` in `dir`), following `include` up to 4 levels deep.
fn resolve(
    text: &str,
    file: &str,
    dir: &Path,
    r: &dyn Resolver,
    depth: u32,
) -> Result<toml::Table, ConfigError> {
    let mut table = parse_table(text, file)?;
    let Some(inc) = table.remove("include") else {
        return Ok(table);
    };
    let toml::Value::String(name) = inc else {
        return Err(ConfigError::field(
            "include",
            inc,
            "must be a file name (string)",
        ));
    };
    if depth >= 4 {
        return Err(ConfigError::field(
            "include",
            &name,
            "includes nest more than 4 deep",
        ));
    }
    let path = dir.join(&name);
    let (inc_text, inc_path) = r.read(&path)?;
    let inc_dir = inc_path.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut base = resolve(
        &inc_text,
        &inc_path.display().to_string(),
        &inc_dir,
        r,
        depth + 1,
    )?;
    merge(&mut base, table);
    Ok(base)
}

impl GatewayConfig {
    fn from_parts(
        text: &str,
        file: &str,
        path: Option<PathBuf>,
        dir: PathBuf,
        r: &dyn Resolver,
    ) -> Result<Self, ConfigError> {
        let table = resolve(text, file, &dir, r, 0)?;
        let merged_text = toml::to_string(&table).unwrap_or_default();
        let mut cfg: Self = table
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                file: file.to_string(),
                message: e.to_string(),
            })?;
        cfg.source = ConfigSource {
            path,
            dir,
            merged_text,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses and validates TOML text; `include` and relative paths resolve against `dir`.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file, or the field path and value.
    pub fn from_toml_str(text: &str, dir: &Path) -> Result<Self, ConfigError> {
        Self::from_parts(text, "<text>", None, dir.to_path_buf(), &Disk)
    }

    /// Reads, parses and validates a config file.
    ///
    /// # Errors
    /// [`ConfigError::Read`] if it cannot be read, otherwise as [`GatewayConfig::from_toml_str`].
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let (text, _) = Disk.read(path)?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_parts(
            &text,
            &path.display().to_string(),
            Some(path.to_path_buf()),
            dir,
            &Disk,
        )
    }

    /// The demo configuration embedded in the binary (`configs/demo.toml` over
    /// `configs/excavator-22t.toml`), so `gateway demo` works from any directory. Relative
    /// paths in it (model, task) resolve against `configs_dir`.
    ///
    /// # Errors
    /// As [`GatewayConfig::from_toml_str`] (only if the embedded files are broken).
    pub fn embedded_demo(configs_dir: &Path) -> Result<Self, ConfigError> {
        Self::from_parts(
            EMBEDDED_DEMO,
            "configs/demo.toml (embedded)",
            None,
            configs_dir.to_path_buf(),
            &Embedded,
        )
    }

    /// A path from the config, resolved against the config file's directory.
    #[must_use]
    pub fn resolve_path(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.source.dir.join(p)
        }
    }

    /// The safety state file: `safety.state_file` resolved against the config file's
    /// directory, or `<logging.dir>/safety-state.json` when it is not set.
    #[must_use]
    pub fn state_file_path(&self) -> PathBuf {
        match &self.safety.state_file {
            Some(f) => self.resolve_path(f),
            None => self.resolve_path(&self.logging.dir).join(STATE_FILE_NAME),
        }
    }

    /// Control period in ns.
    #[must_use]
    pub fn period_ns(&self) -> u64 {
        u64::from(self.machine.period_ms) * 1_000_000
    }

    /// Checks every table (the other crates' with their own `validate`) and the rules that
    /// span tables (start pose inside the limits and the workspace, collect volume inside the
    /// workspace, sensor timeouts longer than the control period…).
    ///
    /// # Errors
    /// The first [`ConfigError`] found.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.bus
            .validate()
            .map_err(|e| ConfigError::Table(e.to_string()))?;
        self.kinematics
            .validate()
            .map_err(|e| ConfigError::Table(e.to_string()))?;
        if let Some(p) = &self.plant {
            p.validate()
                .map_err(|e| ConfigError::Table(e.to_string()))?;
        }
        self.machine.validate()?;
        self.workspace.validate()?;
        self.sensors.validate(&self.machine)?;
        self.safety.validate(&self.machine)?;
        self.controller
            .validate()
            .map_err(|e| ConfigError::Table(e.to_string()))?;
        self.task.validate()?;
        self.collect.validate(&self.machine)?;
        self.link.validate(&self.safety)?;
        self.transport.validate()?;
        self.logging.validate()?;
        self.live.validate()?;
        if let Some(s) = &self.sim {
            s.validate()?;
        }
        self.validate_cross()
    }

    fn validate_cross(&self) -> Result<(), ConfigError> {
        if self.safety.state_file.is_none() && self.logging.dir.trim().is_empty() {
            return Err(ConfigError::field(
                "safety.state_file",
                "(not set)",
                "must be set when logging.dir is empty (its default is <logging.dir>/safety-state.json)",
            ));
        }
        // A single-turn encoder's first reading is folded into ±180°: wider limits need turns
        // the encoder keeps across a restart.
        let range = self.bus.swing_encoder.absolute_range_deg();
        if let Some(s) = self.machine.swing_limits_deg
            && s[0].abs().max(s[1].abs()) > range
        {
            return Err(ConfigError::field(
                "machine.swing_limits_deg",
                format!("{s:?}"),
                format!(
                    "beyond ±{range}°, what bus.swing_encoder reads after a restart: needs \
                     turns = \"multi\" (and a position_modulus_counts that covers them)"
                ),
            ));
        }
        let start = self.machine.start_pose_rad();
        if let Some(v) = crate::config::limits::joint_violation(&self.machine, start) {
            return Err(ConfigError::field(
                "machine.start_pose_deg",
                format!("{:?}", self.machine.start_pose_deg),
                format!("must be inside the joint limits ({v})"),
            ));
        }
        let ws = crate::config::limits::Workspace::new(&self.workspace, &self.kinematics);
        if let Some(v) = ws.violation(start) {
            return Err(ConfigError::field(
                "machine.start_pose_deg",
                format!("{:?}", self.machine.start_pose_deg),
                format!("must be inside the workspace ({v})"),
            ));
        }
        let soft = crate::config::limits::Workspace::shrunk(
            &self.workspace,
            &self.kinematics,
            self.collect.soft_margin_m,
        );
        if soft.violation(start).is_some() {
            return Err(ConfigError::field(
                "collect.soft_margin_m",
                self.collect.soft_margin_m,
                "leaves the start pose outside the collect volume",
            ));
        }
        let period = f64::from(self.machine.period_ms);
        if f64::from(self.safety.command_max_age_ms) < period {
            return Err(ConfigError::field(
                "safety.command_max_age_ms",
                self.safety.command_max_age_ms,
                "must be at least machine.period_ms",
            ));
        }
        if self.controller.period_ms != self.machine.period_ms {
            return Err(ConfigError::field(
                "controller.period_ms",
                self.controller.period_ms,
                format!("must equal machine.period_ms = {}", self.machine.period_ms),
            ));
        }
        for (i, (g, cg)) in self
            .machine
            .gears_rpm
            .iter()
            .zip(self.controller.gears.rpm.iter())
            .enumerate()
        {
            if (g - f64::from(*cg)).abs() > 1.0 {
                return Err(ConfigError::field(
                    format!("controller.gears.rpm[{i}]"),
                    cg,
                    format!("differs from machine.gears_rpm[{i}] = {g}"),
                ));
            }
        }
        if self.collect.schedule != CollectSchedule::OpenLoop && self.controller.pid.is_none() {
            return Err(ConfigError::field(
                "controller.pid",
                "(absent)",
                "is required: collect.schedule tracks references with the PID baseline",
            ));
        }
        if let Some(p) = &self.plant {
            // The simulated engine must offer the gears the gateway asks for.
            for (i, (g, pg)) in self
                .machine
                .gears_rpm
                .iter()
                .zip(p.engine.gears_rpm.iter())
                .enumerate()
            {
                if (g - pg).abs() > 1.0 {
                    return Err(ConfigError::field(
                        format!("machine.gears_rpm[{i}]"),
                        g,
                        format!("differs from plant.engine.gears_rpm[{i}] = {pg}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// `lo <= v <= hi`, NaN fails.
pub(crate) fn in_range(path: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::field(
            path,
            v,
            format!("must be in [{lo}, {hi}]"),
        ))
    }
}

/// Integer `lo <= v <= hi`.
pub(crate) fn in_range_u(path: &str, v: u64, lo: u64, hi: u64) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::field(
            path,
            v,
            format!("must be in [{lo}, {hi}]"),
        ))
    }
}

/// A `[min, max]` pair with `lo <= min < max <= hi`.
pub(crate) fn interval(path: &str, v: [f64; 2], lo: f64, hi: f64) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v[0]) && (lo..=hi).contains(&v[1]) && v[0] < v[1] {
        Ok(())
    } else {
        Err(ConfigError::field(
            path,
            format!("{v:?}"),
            format!("must be [min, max] with {lo} <= min < max <= {hi}"),
        ))
    }
}

/// Environment variable naming the `configs/` directory (first entry of [`CONFIGS_SEARCH_PATH`]).
pub const CONFIGS_ENV: &str = "EXCAVATOR_CONFIGS";

/// Where [`configs_dir`] looks, in order, after `$EXCAVATOR_CONFIGS`: the working directory's
/// `configs/` (a checkout) and the installed location.
pub const CONFIGS_SEARCH_PATH: [&str; 2] = ["configs", "/etc/excavator-nmpc"];

/// The `configs/` directory that files of the embedded demo config (model weights, task) and
/// the CLI's default config files resolve against, when no config file is given (a config
/// file's own relative paths resolve against that file's directory):
/// 1. `$EXCAVATOR_CONFIGS` if set and not empty;
/// 2. else the first of [`CONFIGS_SEARCH_PATH`] that is a directory (`./configs`, then
///    `/etc/excavator-nmpc`);
/// 3. else `./configs` (so the error about a missing file names it).
#[must_use]
pub fn configs_dir() -> PathBuf {
    if let Some(d) = std::env::var_os(CONFIGS_ENV).filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    CONFIGS_SEARCH_PATH
        .iter()
        .map(PathBuf::from)
        .find(|d| d.is_dir())
        .unwrap_or_else(|| PathBuf::from(CONFIGS_SEARCH_PATH[0]))
}

#[cfg(test)]
mod tests;
