//! `vcan-runner`: builds the vcan test binaries and runs them on real SocketCAN, on the host
//! when it has vcan, otherwise inside User-Mode Linux. Exits non-zero if any test fails or
//! if vcan is available nowhere; it never skips.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use vcan_tests::{Environment, detect, parse_cargo_messages, run_in_uml, run_on_host};

#[derive(Parser, Debug)]
#[command(about = "Run the vcan test suite on real SocketCAN (host vcan or User-Mode Linux)")]
struct Args {
    /// Build the test binaries with the release profile (timing tests want it).
    #[arg(long)]
    release: bool,
    /// Use UML even when the host has vcan.
    #[arg(long)]
    force_uml: bool,
    /// Give up on UML after this many seconds.
    #[arg(long, default_value_t = 1800)]
    timeout_s: u64,
    /// Write the fault matrix's validation report here (default: target/vcan-runner/).
    #[arg(long, value_name = "PATH")]
    report: Option<PathBuf>,
    /// Arguments passed to every test binary (after `--`), e.g. a test name filter.
    #[arg(last = true)]
    test_args: Vec<String>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let t0 = Instant::now();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    // The tests start the workspace's binaries (plant, gateway) as separate processes.
    let mut bins_build = Command::new(&cargo);
    bins_build.args(["build", "--workspace", "--bins"]);
    if args.release {
        bins_build.arg("--release");
    }
    if !bins_build
        .status()
        .context("running cargo build --bins")?
        .success()
    {
        bail!("building the workspace binaries failed");
    }
    let mut build = Command::new(&cargo);
    build.args([
        "test",
        "-p",
        "vcan_tests",
        "--features",
        "vcan",
        "--no-run",
        "--message-format=json-render-diagnostics",
    ]);
    if args.release {
        build.arg("--release");
    }
    let out = build
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("running cargo test --no-run")?;
    if !out.status.success() {
        bail!("building the vcan test binaries failed");
    }
    let bins = parse_cargo_messages(&String::from_utf8_lossy(&out.stdout))?;
    if bins.is_empty() {
        bail!("cargo built no vcan test binaries: nothing would be tested");
    }
    println!(
        "vcan-runner: {} test binaries: {}",
        bins.len(),
        bins.iter()
            .map(|b| b.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );

    let mut test_args = vec!["--test-threads=1".to_string(), "--nocapture".to_string()];
    test_args.extend(args.test_args.iter().cloned());
    let target_dir = std::env::var("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from("target"));
    let bin_dir = target_dir
        .join(if args.release { "release" } else { "debug" })
        .canonicalize()
        .context("locating the binaries' directory")?;
    // Test binaries find `plant` and `gateway` here, on the host and inside UML alike.
    // SAFETY: single-threaded at this point; nothing else reads the environment concurrently.
    unsafe { std::env::set_var("EXCAVATOR_BIN_DIR", &bin_dir) };
    // The tunnel test runs the real cannelloni (vendored source, built once under target/).
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let cannelloni = vcan_tests::build_cannelloni(&repo, &target_dir)
        .context("building cannelloni for the tunnel test")?
        .canonicalize()?;
    println!("vcan-runner: cannelloni {}", cannelloni.display());
    // SAFETY: as above.
    unsafe { std::env::set_var("CANNELLONI_BIN", &cannelloni) };
    if let Some(r) = &args.report {
        // Absolute: the tests run from their own directory, inside UML as well.
        let abs = std::path::absolute(r).context("the report path")?;
        // SAFETY: as above.
        unsafe { std::env::set_var("VCAN_REPORT", abs) };
    }

    // cantools for the fault matrix's DM1 decode: a venv in target/cantools-venv (not under
    // target/vcan-runner, which every run clears) made once (pip from
    // the package registry, on the host: UML has no network), reused after.
    match cantools_venv(&target_dir.join("cantools-venv")) {
        Ok(py) => unsafe { std::env::set_var("VCAN_CANTOOLS_PYTHON", py) },
        Err(e) => println!(
            "vcan-runner: no cantools venv ({e:#}); the fault matrix's cantools row will fail"
        ),
    }

    let results = match detect(args.force_uml)? {
        Environment::Host => {
            println!("vcan-runner: host has vcan0/vcan1; running directly");
            run_on_host(&bins, &test_args)?
        }
        Environment::Uml { kernel, modules } => {
            println!(
                "vcan-runner: host has no vcan; booting User-Mode Linux {} with modules {}",
                kernel.display(),
                modules.display()
            );
            let env: Vec<(String, String)> = [
                "RUST_LOG",
                "VCAN_TESTS_JSON",
                "EXCAVATOR_BIN_DIR",
                "VCAN_REPORT",
                "CANNELLONI_BIN",
                "VCAN_CANTOOLS_PYTHON",
            ]
            .iter()
            .filter_map(|k| std::env::var(k).ok().map(|v| (k.to_string(), v)))
            .chain([("VCAN_TESTS_IN_UML".to_string(), "1".to_string())])
            .collect();
            run_in_uml(
                &kernel,
                &modules,
                &bins,
                &test_args,
                &env,
                &target_dir.join("vcan-runner"),
                Duration::from_secs(args.timeout_s),
            )?
        }
    };
    let mut failed = 0;
    for r in &results {
        let verdict = if r.passed() { "ok" } else { "FAILED" };
        println!("vcan-runner: {:<24} {verdict} (exit {:?})", r.name, r.code);
        failed += usize::from(!r.passed());
    }
    println!(
        "vcan-runner: {} of {} binaries passed in {:.1} s",
        results.len() - failed,
        results.len(),
        t0.elapsed().as_secs_f64()
    );
    if failed > 0 {
        bail!("{failed} vcan test binaries failed");
    }
    Ok(())
}

/// `dir/bin/python` with `cantools` importable: made with `python3 -m venv` and `pip install
/// cantools` when missing.
fn cantools_venv(dir: &std::path::Path) -> Result<PathBuf> {
    let py = dir.join("bin/python");
    let works = |py: &std::path::Path| {
        Command::new(py)
            .args(["-c", "import cantools"])
            .status()
            .is_ok_and(|s| s.success())
    };
    if works(&py) {
        return Ok(std::path::absolute(&py)?);
    }
    println!("vcan-runner: making the cantools venv in {}", dir.display());
    let st = Command::new("python3")
        .args(["-m", "venv"])
        .arg(dir)
        .status()
        .context("python3 -m venv")?;
    if !st.success() {
        bail!("python3 -m venv {} failed", dir.display());
    }
    let st = Command::new(dir.join("bin/pip"))
        .args(["install", "--quiet", "cantools"])
        .status()
        .context("pip install cantools")?;
    if !st.success() || !works(&py) {
        bail!("pip install cantools failed");
    }
    Ok(std::path::absolute(&py)?)
}
