//! Captures the git commit the gateway is built from, for the J1939 identification answers
//! (software identification, PGN 65242) and the log metadata: the compile-time variable
//! `GATEWAY_BUILD_COMMIT`, 12 hex digits, with `-dirty` when tracked files had uncommitted
//! changes at the last index change.
//!
//! Works from a fresh clone (asks `git`) and from a tarball without `.git`: there, or to
//! override, `EXCAVATOR_GIT_COMMIT` set at build time is used as given (a release script knows
//! the commit it packed; the same variable packaging sets at run time for the logs), else
//! `unknown`. A build never fails over this.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?;
    Some(s.trim().to_owned())
}

/// `true` when the git work tree around us is this workspace's own (a tarball unpacked inside
/// some other repository must not report that repository's commit).
fn own_checkout() -> bool {
    let workspace = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let top = git(&["rev-parse", "--show-toplevel"]);
    match (top, workspace.canonicalize()) {
        (Some(t), Ok(w)) => std::path::Path::new(&t)
            .canonicalize()
            .is_ok_and(|t| t == w),
        _ => false,
    }
}

/// Printable ASCII without `*` (the J1939 identification field delimiter), at most 40 bytes.
fn clean(s: &str) -> String {
    s.chars()
        .filter(|c| c.is_ascii_graphic() && *c != '*')
        .take(40)
        .collect()
}

fn main() {
    println!("cargo:rerun-if-env-changed=EXCAVATOR_GIT_COMMIT");
    let commit = if let Ok(c) = std::env::var("EXCAVATOR_GIT_COMMIT") {
        clean(&c)
    } else if let Some(head) = git(&["rev-parse", "--short=12", "HEAD"]).filter(|_| own_checkout())
    {
        // Rebuild when HEAD moves (a commit, a checkout) or the index changes (dirty state).
        for p in ["HEAD", "index", "packed-refs"] {
            if let Some(path) = git(&["rev-parse", "--git-path", p]) {
                let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
                println!("cargo:rerun-if-changed={}", path.display());
            }
        }
        if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"])
            && let Some(path) = git(&["rev-parse", "--git-path", &r])
        {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
            println!("cargo:rerun-if-changed={}", path.display());
        }
        let dirty =
            git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
        clean(&if dirty { format!("{head}-dirty") } else { head })
    } else {
        "unknown".to_owned()
    };
    let commit = if commit.is_empty() {
        "unknown".to_owned()
    } else {
        commit
    };
    println!("cargo:rustc-env=GATEWAY_BUILD_COMMIT={commit}");
}
