//! The vcan runner: runs test binaries that need real SocketCAN.
//!
//! It owns the decision of *where* the vcan tests run and never lets them be skipped:
//!
//! 1. **Host**: when the host can bring up `vcan0` and `vcan1` (a laptop with the vcan module,
//!    running as root), the test binaries run directly.
//! 2. **User-Mode Linux**: otherwise it boots Debian's UML kernel (`user-mode-linux` package)
//!    with the host filesystem as root, loads `can`, `can-raw`, `can-dev`, `vcan` and
//!    `can-j1939`, creates `vcan0` and `vcan1`, runs the same host-built binaries inside and
//!    hands back their output (on the UML console, forwarded line by line) and exit status
//!    (through a file on the shared filesystem).
//! 3. **Neither**: it fails with a message that names what to install.
//!
//! # Layout
//! - [`TestBinary`], [`parse_cargo_messages`]: which executables `cargo test --no-run` built.
//! - [`Environment`], [`detect`]: host vcan, UML, or an error naming what is missing.
//! - [`run_on_host`], [`run_in_uml`]: the two ways to execute them.
//!
//! # Why a ptrace shim
//! UML 6.1 saves and restores the FPU state of its processes with `PTRACE_{GET,SET}REGSET
//! NT_X86_XSTATE` through a fixed 4 KiB buffer. On hosts whose XSAVE area is larger (AMX tile
//! data makes it about 11 KiB), the host kernel rejects the short `SETREGSET` with `EFAULT`
//! and UML kills init with SIGSEGV before it runs a single instruction. The runner compiles a
//! tiny `LD_PRELOAD` shim ([`PTRACE_SHIM_C`]) that bounces those two requests through a buffer
//! of the host's real size. On hosts with a small XSAVE area the shim changes nothing.

use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};

/// The CAN modules the tests need, relative to the UML module tree's `kernel/` folder.
pub const UML_MODULES: [&str; 5] = [
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
    "net/can/j1939/can-j1939.ko",
];

/// The interfaces every vcan test may use.
pub const INTERFACES: [&str; 2] = ["vcan0", "vcan1"];

/// apt packages that provide what the UML path needs.
pub const APT_PACKAGES: &str = "user-mode-linux kmod iproute2 can-utils";

/// Source of the `LD_PRELOAD` shim that makes UML 6.1 boot on hosts with a large XSAVE area.
pub const PTRACE_SHIM_C: &str = r#"
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

typedef long (*ptrace_fn)(int, pid_t, void *, void *);
/* Larger than any x86 XSAVE area to date (AMX: ~11 KiB). */
static __thread unsigned char bounce[65536] __attribute__((aligned(64)));

long ptrace(enum __ptrace_request req, ...) {
  static ptrace_fn real;
  va_list ap;
  va_start(ap, req);
  pid_t pid = va_arg(ap, pid_t);
  void *addr = va_arg(ap, void *);
  void *data = va_arg(ap, void *);
  va_end(ap);
  if (!real) real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
  if ((req == PTRACE_GETREGSET || req == PTRACE_SETREGSET) && (long)addr == NT_X86_XSTATE) {
    struct iovec *iov = data;
    struct iovec big = {bounce, sizeof bounce};
    /* The kernel clamps big.iov_len to its real XSAVE size. */
    long r = real(PTRACE_GETREGSET, pid, addr, &big);
    if (r < 0) return r;
    size_t n = iov->iov_len < big.iov_len ? iov->iov_len : big.iov_len;
    if (req == PTRACE_GETREGSET) {
      memcpy(iov->iov_base, bounce, n);
      iov->iov_len = n;
      return r;
    }
    /* SETREGSET needs the whole area: UML's prefix over the tracee's current state. */
    memcpy(bounce, iov->iov_base, n);
    return real(PTRACE_SETREGSET, pid, addr, &big);
  }
  return real(req, pid, addr, data);
}
"#;

/// The vendored cannelloni release the tunnel test runs (`third_party/`, GPL-2.0).
pub const CANNELLONI_SRC: &str = "third_party/cannelloni-2.1.2";

/// Builds cannelloni from [`CANNELLONI_SRC`] under `target_dir/cannelloni-build` (cmake, g++;
/// about 15 s once, then reused while the binary is newer than every source file) and returns
/// the binary. SCTP is off (the tunnel is UDP; lksctp-tools is not needed). gcc 12 reports a
/// `-Wrestrict` false positive in upstream's code, which its `-Werror` would turn into a
/// failure: that one warning stays a warning, the source stays as released.
///
/// # Errors
/// cmake or the compiler missing (the message names the apt packages) or failing.
pub fn build_cannelloni(repo: &Path, target_dir: &Path) -> Result<PathBuf> {
    let src = repo.join(CANNELLONI_SRC);
    let build = target_dir.join("cannelloni-build");
    let exe = build.join("cannelloni");
    let newest_src = fs::read_dir(&src)
        .with_context(|| format!("the vendored cannelloni source {}", src.display()))?
        .filter_map(|e| e.ok()?.metadata().ok()?.modified().ok())
        .max();
    let built = fs::metadata(&exe).and_then(|m| m.modified()).ok();
    if let (Some(b), Some(s)) = (built, newest_src)
        && b >= s
    {
        return Ok(exe);
    }
    let run = |args: &[&std::ffi::OsStr], what: &str| -> Result<()> {
        let out = Command::new("cmake").args(args).output().with_context(|| {
            format!("running cmake to {what} (install it: apt-get install cmake g++)")
        })?;
        if !out.status.success() {
            bail!(
                "cmake failed to {what}:\n{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(())
    };
    run(
        &[
            "-S".as_ref(),
            src.as_os_str(),
            "-B".as_ref(),
            build.as_os_str(),
            "-DSCTP_SUPPORT=OFF".as_ref(),
            "-DCMAKE_BUILD_TYPE=Release".as_ref(),
            "-DCMAKE_CXX_FLAGS=-Wno-error=restrict".as_ref(),
        ],
        "configure cannelloni",
    )?;
    run(
        &["--build".as_ref(), build.as_os_str(), "-j2".as_ref()],
        "build cannelloni",
    )?;
    if !exe.exists() {
        bail!("the cannelloni build produced no {}", exe.display());
    }
    Ok(exe)
}

/// One test executable built by cargo.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TestBinary {
    /// Target name (the file name under `tests/`).
    pub name: String,
    /// Path of the executable.
    pub path: PathBuf,
    /// Directory to run it in (its package's manifest directory), as `cargo test` does.
    pub cwd: PathBuf,
}

/// Extracts the test executables from `cargo test --no-run --message-format=json` output.
pub fn parse_cargo_messages(stdout: &str) -> Result<Vec<TestBinary>> {
    let mut out = Vec::new();
    for line in stdout.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["reason"] != "compiler-artifact" || v["profile"]["test"] != true {
            continue;
        }
        let kinds = v["target"]["kind"].as_array().cloned().unwrap_or_default();
        if !kinds.iter().any(|k| k == "test") {
            continue;
        }
        let Some(exe) = v["executable"].as_str() else {
            continue;
        };
        let manifest = v["manifest_path"]
            .as_str()
            .ok_or_else(|| anyhow!("cargo message without manifest_path: {line}"))?;
        let cwd = Path::new(manifest)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        out.push(TestBinary {
            name: v["target"]["name"].as_str().unwrap_or("?").to_string(),
            path: PathBuf::from(exe),
            cwd,
        });
    }
    Ok(out)
}

/// Where the vcan tests can run on this machine.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Environment {
    /// The host kernel has (or could create) vcan0 and vcan1.
    Host,
    /// Boot this UML kernel, whose modules live under `modules`.
    Uml {
        /// The UML kernel executable.
        kernel: PathBuf,
        /// `/usr/lib/uml/modules/<version>/kernel`.
        modules: PathBuf,
    },
}

fn iface_exists(name: &str) -> bool {
    Path::new("/sys/class/net").join(name).exists()
}

fn quiet(cmd: &mut Command) -> bool {
    cmd.stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// Tries to make vcan0 and vcan1 exist on the host; true when both are up.
fn host_vcan() -> bool {
    if !Path::new("/proc/net/can").exists() {
        // No CAN core in this kernel; try the module once (needs root and the module).
        quiet(Command::new("modprobe").arg("vcan"));
    }
    for name in INTERFACES {
        if !iface_exists(name) {
            quiet(Command::new("ip").args(["link", "add", "dev", name, "type", "vcan"]));
        }
        quiet(Command::new("ip").args(["link", "set", "up", name]));
    }
    INTERFACES.iter().all(|n| iface_exists(n))
}

/// Finds a bootable UML kernel and its CAN modules.
fn find_uml() -> Result<Environment> {
    let kernel = ["/usr/bin/linux", "/usr/bin/linux.uml"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .ok_or_else(|| anyhow!("no UML kernel (/usr/bin/linux)"))?;
    let base = Path::new("/usr/lib/uml/modules");
    let mut versions: Vec<PathBuf> = fs::read_dir(base)
        .with_context(|| format!("no UML modules in {}", base.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("kernel").is_dir())
        .collect();
    versions.sort();
    let modules = versions
        .pop()
        .ok_or_else(|| anyhow!("no UML module version under {}", base.display()))?
        .join("kernel");
    for m in UML_MODULES {
        if !modules.join(m).exists() {
            bail!("UML module {} missing", modules.join(m).display());
        }
    }
    if !["/usr/sbin/insmod", "/sbin/insmod"]
        .iter()
        .any(|p| Path::new(p).exists())
    {
        bail!("insmod not found (package kmod)");
    }
    if !["/usr/sbin/ip", "/sbin/ip", "/bin/ip", "/usr/bin/ip"]
        .iter()
        .any(|p| Path::new(p).exists())
    {
        bail!("ip not found (package iproute2)");
    }
    Ok(Environment::Uml { kernel, modules })
}

/// Picks the environment: host vcan first, then UML; an error names what to install.
///
/// `force_uml` skips the host check (to exercise the UML path on a laptop that has vcan).
pub fn detect(force_uml: bool) -> Result<Environment> {
    if !force_uml && host_vcan() {
        return Ok(Environment::Host);
    }
    find_uml().map_err(|e| {
        anyhow!(
            "cannot run the vcan tests: the host has no usable vcan0/vcan1 and User-Mode Linux \
             is not usable ({e}).\n  Either load vcan on the host (as root: modprobe vcan; \
             ip link add dev vcan0 type vcan; ip link add dev vcan1 type vcan),\n  or install \
             User-Mode Linux: apt-get install {APT_PACKAGES}"
        )
    })
}

/// Outcome of one test binary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BinaryResult {
    /// Test target name.
    pub name: String,
    /// Exit code (`None` if it was killed by a signal or never reported).
    pub code: Option<i32>,
}

impl BinaryResult {
    /// True when the binary exited with status 0.
    pub fn passed(&self) -> bool {
        self.code == Some(0)
    }
}

/// Runs the binaries on the host, in order, forwarding their output.
pub fn run_on_host(bins: &[TestBinary], args: &[String]) -> Result<Vec<BinaryResult>> {
    let mut results = Vec::new();
    for b in bins {
        println!("vcan-runner: host: running {}", b.name);
        let status: ExitStatus = Command::new(&b.path)
            .args(args)
            .current_dir(&b.cwd)
            .status()
            .with_context(|| format!("running {}", b.path.display()))?;
        results.push(BinaryResult {
            name: b.name.clone(),
            code: status.code(),
        });
    }
    Ok(results)
}

fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Writes the init script UML runs as PID 1.
pub fn init_script(
    modules: &Path,
    bins: &[TestBinary],
    args: &[String],
    env: &[(String, String)],
    status_dir: &Path,
) -> String {
    let mut s = String::new();
    s.push_str("#!/bin/sh\n# Generated by vcan-runner: PID 1 inside User-Mode Linux.\n");
    s.push_str("export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin\n");
    s.push_str("export HOME=/root RUST_BACKTRACE=1\n");
    for (k, v) in env {
        s.push_str(&format!("export {k}={}\n", shell_quote(v)));
    }
    s.push_str("mount -t proc proc /proc\nmount -t sysfs sysfs /sys\n");
    s.push_str("mount -t tmpfs tmpfs /run 2>/dev/null\n");
    let st = status_dir.display().to_string();
    s.push_str(&format!("ST={}\n", shell_quote(&st)));
    s.push_str("fail() { echo \"vcan-runner(uml): $*\"; echo \"setup=1\" > \"$ST/setup\"; sync; halt -f; }\n");
    for m in UML_MODULES {
        let p = modules.join(m).display().to_string();
        s.push_str(&format!(
            "insmod {} || fail \"insmod {m} failed\"\n",
            shell_quote(&p)
        ));
    }
    s.push_str("ip link set up lo\n");
    for i in INTERFACES {
        s.push_str(&format!(
            "ip link add dev {i} type vcan && ip link set up {i} || fail \"cannot create {i}\"\n"
        ));
    }
    s.push_str("echo \"setup=0\" > \"$ST/setup\"\n");
    s.push_str(
        "echo \"vcan-runner(uml): kernel $(uname -r) ($(uname -m)), $(nproc) CPU, interfaces: $(ls /sys/class/net | tr '\\n' ' ')\"\n",
    );
    let quoted_args: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
    for (i, b) in bins.iter().enumerate() {
        s.push_str(&format!(
            "echo \"vcan-runner(uml): running {name}\"\ncd {cwd} && {exe} {args}\necho $? > \"$ST/bin{i}\"\n",
            name = b.name,
            cwd = shell_quote(&b.cwd.display().to_string()),
            exe = shell_quote(&b.path.display().to_string()),
            args = quoted_args.join(" "),
        ));
    }
    s.push_str("echo done > \"$ST/finished\"\nsync\nhalt -f\n");
    s
}

/// Compiles the ptrace shim into `dir` and returns the path of the shared object.
pub fn build_shim(dir: &Path) -> Result<PathBuf> {
    let src = dir.join("uml_ptrace_shim.c");
    let so = dir.join("uml_ptrace_shim.so");
    fs::write(&src, PTRACE_SHIM_C)?;
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let out = Command::new(&cc)
        .args(["-O2", "-shared", "-fPIC", "-o"])
        .arg(&so)
        .arg(&src)
        .arg("-ldl")
        .output()
        .with_context(|| format!("running the C compiler `{cc}` (install gcc)"))?;
    if !out.status.success() {
        bail!(
            "compiling the UML ptrace shim failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(so)
}

/// Boots UML, runs the binaries inside, forwards the console and returns per-binary results.
pub fn run_in_uml(
    kernel: &Path,
    modules: &Path,
    bins: &[TestBinary],
    args: &[String],
    env: &[(String, String)],
    work_dir: &Path,
    timeout: Duration,
) -> Result<Vec<BinaryResult>> {
    let _ = fs::remove_dir_all(work_dir);
    fs::create_dir_all(work_dir).with_context(|| format!("creating {}", work_dir.display()))?;
    let work_dir = work_dir.canonicalize()?;
    let shim = build_shim(&work_dir)?;
    let script = work_dir.join("init.sh");
    fs::write(&script, init_script(modules, bins, args, env, &work_dir))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        fs::set_permissions(&script, fs::Permissions::from_mode(0o755))?;
    }
    let start = Instant::now();
    let mut child = Command::new(kernel)
        .env("LD_PRELOAD", &shim)
        .env("TMPDIR", "/dev/shm")
        .args([
            "mem=1G",
            "root=/dev/root",
            "rootfstype=hostfs",
            "rw",
            "quiet",
            "con=null",
            "con0=fd:0,fd:1",
        ])
        .arg(format!("init={}", script.display()))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", kernel.display()))?;
    let stdout = child.stdout.take().expect("piped stdout");
    let stderr = child.stderr.take().expect("piped stderr");
    let console_log = work_dir.join("console.log");
    let forward = std::thread::spawn(move || -> Vec<String> {
        let mut log = fs::File::create(console_log).ok();
        let mut tail = Vec::new();
        for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
            let line = line.trim_end_matches('\r').to_string();
            println!("uml| {line}");
            if let Some(f) = log.as_mut() {
                let _ = writeln!(f, "{line}");
            }
            tail.push(line);
            if tail.len() > 40 {
                tail.remove(0);
            }
        }
        tail
    });
    let errs = std::thread::spawn(move || {
        let mut s = String::new();
        for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
            s.push_str(&line);
            s.push('\n');
        }
        s
    });
    let status = loop {
        if let Some(st) = child.try_wait()? {
            break Some(st);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let tail = forward.join().unwrap_or_default();
    let stderr_text = errs.join().unwrap_or_default();
    println!(
        "vcan-runner: UML ran for {:.1} s",
        start.elapsed().as_secs_f64()
    );
    if status.is_none() {
        bail!(
            "UML did not finish within {} s; killed it",
            timeout.as_secs()
        );
    }
    let setup = fs::read_to_string(work_dir.join("setup")).unwrap_or_default();
    if setup.trim() != "setup=0" {
        bail!(
            "UML did not set up vcan (setup status {:?}).\nLast console lines:\n{}\nstderr:\n{}",
            setup.trim(),
            tail.join("\n"),
            stderr_text
        );
    }
    let mut results = Vec::new();
    for (i, b) in bins.iter().enumerate() {
        let code = fs::read_to_string(work_dir.join(format!("bin{i}")))
            .ok()
            .and_then(|s| s.trim().parse::<i32>().ok());
        results.push(BinaryResult {
            name: b.name.clone(),
            code,
        });
    }
    if !work_dir.join("finished").exists() {
        println!(
            "vcan-runner: UML stopped before the last binary finished; last console lines:\n{}",
            tail.join("\n")
        );
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_test_artifacts_only() {
        let msgs = r#"{"reason":"compiler-artifact","package_id":"x","manifest_path":"/w/vcan_tests/Cargo.toml","target":{"kind":["test"],"name":"smoke"},"profile":{"test":true},"executable":"/w/target/debug/deps/smoke-abc"}
{"reason":"compiler-artifact","manifest_path":"/w/vcan_tests/Cargo.toml","target":{"kind":["lib"],"name":"vcan_tests"},"profile":{"test":true},"executable":"/w/target/debug/deps/vcan_tests-1"}
{"reason":"compiler-artifact","manifest_path":"/w/vcan_tests/Cargo.toml","target":{"kind":["bin"],"name":"vcan-runner"},"profile":{"test":false},"executable":"/w/target/debug/vcan-runner"}
not json
{"reason":"build-finished","success":true}"#;
        let bins = parse_cargo_messages(msgs).unwrap();
        assert_eq!(
            bins,
            vec![TestBinary {
                name: "smoke".into(),
                path: "/w/target/debug/deps/smoke-abc".into(),
                cwd: "/w/vcan_tests".into(),
            }]
        );
    }

    #[test]
    fn init_script_loads_every_module_and_reports_each_binary() {
        let bins = vec![
            TestBinary {
                name: "a".into(),
                path: "/x/a".into(),
                cwd: "/x".into(),
            },
            TestBinary {
                name: "b".into(),
                path: "/x/b it's".into(),
                cwd: "/x".into(),
            },
        ];
        let s = init_script(
            Path::new("/m"),
            &bins,
            &["--test-threads=1".into()],
            &[("K".into(), "v".into())],
            Path::new("/st"),
        );
        for m in UML_MODULES {
            assert!(s.contains(&format!("/m/{m}")), "{m} missing");
        }
        assert!(s.contains("ip link add dev vcan0 type vcan"));
        assert!(s.contains("ip link add dev vcan1 type vcan"));
        assert!(s.contains("bin0") && s.contains("bin1"));
        assert!(s.contains(r"'/x/b it'\''s'"));
        assert!(s.contains("export K='v'"));
        assert!(s.trim_end().ends_with("halt -f"));
    }
}
