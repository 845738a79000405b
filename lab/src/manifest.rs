//! What every shipped manifest must hold of where things were: paths relative to the
//! repository, never the training machine's absolute ones (a manifest is read on other
//! machines, and an absolute path there names nothing, or something else).

use serde_json::Value;
use std::path::{Path, PathBuf};

/// `path` relative to the working directory (the repository root, where every command of
/// the README runs); a relative path as it is; an absolute path outside the working
/// directory: `None`, so the manifest leaves it out rather than record the machine's layout.
pub fn repo_relative(path: &Path) -> Option<PathBuf> {
    if path.is_relative() {
        return Some(path.to_path_buf());
    }
    let cwd = std::env::current_dir().ok()?;
    path.strip_prefix(&cwd).ok().map(Path::to_path_buf)
}

/// [`repo_relative`] of a JSON string (a serialised `PathBuf`); `null` when it has no
/// repository-relative form; other values unchanged.
pub fn repo_relative_json(v: &Value) -> Value {
    match v.as_str() {
        Some(s) => repo_relative(Path::new(s))
            .map_or(Value::Null, |p| Value::String(p.display().to_string())),
        None => v.clone(),
    }
}

/// Every string in `v` that is an absolute path (Unix `/...` or Windows `C:\...`), with its
/// JSON pointer: what no shipped manifest may hold.
pub fn absolute_paths(v: &Value) -> Vec<(String, String)> {
    fn walk(v: &Value, at: String, out: &mut Vec<(String, String)>) {
        match v {
            Value::String(s) => {
                let b = s.as_bytes();
                let windows =
                    b.len() > 2 && b[0].is_ascii_alphabetic() && b[1] == b':' && b[2] == b'\\';
                if s.starts_with('/') || windows {
                    out.push((at, s.clone()));
                }
            }
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    walk(x, format!("{at}/{i}"), out);
                }
            }
            Value::Object(o) => {
                for (k, x) in o {
                    walk(x, format!("{at}/{k}"), out);
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(v, String::new(), &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_become_repository_relative_or_vanish() {
        let cwd = std::env::current_dir().unwrap();
        assert_eq!(
            repo_relative(&cwd.join("models/detector")),
            Some(PathBuf::from("models/detector"))
        );
        assert_eq!(
            repo_relative(Path::new("runs/x")),
            Some(PathBuf::from("runs/x"))
        );
        assert_eq!(repo_relative(Path::new("/nowhere-near/the/repo")), None);
        assert_eq!(
            repo_relative_json(&Value::String("/nowhere-near/x".into())),
            Value::Null
        );
        assert_eq!(repo_relative_json(&Value::from(3)), Value::from(3));
    }

    #[test]
    fn absolute_paths_are_found_wherever_they_sit() {
        let v = serde_json::json!({
            "a": {"out": "/work/cw/det/models", "rel": "models/x"},
            "b": ["ok", "C:\\Users\\x"],
            "c": "1/2",
        });
        let found = absolute_paths(&v);
        assert_eq!(
            found,
            vec![
                ("/a/out".to_string(), "/work/cw/det/models".to_string()),
                ("/b/1".to_string(), "C:\\Users\\x".to_string()),
            ]
        );
    }

    /// No manifest under `models/` names a path of the machine that trained it.
    #[test]
    fn no_shipped_manifest_holds_an_absolute_path() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        let mut manifests = Vec::new();
        let mut dirs = vec![root.clone()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    dirs.push(p);
                } else if p.extension().is_some_and(|x| x == "json") {
                    manifests.push(p);
                }
            }
        }
        assert!(manifests.len() >= 10, "found only {manifests:?}");
        for m in manifests {
            let v: Value = serde_json::from_str(&std::fs::read_to_string(&m).unwrap()).unwrap();
            let found = absolute_paths(&v);
            assert!(found.is_empty(), "{}: {found:?}", m.display());
        }
    }
}
