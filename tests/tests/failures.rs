//! End-to-end: a run that cannot start or that loses a process says why, first (issue 35).
//! The weight files are a copy of `models/` in the test's scratch directory, pointed at by
//! `--set` or a partial `--config`; the shipped models are never touched.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use swarm_tests::*;

fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).unwrap()
}

/// A copy of the shipped `models/` under `dir`.
fn copy_of_models(dir: &Path) -> PathBuf {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let target = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy(&e.path(), &target);
            } else {
                std::fs::copy(e.path(), target).unwrap();
            }
        }
    }
    let models = dir.join("models");
    copy(&workspace_root().join("models"), &models);
    models
}

/// Cuts `file` to its first `len` bytes: a truncated download.
fn truncate(file: &Path, len: usize) {
    let bytes = std::fs::read(file).unwrap();
    assert!(bytes.len() > len);
    std::fs::write(file, &bytes[..len]).unwrap();
}

#[test]
fn a_corrupt_detector_stops_the_launch_naming_the_file_and_the_key() {
    let _g = serial();
    let dir = scratch("corrupt-detector");
    let models = copy_of_models(&dir);
    truncate(&models.join("detector/detector.safetensors"), 5);
    let stem = models.join("detector/detector");
    let set = format!("extraction.detector={}", stem.display());
    let run_dir = dir.join("run");
    let t0 = Instant::now();
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--no-kill",
        "--set",
        &set,
        "--instance",
        &instance("corrupt"),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    assert_eq!(status.code(), Some(1), "{out}");
    for needle in [
        "nothing was started",
        &format!("{}.safetensors", stem.display()),
        &format!(
            "extraction.detector = {:?} (from --set {set})",
            stem.display().to_string()
        ),
        "needed by followers 0-2",
    ] {
        assert!(out.contains(needle), "{needle:?} not in:\n{out}");
    }
    assert!(
        !run_dir.join("logs/world.log").exists() && !run_dir.join("logs/follower-0.log").exists(),
        "a process was started"
    );
    assert!(
        t0.elapsed() < Duration::from_secs(30),
        "took {:?}",
        t0.elapsed()
    );
    // A follower started by hand with the same file fails alone, naming it.
    let out = command("follower")
        .args([
            "--id",
            "0",
            "--instance",
            &instance("corrupt1"),
            "--set",
            &set,
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("detector.safetensors"), "{err}");
}

#[test]
fn a_missing_policy_named_by_a_partial_config_stops_the_launch() {
    let _g = serial();
    let dir = scratch("missing-policy");
    let models = copy_of_models(&dir);
    std::fs::remove_file(models.join("policy/semantic/hybrid.safetensors")).unwrap();
    let stem = models.join("policy/semantic/hybrid");
    let partial = dir.join("policy.toml");
    std::fs::write(
        &partial,
        format!("[controller]\npolicy = {:?}\n", stem.display().to_string()),
    )
    .unwrap();
    let (status, out) = run_launcher(&[
        "--followers",
        "2",
        "--no-kill",
        "--config",
        partial.to_str().unwrap(),
        "--instance",
        &instance("nopolicy"),
        "--run-dir",
        dir.join("run").to_str().unwrap(),
    ]);
    assert_eq!(status.code(), Some(1), "{out}");
    for needle in [
        "nothing was started",
        "hybrid.safetensors",
        &format!(
            "controller.policy = {:?} (in {})",
            stem.display().to_string(),
            partial.display()
        ),
        "needed by followers 0-1",
    ] {
        assert!(out.contains(needle), "{needle:?} not in:\n{out}");
    }
}

#[test]
fn a_follower_that_panics_mid_run_is_named_with_its_error_and_is_the_cause() {
    let _g = serial();
    let dir = scratch("panic-mid-run");
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--no-kill",
        "--max-ticks",
        "300",
        "--panic-follower",
        "1",
        "--panic-at-tick",
        "100",
        "--instance",
        &instance("panic"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    // The swarm re-forms without it: an unexpected death, every formation reached.
    assert_eq!(status.code(), Some(4), "{out}");
    let failed = out
        .lines()
        .find(|l| l.trim_start().starts_with("follower 1 failed at tick "))
        .unwrap_or_else(|| panic!("no failure line in:\n{out}"));
    assert!(
        failed.contains("panicked at follower/src/agent.rs:")
            && failed.contains("fault injection: follower 1 panics at tick 100"),
        "{failed}"
    );
    // Listed first, before the flight, and named as the cause in the result.
    let header = out.find("swarm: 3 followers").expect("the summary");
    assert!(out[header..].find(failed).unwrap() < out[header..].find("formation for 3").unwrap());
    let result = out.lines().find(|l| l.contains("result:")).unwrap();
    assert!(
        result.contains("result: UNEXPECTED DEATH: follower 1 failed at tick")
            && result.contains("fault injection")
            && result.ends_with("(exit 4)"),
        "{result}"
    );
    let s = summary(&dir);
    let f = &s["process_failures"][0];
    assert_eq!(f["role"]["follower"], 1, "{s}");
    assert_eq!(f["at_startup"], false);
    assert_eq!(f["status"], "exited with status 101");
    assert!(f["tick"].as_u64().unwrap() >= 100, "{f}");
    assert_eq!(s["exit_code"], 4);
    assert_eq!(s["process_failures"].as_array().unwrap().len(), 1, "{s}");
}

#[test]
fn a_follower_that_fails_at_start_up_stops_the_run_at_once_and_is_the_cause() {
    let _g = serial();
    let dir = scratch("panic-at-start");
    let t0 = Instant::now();
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--panic-follower",
        "2",
        "--panic-at-tick",
        "0",
        "--instance",
        &instance("panic0"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(status.code(), Some(6), "{out}");
    // Not after the world's 60 s start-up timeout: at once.
    assert!(
        t0.elapsed() < Duration::from_secs(30),
        "took {:?}",
        t0.elapsed()
    );
    assert!(
        out.contains("follower 2 failed at start-up: panicked at follower/src/agent.rs:"),
        "{out}"
    );
    assert!(out.contains("stopped at start-up"), "{out}");
    let result = out.lines().find(|l| l.contains("result:")).unwrap();
    assert!(
        result.contains("result: FAILED: follower 2 failed at start-up: panicked")
            && !result.contains("interrupted")
            && result.ends_with("(exit 6)"),
        "{result}"
    );
    let s = summary(&dir);
    assert_eq!(s["exit_code"], 6);
    assert_eq!(s["process_failures"][0]["at_startup"], true);
    // Every other process was stopped, not failed.
    assert_eq!(s["process_failures"].as_array().unwrap().len(), 1, "{s}");
}
