//! Before anything is spawned: every model file the run's processes will load, loaded the
//! way they load it (the leader's encoder through `leader::scheme::encoder`, each
//! follower's decoder, detector and policy through `follower::agent::Models`), so a
//! missing or corrupt weight file stops the launch with one error naming the file and the
//! configuration key that points there, instead of every follower failing at start-up.

use follower::agent::Models;
use ipc_types::config::LayeredConfig;
use ipc_types::SchemeId;
use std::path::Path;

/// One model that does not load.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelProblem {
    /// Who needs it: `the leader`, `followers 0-2`.
    pub needed_by: String,
    /// The configuration key naming the model (`extraction.detector`), when one does.
    pub key: Option<&'static str>,
    /// What the loader said (it names the file).
    pub error: String,
}

/// The models of a run that do not load; nothing was started.
#[derive(Debug, thiserror::Error)]
#[error("{}", self.text())]
pub struct PreflightError {
    /// Every problem, each once.
    pub problems: Vec<ModelProblem>,
    /// Each problem's key with its value and where that was set, in the same order.
    keys: Vec<Option<String>>,
}

impl PreflightError {
    fn text(&self) -> String {
        let mut out = String::from("a model the run needs does not load, so nothing was started:");
        for (p, key) in self.problems.iter().zip(&self.keys) {
            out += "\n  ";
            if let Some(key) = key {
                out += &format!("{key}: ");
            }
            out += &format!("{} (needed by {})", p.error, p.needed_by);
        }
        out
    }
}

/// Loads every model the leader (when `leader`) and the followers `followers` will load
/// under `cfg`; each follower's decoder is `id mod K`, so one follower per decoder is
/// enough, and the detector and policy are the same for all.
pub fn check(cfg: &LayeredConfig, leader: bool, followers: &[usize]) -> Result<(), PreflightError> {
    let scheme = SchemeId::from_name(&cfg.broadcast.scheme).unwrap_or(SchemeId::Raw);
    let codec = Path::new(&cfg.broadcast.codec);
    let mut problems: Vec<ModelProblem> = Vec::new();
    if leader {
        if let Err(e) = leader::scheme::encoder(scheme, codec, cfg) {
            let key =
                matches!(e, leader::scheme::SchemeError::Store(_)).then_some("broadcast.codec");
            problems.push(ModelProblem {
                needed_by: "the leader".into(),
                key,
                error: format!("broadcast scheme {}: {e}", scheme.name()),
            });
        }
    }
    // A codec directory that cannot say how many decoders it holds fails on the first
    // follower's load, with the loader's own error.
    let decoders = match scheme {
        SchemeId::Semantic => follower::codec::receivers(codec).unwrap_or(1).max(1),
        _ => 1,
    };
    let mut follower_problems: Vec<(ModelProblem, Vec<usize>)> = Vec::new();
    let mut loaded_decoders = Vec::new();
    for &id in followers {
        if loaded_decoders.contains(&(id % decoders)) {
            continue;
        }
        loaded_decoders.push(id % decoders);
        if let Err(e) = Models::load(cfg, id) {
            let problem = ModelProblem {
                needed_by: String::new(),
                key: e.model_key(),
                error: e.to_string(),
            };
            match follower_problems.iter_mut().find(|(p, _)| *p == problem) {
                Some((_, ids)) => ids.push(id),
                None => follower_problems.push((problem, vec![id])),
            }
        }
    }
    if cfg.controller.kind == "masia" {
        let over: Vec<usize> = followers
            .iter()
            .copied()
            .filter(|&id| id >= follower::masia::MAX_SLOTS)
            .collect();
        if !over.is_empty() {
            problems.push(ModelProblem {
                needed_by: crate::report::followers_named(&over),
                key: Some("controller.kind"),
                error: format!(
                    "MASIA has {} message slots, so at most {} followers",
                    follower::masia::MAX_SLOTS,
                    follower::masia::MAX_SLOTS
                ),
            });
        }
    }
    for (mut p, ids) in follower_problems {
        // A detector or policy problem is every follower's; a decoder's, those using it.
        let users: Vec<usize> = if p.key == Some("broadcast.codec") {
            followers
                .iter()
                .copied()
                .filter(|f| ids.iter().any(|id| id % decoders == f % decoders))
                .collect()
        } else {
            followers.to_vec()
        };
        p.needed_by = crate::report::followers_named(&users);
        problems.push(p);
    }
    if problems.is_empty() {
        return Ok(());
    }
    // The key as the configuration has it, and where it was set.
    let keys = problems
        .iter()
        .map(|p| {
            let key = p.key?;
            let value = cfg.value(key).map_or(String::new(), |v| format!(" = {v}"));
            let origin = cfg.origin(key).map_or(String::new(), |o| o.note());
            Some(format!("{key}{value}{origin}"))
        })
        .collect();
    Err(PreflightError { problems, keys })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::config::Layers;

    fn workspace() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    /// The shipped models with `sets` applied (paths relative to the workspace root).
    fn config(sets: &[String]) -> LayeredConfig {
        let mut l = Layers::new();
        let root = workspace();
        for (key, rel) in [
            ("broadcast.codec", "models/codec/semantic"),
            ("extraction.detector", "models/detector/detector"),
            ("controller.policy", "models/policy/semantic/hybrid"),
        ] {
            l.value(
                key,
                toml::Value::String(root.join(rel).display().to_string()),
                ipc_types::config::Origin::Option("the workspace's model".into()),
            )
            .unwrap();
        }
        for s in sets {
            l.set(s).unwrap();
        }
        l.finish().unwrap()
    }

    #[test]
    fn the_shipped_models_load() {
        check(&config(&[]), true, &[0, 1, 2, 3]).unwrap();
    }

    #[test]
    fn a_corrupt_detector_is_one_error_naming_file_key_and_origin() {
        let dir = std::env::temp_dir().join(format!("preflight-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let stem = dir.join("detector");
        let shipped = workspace().join("models/detector/detector");
        let bytes = std::fs::read(shipped.with_extension("safetensors")).unwrap();
        std::fs::write(stem.with_extension("safetensors"), &bytes[..100]).unwrap();
        std::fs::copy(shipped.with_extension("json"), stem.with_extension("json")).unwrap();
        let set = format!("extraction.detector={}", stem.display());
        let e = check(&config(std::slice::from_ref(&set)), true, &[0, 1, 2]).unwrap_err();
        assert_eq!(e.problems.len(), 1, "{e}");
        let text = e.to_string();
        assert!(text.contains("detector.safetensors"), "{text}");
        assert!(text.contains(&format!("(from --set {set})")), "{text}");
        assert!(text.contains("needed by followers 0-2"), "{text}");
        assert!(text.contains("nothing was started"), "{text}");
        // Without followers (a host with only the world and the leader) it is not needed.
        check(&config(&[set]), true, &[]).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_missing_codec_is_the_leaders_and_every_followers() {
        let set = "broadcast.codec=/nonexistent/codec".to_string();
        let e = check(&config(&[set]), true, &[0, 1, 2, 3]).unwrap_err();
        let text = e.to_string();
        assert_eq!(e.problems.len(), 2, "{text}");
        assert_eq!(e.problems[0].needed_by, "the leader");
        assert_eq!(e.problems[1].needed_by, "followers 0-3");
        assert!(text.contains("/nonexistent/codec/"), "{text}");
        // Nothing learned, nothing to load.
        let raw = [
            "broadcast.scheme=raw".to_string(),
            "extraction.method=components".into(),
            "controller.kind=classical".into(),
            "broadcast.codec=/nonexistent/codec".into(),
        ];
        check(&config(&raw), true, &[0, 1]).unwrap();
    }
}
