//! Layered configuration: the defaults compiled in from `config/default.toml`, then each
//! `--config FILE` merged over them key by key (later files win), then each
//! `--set key=value`. A file or a `--set` holds only what it changes.
//!
//! Every leaf key (`physics.dt`; an array such as `scenario.targets` is one leaf) remembers
//! the layer that set it last, so an unknown key, a value of the wrong type and a value out
//! of range are errors naming the key and where its value came from. Merging works on
//! `toml::Table`s: the files are parsed by the `toml` crate, and so is a `--set` value.

use super::{ConfigError, SwarmConfig, DEFAULT_TOML};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// Where a key's value came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// The compiled-in defaults (`config/default.toml`).
    Default,
    /// A configuration file (or the name given to [`SwarmConfig::from_toml_str`]).
    File(PathBuf),
    /// A `--set` argument, as given (`physics.dt=0.05`).
    Set(String),
    /// A binary's own option that stands for a key (`swarm run --scheme raw`), as given.
    Option(String),
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Default => write!(f, "default"),
            Self::File(p) => write!(f, "{}", p.display()),
            Self::Set(arg) => write!(f, "--set {arg}"),
            Self::Option(arg) => write!(f, "{arg}"),
        }
    }
}

impl Origin {
    /// The origin as an error message puts it after a key: ` (in config/x.toml)`.
    pub fn note(&self) -> String {
        match self {
            Self::Default => " (the default)".to_string(),
            Self::File(p) => format!(" (in {})", p.display()),
            Self::Set(_) | Self::Option(_) => format!(" (from {self})"),
        }
    }
}

/// The command-line form of the layers, for every binary that reads the swarm
/// configuration (flatten it into a clap parser).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// A configuration file holding only what it changes, merged over the built-in defaults
    /// (config/default.toml) key by key; repeat it for more files, later ones win.
    #[arg(long = "config", value_name = "FILE")]
    pub files: Vec<PathBuf>,
    /// One key over the files, e.g. `--set physics.dt=0.05`; repeatable, later ones win.
    /// The value is TOML (`0.05`, `true`, `[1, 2]`, `"text"`); text that is not TOML is a
    /// string, so `--set broadcast.scheme=raw` needs no quotes.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    /// The defaults with these files and `--set`s applied, open for more layers.
    pub fn layers(&self) -> Result<Layers, ConfigError> {
        let mut layers = Layers::new();
        for f in &self.files {
            layers.file(f)?;
        }
        for s in &self.sets {
            layers.set(s)?;
        }
        Ok(layers)
    }

    /// The layers as one validated configuration.
    pub fn load(&self) -> Result<LayeredConfig, ConfigError> {
        self.layers()?.finish()
    }
}

/// The configuration being built, layer by layer.
#[derive(Debug, Clone)]
pub struct Layers {
    /// The merged tables: the defaults' tree with every layer's values in place.
    table: toml::Table,
    /// Every leaf key and the layer that set it last.
    origins: BTreeMap<String, Origin>,
    /// The layers over the defaults, in order.
    applied: Vec<Origin>,
}

impl Default for Layers {
    fn default() -> Self {
        Self::new()
    }
}

impl Layers {
    /// Only the defaults.
    pub fn new() -> Self {
        let table: toml::Table =
            toml::from_str(DEFAULT_TOML).expect("the built-in config/default.toml parses (tested)");
        let mut origins = BTreeMap::new();
        for (key, _) in leaves(&table) {
            origins.insert(key, Origin::Default);
        }
        Self {
            table,
            origins,
            applied: Vec::new(),
        }
    }

    /// Merges the file at `path` over what is there.
    pub fn file(&mut self, path: &Path) -> Result<&mut Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        self.text(&text, Origin::File(path.to_path_buf()))
    }

    /// Merges TOML text over what is there; `origin` names it.
    pub fn text(&mut self, text: &str, origin: Origin) -> Result<&mut Self, ConfigError> {
        let over: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        merge(&mut self.table, over, "", &origin, &mut self.origins)?;
        self.applied.push(origin);
        Ok(self)
    }

    /// Applies one `--set key=value`.
    pub fn set(&mut self, arg: &str) -> Result<&mut Self, ConfigError> {
        let bad = |message: &str| ConfigError::BadSet {
            arg: arg.to_string(),
            message: message.to_string(),
        };
        let (key, value) = arg
            .split_once('=')
            .ok_or_else(|| bad("expected key=value, e.g. --set physics.dt=0.05"))?;
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|part| part.trim().is_empty()) {
            return Err(bad("the key must be a dotted name, e.g. physics.dt"));
        }
        let value = value.trim();
        let parsed = value
            .parse::<toml::Value>()
            .unwrap_or_else(|_| toml::Value::String(value.to_string()));
        self.value(key, parsed, Origin::Set(arg.to_string()))
    }

    /// Sets the dotted `key` to `value`.
    pub fn value(
        &mut self,
        key: &str,
        value: toml::Value,
        origin: Origin,
    ) -> Result<&mut Self, ConfigError> {
        // The key as a one-leaf tree, merged like a file's.
        let mut over = toml::Table::new();
        let mut parts: Vec<&str> = key.split('.').map(str::trim).collect();
        let leaf = parts.pop().expect("split yields at least one part");
        let mut node = &mut over;
        for part in parts {
            node = node
                .entry(part)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .expect("just inserted as a table");
        }
        node.insert(leaf.to_string(), value);
        merge(&mut self.table, over, "", &origin, &mut self.origins)?;
        self.applied.push(origin);
        Ok(self)
    }

    /// The typed, validated configuration.
    pub fn finish(self) -> Result<LayeredConfig, ConfigError> {
        let config: SwarmConfig = match self.table.clone().try_into() {
            Ok(c) => c,
            Err(e) => return Err(self.blame(e)),
        };
        if let Err(e) = config.validate() {
            return Err(self.locate(e));
        }
        Ok(LayeredConfig {
            config,
            table: self.table,
            origins: self.origins,
            applied: self.applied,
        })
    }

    /// A deserialisation error, pinned on the one layered key that causes it: the merged
    /// tree has every key, so what fails is a value of the wrong type, and a type error
    /// belongs to one leaf. Each changed leaf is tried alone over the defaults.
    fn blame(&self, whole: toml::de::Error) -> ConfigError {
        let defaults = Layers::new().table;
        for (key, origin) in self.origins.iter().filter(|(_, o)| **o != Origin::Default) {
            let Some(value) = lookup(&self.table, key) else {
                continue;
            };
            let mut alone = defaults.clone();
            if let Some(slot) = lookup_mut(&mut alone, key) {
                *slot = value.clone();
            }
            if let Err(e) = alone.try_into::<SwarmConfig>() {
                return ConfigError::BadValue {
                    key: key.clone(),
                    origin: origin.clone(),
                    message: e.message().to_string(),
                };
            }
        }
        ConfigError::Parse {
            path: "(its layers merged)".into(),
            message: whole.to_string(),
        }
    }

    /// A validation error with the origin of its key and of every other layered key its
    /// message names (a range that depends on another key, e.g. a timeout on a deadline).
    fn locate(&self, e: ConfigError) -> ConfigError {
        match e {
            ConfigError::Invalid { key, message, .. } => {
                let related = self
                    .origins
                    .iter()
                    .filter(|(k, o)| {
                        k.as_str() != key && **o != Origin::Default && names_key(&message, k)
                    })
                    .map(|(k, o)| (k.clone(), o.clone()))
                    .collect();
                ConfigError::Invalid {
                    key,
                    origin: self.origins.get(key).cloned(),
                    message,
                    related,
                }
            }
            other => other,
        }
    }
}

/// Whether `message` names `key` as a whole word (`a.b` in "must exceed a.b", not in "a.bc").
fn names_key(message: &str, key: &str) -> bool {
    let is_name = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '.';
    message.match_indices(key).any(|(at, _)| {
        let before = message[..at].chars().next_back();
        let after = message[at + key.len()..].chars().next();
        !before.is_some_and(is_name) && !after.is_some_and(|c| c != '.' && is_name(c))
    })
}

/// Merges `over` into `base` key by key; every key must exist in `base` (the defaults
/// hold every key), a table only over a table, a value only over a value.
fn merge(
    base: &mut toml::Table,
    over: toml::Table,
    prefix: &str,
    origin: &Origin,
    origins: &mut BTreeMap<String, Origin>,
) -> Result<(), ConfigError> {
    for (name, value) in over {
        let key = if prefix.is_empty() {
            name.clone()
        } else {
            format!("{prefix}.{name}")
        };
        let Some(slot) = base.get_mut(&name) else {
            return Err(ConfigError::UnknownKey {
                key,
                origin: origin.clone(),
                known: base.keys().cloned().collect::<Vec<_>>().join(", "),
            });
        };
        match (slot, value) {
            (toml::Value::Table(b), toml::Value::Table(t)) => merge(b, t, &key, origin, origins)?,
            (toml::Value::Table(_), v) => {
                return Err(ConfigError::BadValue {
                    key,
                    origin: origin.clone(),
                    message: format!(
                        "this is a table of keys ([section]), not a value; got {}",
                        v.type_str()
                    ),
                })
            }
            (_, toml::Value::Table(_)) => {
                return Err(ConfigError::BadValue {
                    key,
                    origin: origin.clone(),
                    message: "this is a value, not a table of keys".into(),
                })
            }
            (slot, v) => {
                *slot = v;
                origins.insert(key, origin.clone());
            }
        }
    }
    Ok(())
}

/// Every leaf of `table` with its dotted key, in key order.
fn leaves(table: &toml::Table) -> Vec<(String, &toml::Value)> {
    let mut out = Vec::new();
    for (name, value) in table {
        match value {
            toml::Value::Table(t) => {
                for (k, v) in leaves(t) {
                    out.push((format!("{name}.{k}"), v));
                }
            }
            v => out.push((name.clone(), v)),
        }
    }
    out
}

fn lookup<'a>(table: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
    let (head, rest) = key
        .split_once('.')
        .map_or((key, None), |(h, r)| (h, Some(r)));
    match (table.get(head)?, rest) {
        (v, None) => Some(v),
        (toml::Value::Table(t), Some(rest)) => lookup(t, rest),
        _ => None,
    }
}

fn lookup_mut<'a>(table: &'a mut toml::Table, key: &str) -> Option<&'a mut toml::Value> {
    let (head, rest) = key
        .split_once('.')
        .map_or((key, None), |(h, r)| (h, Some(r)));
    match (table.get_mut(head)?, rest) {
        (v, None) => Some(v),
        (toml::Value::Table(t), Some(rest)) => lookup_mut(t, rest),
        _ => None,
    }
}

/// The effective configuration, and for every key where its value came from.
#[derive(Debug, Clone)]
pub struct LayeredConfig {
    /// The typed, validated configuration.
    config: SwarmConfig,
    /// The merged tables it was read from.
    table: toml::Table,
    /// Every leaf key and the layer that set it last.
    origins: BTreeMap<String, Origin>,
    /// The layers over the defaults, in order.
    applied: Vec<Origin>,
}

/// The configuration itself: a layered configuration is used wherever a [`SwarmConfig`] is,
/// and cannot be changed behind its origins' back.
impl std::ops::Deref for LayeredConfig {
    type Target = SwarmConfig;
    fn deref(&self) -> &SwarmConfig {
        &self.config
    }
}

impl LayeredConfig {
    /// The defaults, then `files` in order, then `sets` in order.
    pub fn load(files: &[PathBuf], sets: &[String]) -> Result<Self, ConfigError> {
        ConfigArgs {
            files: files.to_vec(),
            sets: sets.to_vec(),
        }
        .load()
    }

    /// The typed configuration.
    pub fn config(&self) -> &SwarmConfig {
        &self.config
    }

    /// Where `key`'s value (`physics.dt`) came from; `None` for a key that does not exist.
    pub fn origin(&self, key: &str) -> Option<&Origin> {
        self.origins.get(key)
    }

    /// The value of the leaf `key` as it was layered; `None` for a key that does not exist.
    pub fn value(&self, key: &str) -> Option<&toml::Value> {
        lookup(&self.table, key).filter(|v| !v.is_table())
    }

    /// The layers over the defaults, in the order applied.
    pub fn layers(&self) -> &[Origin] {
        &self.applied
    }

    /// The keys whose value is not the default's, with their origins, in key order.
    pub fn changed(&self) -> impl Iterator<Item = (&str, &Origin)> {
        self.origins
            .iter()
            .filter(|(_, o)| **o != Origin::Default)
            .map(|(k, o)| (k.as_str(), o))
    }

    /// The whole effective configuration as TOML, one `key = value` per line in key order,
    /// each commented with where its value came from (`swarm config show`). Read back
    /// (over any defaults) it gives this configuration: every key is in it.
    pub fn show(&self) -> String {
        let mut lines: Vec<(String, String)> = leaves(&self.table)
            .into_iter()
            .map(|(key, value)| {
                let origin = self
                    .origins
                    .get(&key)
                    .unwrap_or(&Origin::Default)
                    .to_string();
                (format!("{key} = {value}"), origin)
            })
            .collect();
        lines.sort();
        // Align the comments, but not behind one long array.
        let width = lines
            .iter()
            .map(|(l, _)| l.len())
            .filter(|&w| w <= 60)
            .max()
            .unwrap_or(0);
        let layers: Vec<String> = std::iter::once("the defaults (config/default.toml)".to_string())
            .chain(self.applied.iter().map(|o| o.to_string()))
            .collect();
        let mut out = format!(
            "# The effective swarm configuration: {}, later ones winning.\n\
             # Each key's comment says where its value came from.\n",
            layers.join(", then ")
        );
        for (line, origin) in lines {
            out += &format!("{line:width$}  # {origin}\n");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layered(texts: &[&str], sets: &[&str]) -> Result<LayeredConfig, ConfigError> {
        let mut l = Layers::new();
        for (k, t) in texts.iter().enumerate() {
            l.text(t, Origin::File(format!("file-{k}.toml").into()))?;
        }
        for s in sets {
            l.set(s)?;
        }
        l.finish()
    }

    #[test]
    fn a_partial_file_changes_only_its_keys() {
        let c = layered(&["[physics]\ndt = 0.05\n"], &[]).unwrap();
        let mut want = SwarmConfig::default_config();
        assert_ne!(want.physics.dt, 0.05);
        want.physics.dt = 0.05;
        assert_eq!(*c, want);
        assert_eq!(
            c.origin("physics.dt"),
            Some(&Origin::File("file-0.toml".into()))
        );
        assert_eq!(c.origin("physics.damping"), Some(&Origin::Default));
        // A table of a table, and dotted keys, are partial too.
        let c = layered(
            &["[scenario.wall]\ngap = 0.07\n", "channel.snr_db = -2\n"],
            &[],
        )
        .unwrap();
        assert_eq!(c.scenario.wall.gap, 0.07);
        assert_eq!(c.scenario.wall.distance, want.scenario.wall.distance);
        assert_eq!(
            c.channel.snr_db, -2.0,
            "an integer is a float where one is wanted"
        );
        assert_eq!(c.changed().count(), 2);
    }

    #[test]
    fn later_layers_win_key_by_key() {
        let c = layered(
            &[
                "[physics]\ndt = 0.05\ndamping = 0.5\n",
                "[physics]\ndt = 0.02\n",
            ],
            &["physics.damping=0.3", "physics.damping=0.4"],
        )
        .unwrap();
        assert_eq!(c.physics.dt, 0.02);
        assert_eq!(c.physics.damping, 0.4);
        assert_eq!(
            c.origin("physics.dt"),
            Some(&Origin::File("file-1.toml".into()))
        );
        assert_eq!(
            c.origin("physics.damping"),
            Some(&Origin::Set("physics.damping=0.4".into()))
        );
        assert_eq!(c.layers().len(), 4);
        // An array is one leaf: replaced whole, not merged element by element.
        let c = layered(&[], &["scenario.targets=[[1.0, 1.0]]"]).unwrap();
        assert_eq!(c.scenario.targets, vec![[1.0, 1.0]]);
    }

    #[test]
    fn set_values_are_toml_and_bare_words_are_strings() {
        let c = layered(
            &[],
            &[
                "broadcast.scheme=raw",
                "broadcast.digital.rate = 1/3",
                "extraction.detector=\"models/x y\"",
                "lockstep.max_ticks=50",
                "safety.kind=none",
            ],
        )
        .unwrap();
        assert_eq!(c.broadcast.scheme, "raw");
        assert_eq!(c.broadcast.digital.rate, "1/3");
        assert_eq!(c.extraction.detector, "models/x y");
        assert_eq!(c.lockstep.max_ticks, 50);
        assert_eq!(c.safety.kind, super::super::SafetyKind::None);
    }

    #[test]
    fn bad_set_arguments_name_the_argument() {
        for (arg, want) in [
            ("physics.dt", "expected key=value"),
            ("=0.1", "dotted name"),
            ("physics..dt=0.1", "dotted name"),
        ] {
            let e = layered(&[], &[arg]).unwrap_err().to_string();
            assert!(
                e.contains(&format!("--set {arg}")) && e.contains(want),
                "{e}"
            );
        }
    }

    #[test]
    fn unknown_keys_name_the_key_and_the_layer() {
        let e = layered(&[], &["physics.dtt=0.1"]).unwrap_err().to_string();
        assert!(e.contains("`physics.dtt`"), "{e}");
        assert!(e.contains("--set physics.dtt=0.1"), "{e}");
        assert!(e.contains("dt, "), "lists the known keys: {e}");
        let e = layered(&["[physic]\ndt = 0.1\n"], &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`physic`") && e.contains("file-0.toml"), "{e}");
        let e = layered(&["[physics]\ndt = 0.1\n", "[physics.x]\ny = 1\n"], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`physics.x`") && e.contains("file-1.toml"),
            "{e}"
        );
    }

    #[test]
    fn bad_types_name_the_key_and_the_layer() {
        let e = layered(&[], &["physics.dt=fast"]).unwrap_err().to_string();
        assert!(e.contains("`physics.dt`"), "{e}");
        assert!(e.contains("--set physics.dt=fast"), "{e}");
        assert!(e.contains("invalid type"), "{e}");
        // The culprit among several layered keys, in the file that set it.
        let e = layered(
            &["[physics]\ndt = 0.05\n", "[scenario]\nn_obstacles = 2.5\n"],
            &["physics.damping=0.3"],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("`scenario.n_obstacles`") && e.contains("file-1.toml"),
            "{e}"
        );
        let e = layered(&[], &["physics=1"]).unwrap_err().to_string();
        assert!(e.contains("`physics`") && e.contains("table"), "{e}");
        let e = layered(&["[physics.dt]\nx = 1\n"], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`physics.dt`") && e.contains("not a table"),
            "{e}"
        );
        let e = layered(&[], &["physics.integration=euler"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`physics.integration`") && e.contains("euler"),
            "{e}"
        );
    }

    #[test]
    fn out_of_range_values_name_their_origin_and_the_keys_they_depend_on() {
        let e = layered(&["[physics]\ndt = -1.0\n"], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`physics.dt`") && e.contains("(in file-0.toml)"),
            "{e}"
        );
        // The failing key keeps its default; the key it is checked against was set.
        let e = layered(&[], &["lockstep.action_deadline_ms=5000"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`lockstep.world_timeout_ms` (the default)")
                && e.contains(
                    "lockstep.action_deadline_ms is from --set lockstep.action_deadline_ms=5000"
                ),
            "{e}"
        );
    }

    #[test]
    fn a_syntax_error_names_the_file() {
        let e = layered(&["[physics\n"], &[]).unwrap_err().to_string();
        assert!(e.contains("file-0.toml"), "{e}");
    }

    #[test]
    fn show_lists_every_key_with_its_origin_and_reads_back() {
        let c = layered(&["[physics]\ndt = 0.05\n"], &["channel.snr_db=-3.5"]).unwrap();
        let text = c.show();
        let line = |key: &str| {
            text.lines()
                .find(|l| l.starts_with(&format!("{key} = ")))
                .unwrap_or_else(|| panic!("{key} not in\n{text}"))
                .to_string()
        };
        assert!(line("physics.dt").ends_with("# file-0.toml"), "{text}");
        assert!(line("channel.snr_db").ends_with("# --set channel.snr_db=-3.5"));
        assert!(line("physics.damping").ends_with("# default"));
        assert!(text.starts_with("# The effective swarm configuration"));
        // Every key is there: read back over the defaults, it is the same configuration.
        let back = SwarmConfig::from_toml_str(&text, "shown").unwrap();
        assert_eq!(back, *c);
        assert_eq!(
            text.lines().filter(|l| !l.starts_with('#')).count(),
            leaves(&Layers::new().table).len()
        );
    }

    #[test]
    fn names_key_matches_whole_keys_only() {
        assert!(names_key("must exceed a.b (x)", "a.b"));
        assert!(names_key("a.b.", "a.b"));
        assert!(!names_key("must exceed a.bc", "a.b"));
        assert!(!names_key("x.a.b", "a.b"));
    }
}
