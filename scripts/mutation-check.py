#!/usr/bin/env python3
"""Mutation check of the safety supervisor (issue 13): disable one check at a time, run the
test that stands for it, and require it to go red; restore the source after each.

Usage: scripts/mutation-check.py [--out docs/safety/mutation-check.md] [NAME ...]

Each mutation is a textual edit that must match exactly once (so a refactor that moves a
check makes this script fail loudly instead of testing nothing). Prints one JSON line per
mutation and writes a Markdown table. Exit status 1 if any mutation survives (its test stays
green) or cannot be applied.
"""

import argparse
import json
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
CORE = "gateway/core/src"

# name, file, old, new, test target, test name filter, what the mutation disables
MUTATIONS = [
    ("liveness", f"{CORE}/safety/mod.rs",
     "        let s = est.last_sample_ns;\n        let faults = [",
     "        if true { return None; }\n        let s = est.last_sample_ns;\n        let faults = [",
     "safety", "sensor_liveness_per_device", "sensor and device timeouts"),
    ("consistency", f"{CORE}/safety/mod.rs",
     "        if let Some((rb, ra)) = est.rolls {",
     "        if true { return None; }\n        if let Some((rb, ra)) = est.rolls {",
     "safety", "inter_sensor_consistency", "roll agreement, encoder speed field"),
    ("geometry", f"{CORE}/safety/mod.rs",
     "        if !(e.valid[1] && e.valid[2]) {\n            return None;\n        }",
     "        if true {\n            return None;\n        }",
     "safety", "joint_limit_and_workspace", "joint limits and workspace"),
    ("motion_plausibility", f"{CORE}/safety/response.rs",
     "                if !(moved >= need) {",
     "                if false && !(moved >= need) {",
     "safety", "a_stuck_sensor_that_still_shows_noise", "command vs joint motion (no_response)"),
    ("frozen_reading", f"{CORE}/safety/response.rs",
     "            if expect_change[s] && identical[s] >= limit {",
     "            if false && expect_change[s] && identical[s] >= limit {",
     "safety", "a_frozen_sensor_is_caught", "bit-identical readings while moving"),
    ("valve_feedback", f"{CORE}/safety/mod.rs",
     "            if f.error {\n                return Some(Trip::new(Fault::ValveMismatch, j as f64, 0.0));\n            }\n            let contradicts = f.flow.is_finite()",
     "            if f.error {\n                return Some(Trip::new(Fault::ValveMismatch, j as f64, 0.0));\n            }\n            let contradicts = false && f.flow.is_finite()",
     "safety", "valve_feedback_contradicting_the_command", "valve flow against the command"),
    ("link_loss", f"{CORE}/safety/mod.rs",
     "        (age > self.link_timeout_ns).then(|| {",
     "        (false && age > self.link_timeout_ns).then(|| {",
     "safety", "link_loss_latches_the_safe_state", "heartbeat timeout"),
    ("link_supervision_local", f"{CORE}/core/modes.rs",
     "            _ if newest.is_some() => newest,\n            Origin::Link(s) => Some((s, now_ns)),\n            Origin::Local => None,",
     "            _ if newest.is_some() && origin != Origin::Local => newest,\n            Origin::Link(s) => Some((s, now_ns)),\n            Origin::Local => None,",
     "mode_changes", "a_local_run_with_the_link_enabled_is_supervised", "local motion supervised by the station"),
    ("link_commander_only", f"{CORE}/core/mod.rs",
     "                if let Some((s, t)) = self.commander.as_mut()\n                    && *s == r.session\n",
     "                if let Some((_s, t)) = self.commander.as_mut()\n",
     "mode_changes", "only_the_commanding_stations_heartbeat", "only the supervising station's heartbeat counts"),
    ("link_rejects", f"{CORE}/safety/mod.rs",
     "        (recent >= self.rejects_to_trip).then(|| {",
     "        (false && recent >= self.rejects_to_trip).then(|| {",
     "link_flood", "authenticated_replays_still_trip_link_rejects", "authenticated anomalies in a window"),
    ("link_flood", f"{CORE}/safety/mod.rs",
     "        if !authenticated {\n            return self.flood.junk(now_ns);\n        }",
     "        if !authenticated {\n            let _ = self.flood.junk(now_ns);\n            return None;\n        }",
     "link_flood", "a_flood_of_200k_forged_datagrams", "sustained junk rate"),
    ("log_failure", f"{CORE}/core/mod.rs",
     "        if state == crate::logging::LogState::Ok {\n            return;\n        }",
     "        if state == crate::logging::LogState::Ok || true {\n            return;\n        }",
     "log_disk_full", "a_stopped_log_latches_log_failure", "a stopped log is a fault"),
    ("foreign_commander", f"{CORE}/core/mod.rs",
     "        if self.busmap.is_gateway_command(frame) {",
     "        if false && self.busmap.is_gateway_command(frame) {",
     "safety", "our_source_address", "a second node commanding in our name"),
    ("restored_faults", f"{CORE}/core/mod.rs",
     "        for f in opts.restored_faults.iter() {\n            latch.trip(0, Trip::new(f, f64::NAN, f64::NAN));\n        }",
     "        for f in opts.restored_faults.iter().take(0) {\n            latch.trip(0, Trip::new(f, f64::NAN, f64::NAN));\n        }",
     "restart", "restored_faults_come_up_faulted", "latched faults survive a restart"),
    ("loop_overrun", f"{CORE}/safety/mod.rs",
     "        let n = (self.overrun_bits & self.overrun_mask).count_ones();\n        (n >= self.max_overruns).then(|| {",
     "        let n = (self.overrun_bits & self.overrun_mask).count_ones();\n        (false && n >= self.max_overruns).then(|| {",
     "safety", "loop_overrun", "late ticks in a window"),
    ("bus_off", f"{CORE}/safety/mod.rs",
     "        off.then(|| Trip::new(Fault::BusOff, 1.0, 0.0))",
     "        (false && off).then(|| Trip::new(Fault::BusOff, 1.0, 0.0))",
     "safety", "bus_off_latches", "bus-off"),
    ("rate_plausibility", "gateway/core/src/estimator.rs",
     "            if !(jump <= allowed) {",
     "            if false && !(jump <= allowed) {",
     "safety", "rate_plausibility_against_the_actuator_speed", "sample jumps faster than the joint"),
    ("range_plausibility", "gateway/core/src/estimator.rs",
     "        if !(ch.range_rad[0]..=ch.range_rad[1]).contains(&p) {",
     "        if false && !(ch.range_rad[0]..=ch.range_rad[1]).contains(&p) {",
     "safety", "range_plausibility", "inclinometer range"),
    ("figure_of_merit", "gateway/core/src/estimator.rs",
     "        let Some(p) = r.pitch.usable() else {",
     "        let Some(p) = r.pitch.value.value() else {",
     "safety", "figure_of_merit_and_not_available", "figure of merit / not available"),
    ("command_freshness", f"{CORE}/core/tick.rs",
     "            Some((_, u, rpm, src)) if age_ns <= self.cmd_max_age_ns => {",
     "            Some((_, u, rpm, src)) if true => {",
     "safety", "command_freshness", "held command age"),
    ("controller_output_checks", f"{CORE}/core/tick.rs",
     "            Ok(()) if !(o.u.iter().all(|v| v.is_finite()) && o.engine_rpm.is_finite()) => {",
     "            Ok(()) if false => {",
     "safety", "controller_nan_out_of_range_error_and_overrun", "controller output finite"),
    ("rate_limit", f"{CORE}/safety/mod.rs",
     "            let v = sat.clamp(p - self.step_max[j], p + self.step_max[j]);",
     "            let v = sat;",
     "safety", "output_saturation_and_rate_limit", "valve command rate limit"),
    ("reset_timeout", f"{CORE}/safety/reset.rs",
     "        if now_ns.saturating_sub(self.started_ns) >= self.timeout_ns {",
     "        if false && now_ns.saturating_sub(self.started_ns) >= self.timeout_ns {",
     "safety", "reset_timeout", "reset-to-start timeout"),
    ("reset_path", f"{CORE}/safety/reset.rs",
     "            if inside && !x.is_zero() {\n                return Some(x);",
     "            if false && inside && !x.is_zero() {\n                return Some(x);",
     "mode_changes", "reset_to_start_is_refused_when_its_path", "reset path against the workspace"),
    ("stale_goal", f"{CORE}/core/mod.rs",
     "        self.pending_goal = None;\n        self.last_cmd = None;",
     "        self.last_cmd = None;",
     "mode_changes", "a_goal_sent_before_a_stop", "pending goal cleared on a mode change"),
]


def run(cmd):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/safety/mutation-check.md")
    ap.add_argument("names", nargs="*")
    a = ap.parse_args()
    todo = [m for m in MUTATIONS if not a.names or m[0] in a.names]
    rows = []
    bad = 0
    for name, file, old, new, target, test, what in todo:
        path = ROOT / file
        text = path.read_text()
        n = text.count(old)
        t0 = time.time()
        if n != 1:
            verdict, detail = "not applied", f"pattern found {n} times"
        else:
            path.write_text(text.replace(old, new))
            try:
                r = run(["cargo", "test", "-q", "-p", "gateway-core", "--test", target, "--", test])
            finally:
                path.write_text(text)
            out = r.stdout + r.stderr
            if "error[" in out or "could not compile" in out:
                verdict, detail = "not applied", "mutant does not compile"
            elif r.returncode != 0:
                verdict, detail = "killed", "test red"
            else:
                verdict, detail = "SURVIVED", "test stayed green"
        ok = verdict == "killed"
        bad += not ok
        row = {"mutation": name, "disables": what, "file": file, "test": f"{target}::{test}",
               "verdict": verdict, "detail": detail, "seconds": round(time.time() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = ROOT / a.out
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# Mutation check of the safety supervisor", "",
             "Generated by `scripts/mutation-check.py`: each check disabled alone, its test run.",
             "", "| mutation | disables | test | verdict |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['mutation']}` | {r['disables']} | `{r['test']}` | {r['verdict']} |")
    out.write_text("\n".join(lines) + "\n")
    print(json.dumps({"mutations": len(rows), "killed": len(rows) - bad, "not_killed": bad}))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
