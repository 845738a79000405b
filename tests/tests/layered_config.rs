//! End-to-end: the binaries take configuration in layers (issue 35): files holding only what
//! they change, later ones winning, `--set key=value` over them; the launcher hands its
//! processes the effective configuration as one file, and `swarm config show` says where
//! each value came from.

use std::path::Path;
use swarm_tests::*;

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// Runs `cmd`; returns (success, stdout, stderr).
fn output(cmd: &mut std::process::Command) -> (bool, String, String) {
    let out = cmd.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_partial_file_is_refused_only_for_what_it_gets_wrong() {
    let _g = serial();
    let dir = scratch("partial-config");
    // The file: one key, out of range. The error names the key and the file.
    let bad = write(&dir, "bad.toml", "[physics]\ndt = -1.0\n");
    for (bin, args) in [
        ("world", vec!["run", "--followers", "3", "--config", &bad]),
        ("leader", vec!["--config", &bad]),
        ("follower", vec!["--id", "0", "--config", &bad]),
        ("swarm", vec!["run", "--followers", "3", "--config", &bad]),
        ("swarm", vec!["config", "show", "--config", &bad]),
    ] {
        let (ok, _, err) = output(command(bin).args(&args));
        assert!(!ok, "{bin} {args:?}");
        assert!(
            err.contains(&format!("config key `physics.dt` (in {bad})"))
                && !err.contains("missing field"),
            "{bin}: {err}"
        );
    }
    // Unknown keys, bad types and a --set without `=` name the key and the layer.
    let typo = write(&dir, "typo.toml", "[physics]\ndtt = 0.1\n");
    for (args, needle) in [
        (
            vec!["--config", typo.as_str()],
            format!("`physics.dtt` (in {typo})"),
        ),
        (
            vec!["--set", "physics.dt=fast"],
            "`physics.dt` (from --set physics.dt=fast)".into(),
        ),
        (
            vec!["--set", "physics.dt"],
            "--set physics.dt: expected key=value".into(),
        ),
        (
            vec!["--set", "lockstep.max_tick=5"],
            "`lockstep.max_tick` (from --set lockstep.max_tick=5)".into(),
        ),
    ] {
        let (ok, _, err) = output(command("swarm").args(["config", "show"]).args(&args));
        assert!(
            !ok && err.contains(&needle),
            "{args:?}: {needle:?} not in {err}"
        );
    }
}

#[test]
fn config_show_prints_every_key_with_its_origin() {
    let _g = serial();
    let dir = scratch("config-show");
    let a = write(
        &dir,
        "a.toml",
        "[physics]\ndt = 0.05\n[lockstep]\nmax_ticks = 50\n",
    );
    let b = write(&dir, "b.toml", "[lockstep]\nmax_ticks = 70\n");
    let (ok, out, err) = output(command("swarm").args([
        "config",
        "show",
        "--config",
        &a,
        "--config",
        &b,
        "--set",
        "broadcast.scheme=raw",
    ]));
    assert!(ok, "{err}");
    let line = |key: &str| {
        out.lines()
            .find(|l| l.starts_with(&format!("{key} = ")))
            .unwrap_or_else(|| panic!("{key} not in\n{out}"))
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
    };
    assert_eq!(line("physics.dt"), format!("physics.dt = 0.05 # {a}"));
    assert_eq!(
        line("lockstep.max_ticks"),
        format!("lockstep.max_ticks = 70 # {b}")
    );
    assert_eq!(
        line("broadcast.scheme"),
        "broadcast.scheme = \"raw\" # --set broadcast.scheme=raw"
    );
    assert_eq!(line("physics.damping"), "physics.damping = 0.25 # default");
}

#[test]
fn the_launchers_processes_read_the_effective_configuration() {
    let _g = serial();
    let dir = scratch("effective-config");
    let a = write(
        &dir,
        "a.toml",
        "[lockstep]\nmax_ticks = 30\n[channel]\nsnr_db = 1.0\n",
    );
    let b = write(&dir, "b.toml", "[lockstep]\nmax_ticks = 40\n");
    let run_dir = dir.join("run");
    let (status, out) = run_launcher(&[
        "--followers",
        "2",
        "--no-kill",
        "--config",
        &a,
        "--config",
        &b,
        "--set",
        "channel.snr_db=-3",
        "--scheme",
        "raw",
        "--instance",
        &instance("effective"),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    // 40 ticks may be too few to form; what matters is what each process read.
    assert!(status.code().is_some(), "{out}");
    let effective = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    for line in [
        "lockstep.max_ticks = 40",
        "channel.snr_db = -3",
        "broadcast.scheme = \"raw\"",
    ] {
        assert!(effective.contains(line), "{line:?} not in\n{effective}");
    }
    assert!(effective.contains(&format!("# {b}")), "{effective}");
    assert!(
        effective.contains("# --set channel.snr_db=-3"),
        "{effective}"
    );
    assert!(effective.contains("# --scheme raw"), "{effective}");
    let text = std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json");
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The world: b's cap and the --set SNR; the followers: the scheme and the SNR.
    assert_eq!(s["ticks"], 40, "{out}");
    assert_eq!(s["channel"], "Awgn -3 dB", "{out}");
    assert_eq!(s["scheme"], "raw");
    let follower = std::fs::read_to_string(run_dir.join("logs/follower-1.log")).unwrap();
    assert!(follower.contains("snr_db=-3.0"), "{follower}");
    for name in ["world", "leader", "follower-0", "follower-1"] {
        let log = std::fs::read_to_string(run_dir.join(format!("logs/{name}.log"))).unwrap();
        assert!(!log.contains("\nerror: "), "{name}: {log}");
    }
}
