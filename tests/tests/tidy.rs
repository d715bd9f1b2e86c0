//! Checked invariants of the house (as rust-analyzer's `tidy.rs`): every
//! Rust file opens with a `//!` paragraph for the newcomer, and the crate
//! graph is what `ARCHITECTURE.md` says it is: `domain` depends on nothing
//! but `serde`; `policy` and `sim` know nothing of tokio, tonic or protobuf
//! (not even through another crate); `sim` does not depend on candle;
//! `service` does not depend on `sim`; `wire` knows neither the model nor
//! the simulator; `trainer` depends on no binary crate (`service`,
//! `sim-client`), and `sim-client` on `service` only to spawn it. The
//! graph comes from `cargo metadata` (the resolved, locked graph, normal
//! dependencies only).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if !(name == "target" || name.starts_with('.')) {
                rust_files(&path, out);
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
}

#[test]
fn every_rust_file_opens_with_a_module_doc() {
    let mut files = Vec::new();
    rust_files(&root(), &mut files);
    assert!(files.len() > 50, "found only {} files", files.len());
    let bare: Vec<String> = files
        .iter()
        .filter(|f| {
            let text = std::fs::read_to_string(f).unwrap();
            let first = text.lines().find(|l| !l.trim().is_empty());
            !first.is_some_and(|l| l.starts_with("//!"))
        })
        .map(|f| f.strip_prefix(root()).unwrap_or(f).display().to_string())
        .collect();
    assert!(
        bare.is_empty(),
        "these files do not open with a `//!` paragraph: {bare:?}"
    );
}

/// Each workspace crate's normal dependencies, direct and transitive, by name.
fn graph() -> (
    BTreeMap<String, BTreeSet<String>>,
    BTreeMap<String, BTreeSet<String>>,
) {
    // The host's graph only: other platforms' crates are not downloaded.
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let v = std::process::Command::new(rustc)
        .arg("-vV")
        .output()
        .expect("rustc runs");
    let host = String::from_utf8_lossy(&v.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_string))
        .expect("rustc -vV names the host");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--locked", "--offline"])
        .args(["--filter-platform", &host])
        .current_dir(root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let name_of: BTreeMap<String, String> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_string(),
                p["name"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    // Direct normal (non-dev, non-build) dependencies of every package.
    let mut direct: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for node in meta["resolve"]["nodes"].as_array().unwrap() {
        let id = node["id"].as_str().unwrap();
        let deps = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| name_of[d["pkg"].as_str().unwrap()].clone())
            .collect();
        direct.insert(name_of[id].clone(), deps);
    }
    let members: Vec<String> = meta["workspace_members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| name_of[id.as_str().unwrap()].clone())
        .collect();
    let mut closure = BTreeMap::new();
    for m in &members {
        let mut seen = BTreeSet::new();
        let mut todo = vec![m.clone()];
        while let Some(p) = todo.pop() {
            for d in direct.get(&p).into_iter().flatten() {
                if seen.insert(d.clone()) {
                    todo.push(d.clone());
                }
            }
        }
        closure.insert(m.clone(), seen);
    }
    let direct = members
        .iter()
        .map(|m| (m.clone(), direct[m].clone()))
        .collect();
    (direct, closure)
}

#[test]
fn the_crate_graph_is_the_one_architecture_md_states() {
    let (direct, all) = graph();
    for c in [
        "domain",
        "policy",
        "sim",
        "service",
        "trainer",
        "sim-client",
        "proto",
        "wire",
        "charts",
    ] {
        assert!(
            direct.contains_key(c),
            "no workspace crate {c}: {:?}",
            direct.keys()
        );
    }
    assert_eq!(
        direct["domain"],
        BTreeSet::from(["serde".to_string()]),
        "domain depends on nothing but serde"
    );
    let wire = ["tokio", "tonic", "prost", "prost-types", "proto"];
    for c in ["policy", "sim"] {
        let found: Vec<_> = wire.iter().filter(|w| all[c].contains(**w)).collect();
        assert!(found.is_empty(), "{c} depends on {found:?}");
    }
    assert!(!all["sim"].contains("candle-core"), "sim depends on candle");
    assert!(!all["service"].contains("sim"), "service depends on sim");
    for c in ["policy", "sim", "candle-core"] {
        assert!(!all["wire"].contains(c), "wire depends on {c}");
    }
    let binaries = ["service", "sim-client", "tests"];
    let found: Vec<_> = binaries
        .iter()
        .filter(|b| all["trainer"].contains(**b))
        .collect();
    assert!(found.is_empty(), "trainer depends on {found:?}");
    assert_eq!(
        direct["trainer"]
            .intersection(&workspace(&direct))
            .collect::<Vec<_>>(),
        ["charts", "domain", "policy", "proto", "sim", "wire"],
        "trainer's workspace dependencies"
    );
    assert_eq!(
        direct["sim-client"]
            .intersection(&workspace(&direct))
            .collect::<Vec<_>>(),
        ["charts", "domain", "proto", "service", "sim", "wire"],
        "sim-client's workspace dependencies"
    );
}

/// The workspace crates' names.
fn workspace(direct: &BTreeMap<String, BTreeSet<String>>) -> BTreeSet<String> {
    direct.keys().cloned().collect()
}

/// `sim-client` uses `service` for one thing: starting it in-process
/// (`spawn`, with its `config` and process setup `run_main`). The one
/// exception is `examples/fallback_compare.rs`, which measures the
/// service's own defensive posture (`defense`) against the scripted escorts.
#[test]
fn sim_client_uses_the_service_only_to_spawn_it() {
    let mut files = Vec::new();
    rust_files(&root().join("sim-client/src"), &mut files);
    rust_files(&root().join("sim-client/tests"), &mut files);
    rust_files(&root().join("sim-client/examples"), &mut files);
    let allowed = [
        "service::spawn::",
        "service::config::",
        "service::run_main",
        "service::defense::",
    ];
    let mut offenders = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(at) = rest.find("service::") {
                let before = rest[..at].chars().last();
                let word = before.is_none_or(|c| !(c.is_alphanumeric() || c == '_' || c == ':'));
                if word && !allowed.iter().any(|a| rest[at..].starts_with(a)) {
                    offenders.push(format!("{}:{}: {}", f.display(), i + 1, line.trim()));
                }
                rest = &rest[at + "service::".len()..];
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "sim-client reaches into the service beyond spawning it: {offenders:#?}"
    );
}
