//! Model files: weights as safetensors with a small JSON manifest beside them,
//! `<stem>.safetensors` + `<stem>.json`. Every learned model of the project (codec encoder
//! and decoders, detector) is saved and loaded through here, so a missing, corrupt or
//! mismatched file is always the same clear error naming the file.

use candle_nn::VarMap;
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// A model file that cannot be written or used.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The manifest is missing, unreadable or not the expected JSON.
    #[error("model manifest {path}: {detail}")]
    Manifest { path: String, detail: String },
    /// The manifest describes another network than this build's.
    #[error("model {path} was built for {found}; this build expects {expected}")]
    Incompatible {
        path: String,
        found: String,
        expected: String,
    },
    /// The weights are missing, corrupt, lack a tensor or have a wrong shape.
    #[error("model weights {path}: {detail}")]
    Weights { path: String, detail: String },
}

/// The two files of a model: `(<stem>.safetensors, <stem>.json)`.
pub fn paths(stem: &Path) -> (PathBuf, PathBuf) {
    let with = |ext: &str| {
        let mut s = stem.as_os_str().to_owned();
        s.push(".");
        s.push(ext);
        PathBuf::from(s)
    };
    (with("safetensors"), with("json"))
}

/// Writes the weights of `varmap` and the manifest, creating the directory.
pub fn save<M: Serialize>(varmap: &VarMap, manifest: &M, stem: &Path) -> Result<(), StoreError> {
    let (w, m) = paths(stem);
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| StoreError::Weights {
            path: dir.display().to_string(),
            detail: e.to_string(),
        })?;
    }
    varmap.save(&w).map_err(|e| StoreError::Weights {
        path: w.display().to_string(),
        detail: e.to_string(),
    })?;
    let manifest_err = |detail: String| StoreError::Manifest {
        path: m.display().to_string(),
        detail,
    };
    let text = serde_json::to_string_pretty(manifest).map_err(|e| manifest_err(e.to_string()))?;
    std::fs::write(&m, text + "\n").map_err(|e| manifest_err(e.to_string()))
}

/// Reads the manifest of `stem`.
pub fn read_manifest<M: DeserializeOwned>(stem: &Path) -> Result<M, StoreError> {
    let (_, m) = paths(stem);
    let manifest_err = |detail: String| StoreError::Manifest {
        path: m.display().to_string(),
        detail,
    };
    let text = std::fs::read_to_string(&m).map_err(|e| manifest_err(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| manifest_err(e.to_string()))
}

/// Fills the variables of `varmap` (built first, by the model's constructor) from the
/// weights of `stem`. Every variable must be in the file with its shape.
pub fn load_weights(varmap: &mut VarMap, stem: &Path) -> Result<(), StoreError> {
    let (w, _) = paths(stem);
    varmap.load(&w).map_err(|e| StoreError::Weights {
        path: w.display().to_string(),
        detail: e.to_string(),
    })
}

/// An [`StoreError::Incompatible`] for `stem`'s manifest.
pub fn incompatible(stem: &Path, found: String, expected: String) -> StoreError {
    StoreError::Incompatible {
        path: paths(stem).1.display().to_string(),
        found,
        expected,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{Init, VarBuilder};

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct Manifest {
        width: usize,
    }

    fn model(vm: &VarMap, width: usize) {
        let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
        vb.get_with_hints((width, 3), "w", Init::Const(0.5))
            .unwrap();
    }

    #[test]
    fn round_trip_and_clear_errors() {
        let dir = std::env::temp_dir().join(format!("nn-store-{}", std::process::id()));
        let stem = dir.join("sub").join("model.v1");
        let vm = VarMap::new();
        model(&vm, 4);
        save(&vm, &Manifest { width: 4 }, &stem).unwrap();
        // The dot in the stem is kept, not replaced by the extension.
        assert!(dir.join("sub/model.v1.safetensors").exists());
        assert_eq!(
            read_manifest::<Manifest>(&stem).unwrap(),
            Manifest { width: 4 }
        );
        let mut back = VarMap::new();
        model(&back, 4);
        load_weights(&mut back, &stem).unwrap();

        // Wrong shape, missing file, corrupt file, corrupt manifest: errors naming the file.
        let mut wide = VarMap::new();
        model(&wide, 5);
        let e = load_weights(&mut wide, &stem).unwrap_err().to_string();
        assert!(e.contains("model.v1.safetensors"), "{e}");
        let missing = dir.join("nothing");
        let e = read_manifest::<Manifest>(&missing).unwrap_err().to_string();
        assert!(e.contains("nothing.json"), "{e}");
        std::fs::write(paths(&stem).0, b"not safetensors").unwrap();
        assert!(matches!(
            load_weights(&mut back, &stem),
            Err(StoreError::Weights { .. })
        ));
        std::fs::write(paths(&stem).1, b"{\"width\": ").unwrap();
        assert!(matches!(
            read_manifest::<Manifest>(&stem),
            Err(StoreError::Manifest { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
