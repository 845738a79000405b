//! Every file shipped under `config/` loads, and the host files give what their old full
//! versions (before layered configuration, kept in `fixtures/`) gave; the swarm
//! configuration files' own comparison is in `ipc_types::config`'s tests.

use ipc_types::config::{LayeredConfig, Origin};
use ipc_types::SwarmConfig;
use launch::host::HostConfig;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A swarm configuration as the old loader read it: one full file, no defaults under it.
fn old_swarm_config(path: &Path) -> SwarmConfig {
    let text = std::fs::read_to_string(path).unwrap();
    let cfg: SwarmConfig = toml::from_str(&text).unwrap();
    cfg.validate().unwrap();
    cfg
}

/// A host file's swarm configuration: its files (relative to the workspace root, where
/// `swarm host` runs) over the defaults.
fn host_swarm_config(host: &HostConfig) -> LayeredConfig {
    let files: Vec<PathBuf> = host.swarm_config.iter().map(|f| root().join(f)).collect();
    LayeredConfig::load(&files, &[]).unwrap()
}

#[test]
fn every_shipped_config_file_loads() {
    let mut names: Vec<String> = std::fs::read_dir(root().join("config"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    // A new shipped file must be added here, with the kind of file it is.
    assert_eq!(
        names,
        [
            "default.toml",
            "host-followers.toml",
            "host-world.toml",
            "masia-same-tick.toml",
            "masia.toml",
            "raw-classical.toml"
        ]
    );
    for name in [
        "default.toml",
        "masia-same-tick.toml",
        "masia.toml",
        "raw-classical.toml",
    ] {
        LayeredConfig::load(&[root().join("config").join(name)], &[])
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    for name in ["host-world.toml", "host-followers.toml"] {
        let host = HostConfig::load(&root().join("config").join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        host_swarm_config(&host);
    }
}

#[test]
fn the_shipped_host_files_equal_their_old_full_files() {
    for name in ["host-world", "host-followers"] {
        let new = HostConfig::load(&root().join(format!("config/{name}.toml"))).unwrap();
        let old = HostConfig::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/{name}.old.toml")),
        )
        .unwrap();
        // The old file named the full default file; the new one names none.
        assert_eq!(old.swarm_config, [PathBuf::from("config/default.toml")]);
        assert!(new.swarm_config.is_empty(), "{name}");
        let new_swarm = host_swarm_config(&new);
        assert_eq!(new_swarm.changed().count(), 0, "{name}: the defaults alone");
        assert_eq!(
            *new_swarm,
            old_swarm_config(&root().join(&old.swarm_config[0])),
            "{name}"
        );
        let mut old_host = old.clone();
        old_host.swarm_config.clear();
        assert_eq!(new, old_host, "{name}: every host key as before");
    }
}

#[test]
fn a_host_file_layers_its_swarm_config_files_in_order() {
    let dir = std::env::temp_dir().join(format!("host-layers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (a, b) = (dir.join("a.toml"), dir.join("b.toml"));
    std::fs::write(&a, "[lockstep]\nmax_ticks = 100\npace_hz = 10.0\n").unwrap();
    std::fs::write(&b, "[lockstep]\nmax_ticks = 200\n").unwrap();
    let host_file = dir.join("host.toml");
    std::fs::write(
        &host_file,
        format!(
            "name = \"h\"\nfollowers = 2\nworld = true\nswarm_config = [{:?}, {:?}]\n\
             [tunnel]\nlisten = [\"tcp/10.0.0.1:7447\"]\n",
            a.display().to_string(),
            b.display().to_string()
        ),
    )
    .unwrap();
    let host = HostConfig::load(&host_file).unwrap();
    let cfg = LayeredConfig::load(&host.swarm_config, &["lockstep.pace_hz=20".into()]).unwrap();
    assert_eq!(cfg.lockstep.max_ticks, 200);
    assert_eq!(cfg.lockstep.pace_hz, 20.0);
    assert_eq!(cfg.origin("lockstep.max_ticks"), Some(&Origin::File(b)));
    std::fs::remove_dir_all(&dir).unwrap();
}
