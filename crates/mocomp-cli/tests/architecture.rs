//! Dependency direction (ARCHITECTURE.md): the algorithm crates never
//! depend on simulation, experiment, plotting, CLI, I/O or GPU code.

use std::path::Path;

/// The normal `[dependencies]` names of a crate's manifest.
fn deps(krate: &str) -> Vec<String> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(krate)
        .join("Cargo.toml");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut out = Vec::new();
    let mut in_deps = false;
    for line in text.lines() {
        let l = line.trim();
        if l.starts_with('[') {
            in_deps = l == "[dependencies]";
            continue;
        }
        if in_deps {
            if let Some((name, _)) = l.split_once('=') {
                let n = name.trim();
                if !n.is_empty() && !n.starts_with('#') {
                    out.push(n.split('.').next().unwrap_or(n).to_string());
                }
            }
        }
    }
    out
}

#[test]
fn algorithm_crates_stay_pure() {
    let forbidden = [
        "mocomp-twin",
        "mocomp-experiment",
        "mocomp-plot",
        "mocomp-cli",
        "image",
        "png",
        "clap",
        "indicatif",
        "anyhow",
        "toml",
        "mocomp-unet",
        "burn",
        "mocomp-ros",
        "mocomp-record",
        "mcap",
    ];
    for krate in ["mocomp-core", "mocomp-perception", "mocomp-control"] {
        let d = deps(krate);
        assert!(d.iter().any(|x| x == "thiserror"), "{krate}: {d:?}");
        for f in forbidden {
            assert!(!d.iter().any(|x| x == f), "{krate} depends on {f}");
        }
    }
    // The network (burn) stays out of everything but itself and the binary,
    // so experiments build without it.
    for krate in ["mocomp-twin", "mocomp-experiment", "mocomp-plot"] {
        let d = deps(krate);
        for f in ["mocomp-unet", "burn"] {
            assert!(!d.iter().any(|x| x == f), "{krate} depends on {f}");
        }
    }
    // Experiments (the loop itself) know nothing of ROS or recordings; the
    // ROS client knows nothing of mocomp's algorithms.
    for f in ["mocomp-ros", "mocomp-record", "mcap"] {
        assert!(
            !deps("mocomp-experiment").iter().any(|x| x == f),
            "mocomp-experiment depends on {f}"
        );
    }
    for f in [
        "mocomp-core",
        "mocomp-perception",
        "mocomp-control",
        "mocomp-experiment",
        "mocomp-twin",
    ] {
        assert!(
            !deps("mocomp-ros").iter().any(|x| x == f),
            "mocomp-ros depends on {f}"
        );
    }
    // The network crate reads weights but knows nothing of the twin,
    // experiments or the CLI.
    for f in [
        "mocomp-twin",
        "mocomp-experiment",
        "mocomp-cli",
        "mocomp-control",
    ] {
        assert!(
            !deps("mocomp-unet").iter().any(|x| x == f),
            "mocomp-unet depends on {f}"
        );
    }
    // The twin is a device implementation: it may use core, nothing above.
    for f in [
        "mocomp-perception",
        "mocomp-control",
        "mocomp-experiment",
        "mocomp-cli",
    ] {
        assert!(
            !deps("mocomp-twin").iter().any(|x| x == f),
            "mocomp-twin depends on {f}"
        );
    }
}
