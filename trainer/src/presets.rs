//! Training presets as data: the TOML files of `trainer/presets/`, built
//! into the binary, and preset files of a user's own, looked up in one
//! place ([`load`]).
//!
//! A preset file is a [`TrainConfig`] in TOML, whole or in part: `extends`
//! names the presets it starts from (a name, or a list applied in order;
//! a built-in name or a file's path, relative to the file), and its own
//! tables are laid over theirs field by field. A `[method]` whose `kind`
//! differs from the one beneath it replaces it whole (a preset that changes
//! the learning method inherits none of the other method's settings).
//! Files whose names start with `_` are fragments to extend, not presets.
//! A preset file that sets no `name` is named after the file (its stem).
//! TOML has no null: a setting a parent sets and that is unset by leaving
//! it out (`method.deterministic_noise`) cannot be unset by a child; extend
//! a preset that does not set it.
//!
//! Adding a preset: a file here, a line in [`BUILT_IN`], and its doc
//! comments in the file (why each value is what it is).

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::{Map, Value};

use crate::config::TrainConfig;

/// The built-in presets and fragments, by name: `(name, TOML)`.
const BUILT_IN: [(&str, &str); 10] = [
    ("paper", include_str!("../presets/paper.toml")),
    ("cpu", include_str!("../presets/cpu.toml")),
    ("cpu-chart", include_str!("../presets/cpu-chart.toml")),
    ("cpu-rl", include_str!("../presets/cpu-rl.toml")),
    ("mappo", include_str!("../presets/mappo.toml")),
    ("gnn-ac", include_str!("../presets/gnn-ac.toml")),
    ("maddpg", include_str!("../presets/maddpg.toml")),
    ("qmix", include_str!("../presets/qmix.toml")),
    ("dagger", include_str!("../presets/dagger.toml")),
    (
        "_baseline-budget",
        include_str!("../presets/_baseline-budget.toml"),
    ),
];

/// The built-in presets' names (fragments left out).
pub fn names() -> impl Iterator<Item = &'static str> {
    BUILT_IN
        .iter()
        .map(|(n, _)| *n)
        .filter(|n| !n.starts_with('_'))
}

/// A preset's whole configuration: a built-in preset by name, or a preset
/// file by path (anything ending in `.toml`), with everything it extends
/// resolved. The result is not validated (a run validates it after its
/// command line's overrides).
pub fn load(name: &str) -> anyhow::Result<TrainConfig> {
    let doc = resolve(name, None, &mut Vec::new())?;
    serde_json::from_value(doc).with_context(|| format!("training preset {name:?}"))
}

impl TrainConfig {
    /// A preset by name (a file of `trainer/presets/`) or a preset file's
    /// path: [`load`]. Here, not in `config`, so that the configuration's
    /// types know nothing of where presets come from.
    pub fn preset(name: &str) -> anyhow::Result<Self> {
        load(name)
    }
}

/// Where a preset's text comes from.
enum Source {
    BuiltIn(&'static str),
    File(PathBuf),
}

/// The preset `name` as a JSON document with its `extends` resolved;
/// `from`, the file that names it (a relative path is taken from there);
/// `chain`, the presets being resolved (a cycle is an error).
fn resolve(name: &str, from: Option<&Path>, chain: &mut Vec<String>) -> anyhow::Result<Value> {
    let source = if name.ends_with(".toml") {
        let path = match from.and_then(Path::parent) {
            Some(dir) if Path::new(name).is_relative() => dir.join(name),
            _ => PathBuf::from(name),
        };
        Source::File(path)
    } else {
        let text = BUILT_IN
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "unknown training preset {name:?} (expected one of {} or a preset file's path ending in .toml)",
                    names().map(|n| format!("{n:?}")).collect::<Vec<_>>().join(", ")
                )
            })?;
        Source::BuiltIn(text)
    };
    let (key, text) = match &source {
        Source::BuiltIn(text) => (name.to_string(), text.to_string()),
        Source::File(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read preset file {}", path.display()))?;
            // One file is one key however a path spells it (`./a.toml`).
            let canonical = path.canonicalize().unwrap_or_else(|_| path.clone());
            (canonical.display().to_string(), text)
        }
    };
    anyhow::ensure!(
        !chain.contains(&key),
        "training preset {key:?} extends itself: {} -> {key}",
        chain.join(" -> ")
    );
    let table: toml::Table = toml::from_str(&text)
        .with_context(|| format!("training preset {key:?} is not valid TOML"))?;
    let mut doc = serde_json::to_value(table)?;
    if let (Source::File(path), Some(top)) = (&source, doc.as_object_mut()) {
        if !top.contains_key("name") {
            let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned());
            if let Some(stem) = stem {
                top.insert("name".into(), Value::String(stem));
            }
        }
    }
    let parents = match doc.as_object_mut().and_then(|o| o.remove("extends")) {
        None => Vec::new(),
        Some(Value::String(p)) => vec![p],
        Some(Value::Array(ps)) => ps
            .into_iter()
            .map(|p| match p {
                Value::String(p) => Ok(p),
                other => {
                    anyhow::bail!("training preset {key:?}: extends holds {other}, not a name")
                }
            })
            .collect::<anyhow::Result<_>>()?,
        Some(other) => {
            anyhow::bail!(
                "training preset {key:?}: extends is {other}, not a name or a list of names"
            )
        }
    };
    let here = match &source {
        Source::File(path) => Some(path.clone()),
        Source::BuiltIn(_) => None,
    };
    chain.push(key);
    let mut base = Value::Object(Map::new());
    for parent in &parents {
        let p = resolve(parent, here.as_deref(), chain)?;
        lay_over(&mut base, p);
    }
    chain.pop();
    lay_over(&mut base, doc);
    Ok(base)
}

/// Lays `top` over `base`: tables merge field by field, anything else
/// replaces what was there; a top-level `method` whose `kind` differs from
/// the one beneath replaces it whole.
fn lay_over(base: &mut Value, top: Value) {
    merge(base, top, true);
}

fn merge(base: &mut Value, top: Value, top_level: bool) {
    match (base, top) {
        (Value::Object(b), Value::Object(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(old) if merges(&k, old, &v, top_level) => merge(old, v, false),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, t) => *b = t,
    }
}

/// Whether `top` merges into `base` at `key`: both tables, and, for the
/// top-level `method`, `top` names no other `kind` than `base`'s.
fn merges(key: &str, base: &Value, top: &Value, top_level: bool) -> bool {
    match (base, top) {
        (Value::Object(b), Value::Object(t)) => {
            !(top_level && key == "method")
                || t.get("kind").is_none_or(|kind| b.get("kind") == Some(kind))
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_preset_resolves_validates_and_is_named_after_its_file() {
        for name in names() {
            let cfg = load(name).unwrap();
            assert_eq!(cfg.name, name);
            cfg.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            let back: TrainConfig =
                serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
            assert_eq!(back, cfg, "{name} round-trips through JSON");
        }
    }

    /// `cpu-chart` is `cpu` with the charted tuned doctrine, the code's,
    /// and 90 minutes to run (its labels cost more than cpu's 3,300 s).
    #[test]
    fn cpu_chart_is_cpu_with_the_charted_doctrine() {
        let chart = load("cpu-chart").unwrap();
        assert_eq!(
            chart.model.tactics.doctrine,
            domain::tactics::Doctrine::tuned_charted()
        );
        assert_eq!(chart.schedule.time_limit_s, 5_400);
        let mut cpu = load("cpu").unwrap();
        cpu.name.clone_from(&chart.name);
        cpu.model.tactics.doctrine = chart.model.tactics.doctrine;
        cpu.schedule.time_limit_s = chart.schedule.time_limit_s;
        assert_eq!(chart, cpu);
    }

    #[test]
    fn a_preset_file_extends_a_built_in_one_and_changes_its_method_whole() {
        let dir = tempfile::tempdir().unwrap();
        let mine = dir.path().join("mine.toml");
        std::fs::write(
            &mine,
            "extends = \"cpu\"\nname = \"mine\"\n[algorithm]\ngamma = 0.9\n[data]\nenvs = 3\n",
        )
        .unwrap();
        let cfg = load(mine.to_str().unwrap()).unwrap();
        let cpu = load("cpu").unwrap();
        assert_eq!(
            (cfg.name.as_str(), cfg.algorithm.gamma, cfg.data.envs),
            ("mine", 0.9, 3)
        );
        assert_eq!(cfg.algorithm.lr_actor, cpu.algorithm.lr_actor);
        assert_eq!(cfg.method, cpu.method);
        // A second file extends the first by a relative path and swaps
        // the method: nothing of the actor-critic's is left.
        let other = dir.path().join("other.toml");
        std::fs::write(
            &other,
            "extends = \"mine.toml\"\n[method]\nkind = \"ppo\"\nepisodes_per_round = 2\nepochs = 1\n\
             segment = 8\nminibatch_segments = 4\nclip = 0.2\ngae_lambda = 0.95\nvalue_coef = 0.5\n\
             entropy_coef = 0.0\nvalue_hidden = 16\n",
        )
        .unwrap();
        let cfg = load(other.to_str().unwrap()).unwrap();
        assert_eq!(cfg.method.ppo().unwrap().episodes_per_round, 2);
        assert_eq!(cfg.data.envs, 3);
        assert_eq!(
            cfg.name, "other",
            "a file without a name is named after itself"
        );
    }

    #[test]
    fn bad_presets_are_refused_with_what_is_wrong() {
        let err = load("cpu-rll").unwrap_err().to_string();
        assert!(
            err.contains("unknown training preset \"cpu-rll\"") && err.contains("\"cpu-rl\""),
            "{err}"
        );
        assert!(
            !err.contains("_baseline"),
            "fragments are not offered: {err}"
        );
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.toml");
        let b = dir.path().join("b.toml");
        std::fs::write(&a, "extends = \"b.toml\"\n").unwrap();
        std::fs::write(&b, "extends = \"a.toml\"\n").unwrap();
        let err = load(a.to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("extends itself"), "{err}");
        std::fs::write(&a, "extends = \"./a.toml\"\n").unwrap();
        let err = load(a.to_str().unwrap()).unwrap_err().to_string();
        assert!(
            err.contains("extends itself"),
            "however the path is spelt: {err}"
        );
        std::fs::write(&a, "extends = \"cpu\"\n[algorithm]\ngama = 0.9\n").unwrap();
        let err = format!("{:#}", load(a.to_str().unwrap()).unwrap_err());
        assert!(err.contains("gama"), "{err}");
        let err = format!("{:#}", load("/no/such/preset.toml").unwrap_err());
        assert!(
            err.contains("cannot read preset file /no/such/preset.toml"),
            "{err}"
        );
    }
}
