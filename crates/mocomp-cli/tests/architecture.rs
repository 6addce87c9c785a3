//! Dependency direction (ARCHITECTURE.md), read from `cargo metadata`: the
//! algorithm crates never depend on simulation, experiment, plotting, CLI,
//! I/O or GPU code; the loop knows nothing of its adapters; `anyhow` only
//! in the binary. And no import cycle between the files of a crate.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Each workspace crate's normal (not dev) dependencies, by name.
fn workspace_deps() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(&root)
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut deps = BTreeMap::new();
    for p in meta["packages"].as_array().unwrap() {
        let names: BTreeSet<String> = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null())
            .map(|d| d["name"].as_str().unwrap().to_string())
            .collect();
        deps.insert(p["name"].as_str().unwrap().to_string(), names);
    }
    deps
}

/// `krate` depends on none of `forbidden`.
fn none_of(deps: &BTreeMap<String, BTreeSet<String>>, krate: &str, forbidden: &[&str]) {
    let d = deps
        .get(krate)
        .unwrap_or_else(|| panic!("{krate} is a workspace crate"));
    for f in forbidden {
        assert!(!d.contains(*f), "{krate} depends on {f}");
    }
}

const MOCOMP: [&str; 12] = [
    "mocomp-core",
    "mocomp-twin",
    "mocomp-perception",
    "mocomp-control",
    "mocomp-loop",
    "mocomp-experiment",
    "mocomp-unet",
    "mocomp-ros",
    "mocomp-record",
    "mocomp-node",
    "mocomp-plot",
    "mocomp-cli",
];

/// The mocomp crates `krate` may depend on: exactly those (no others).
fn only(deps: &BTreeMap<String, BTreeSet<String>>, krate: &str, allowed: &[&str]) {
    let forbidden: Vec<&str> = MOCOMP
        .iter()
        .copied()
        .filter(|m| *m != krate && !allowed.contains(m))
        .collect();
    none_of(deps, krate, &forbidden);
}

#[test]
fn dependencies_point_downward() {
    let deps = workspace_deps();
    for m in MOCOMP {
        assert!(deps.contains_key(m), "{m} missing from the workspace");
    }
    let io = [
        "image",
        "png",
        "clap",
        "indicatif",
        "anyhow",
        "toml",
        "burn",
        "mcap",
        "libc",
    ];
    // The algorithm crates: pure, with their own error enum.
    for krate in [
        "mocomp-core",
        "mocomp-perception",
        "mocomp-control",
        "mocomp-loop",
    ] {
        assert!(
            deps[krate].contains("thiserror"),
            "{krate}: {:?}",
            deps[krate]
        );
        none_of(&deps, krate, &io);
    }
    only(&deps, "mocomp-core", &[]);
    only(&deps, "mocomp-perception", &["mocomp-core"]);
    only(
        &deps,
        "mocomp-control",
        &["mocomp-core", "mocomp-perception"],
    );
    // The loop: perception and control, nothing of where inputs come from.
    only(
        &deps,
        "mocomp-loop",
        &["mocomp-core", "mocomp-perception", "mocomp-control"],
    );
    // The twin is a device implementation: core only.
    only(&deps, "mocomp-twin", &["mocomp-core"]);
    // The twin runner and replay: the loop's adapter on the twin; no ROS,
    // no recordings, no network.
    only(
        &deps,
        "mocomp-experiment",
        &[
            "mocomp-core",
            "mocomp-twin",
            "mocomp-perception",
            "mocomp-control",
            "mocomp-loop",
        ],
    );
    none_of(&deps, "mocomp-experiment", &["burn", "mcap"]);
    // The ROS client and the plots know nothing of mocomp.
    only(&deps, "mocomp-ros", &[]);
    only(&deps, "mocomp-plot", &[]);
    // Recordings: the loop's events in ROS messages.
    only(
        &deps,
        "mocomp-record",
        &["mocomp-core", "mocomp-loop", "mocomp-ros"],
    );
    // The ROS adapters: everything but the CLI and the network.
    none_of(
        &deps,
        "mocomp-node",
        &["mocomp-cli", "mocomp-unet", "burn", "anyhow"],
    );
    // The network reads weights and segments; nothing of control or runs.
    only(&deps, "mocomp-unet", &["mocomp-core", "mocomp-perception"]);
    // anyhow only in the binary.
    for krate in MOCOMP.iter().filter(|k| **k != "mocomp-cli") {
        none_of(&deps, krate, &["anyhow"]);
    }
}

/// The `.rs` files of a crate's `src`, recursively.
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The top-level module a source file belongs to (`None`: the crate root).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next()?.as_os_str().to_string_lossy();
    let name = first.trim_end_matches(".rs").to_string();
    (name != "lib" && name != "main").then_some(name)
}

/// Whether the module graph `g` has a cycle (depth-first search).
fn cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == n) {
            let mut c = path[i..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        path.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, g, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    for n in g.keys() {
        if let Some(c) = visit(n, g, &mut Vec::new(), &mut done) {
            return Some(c);
        }
    }
    None
}

/// No two files (top-level modules) of a crate import each other, directly
/// or round a longer loop: each module builds on the ones below it.
#[test]
fn no_import_cycle_between_files() {
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for krate in MOCOMP {
        let src = crates.join(krate).join("src");
        let mut files = Vec::new();
        sources(&src, &mut files);
        let modules: BTreeSet<String> = files.iter().filter_map(|f| module_of(&src, f)).collect();
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for f in &files {
            let Some(from) = module_of(&src, f) else {
                continue;
            };
            let text = std::fs::read_to_string(f).unwrap();
            // Test modules may reach anywhere; only the code counts.
            let code = text.split("#[cfg(test)]").next().unwrap_or("");
            for (i, _) in code.match_indices("crate::") {
                let rest = &code[i + "crate::".len()..];
                // `crate::a::..` or `crate::{a::.., b, ..}`.
                let names: Vec<&str> = match rest.strip_prefix('{') {
                    Some(list) => list.split('}').next().unwrap_or("").split(',').collect(),
                    None => vec![rest],
                };
                for n in names {
                    let name: String = n
                        .trim_start()
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_')
                        .collect();
                    if modules.contains(&name) && name != from {
                        g.entry(from.clone()).or_default().insert(name);
                    }
                }
            }
        }
        if let Some(c) = cycle(&g) {
            panic!("{krate}: import cycle {}", c.join(" -> "));
        }
    }
}
