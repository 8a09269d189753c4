//! The dependency rule of ARCHITECTURE.md: the leaves `proto envs nn stats`
//! depend on no other maskrl crate; `transport` only on leaves; the services
//! `learner actor evaluator` only on leaves and `transport`; `cli` may depend on
//! anything but `tests`; nothing depends on `tests`.

use std::collections::BTreeMap;

const LEAVES: &[&str] = &["proto", "envs", "nn", "stats"];
const SERVICES: &[&str] = &["learner", "actor", "evaluator"];
/// The links between services.
const WIRE: &[&str] = &["transport"];
/// Support crates any crate may use in `[dev-dependencies]` only.
const DEV_SUPPORT: &[&str] = &["testkit"];

/// Workspace crate name → the workspace crates in its `[dependencies]` and
/// `[dev-dependencies]`.
fn edges() -> BTreeMap<String, (Vec<String>, Vec<String>)> {
    let root = tests::workspace_root();
    let manifest: toml::Table = std::fs::read_to_string(root.join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let members: Vec<String> = manifest["workspace"]["members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap().to_owned())
        .collect();
    let mut out = BTreeMap::new();
    for member in &members {
        let crate_manifest: toml::Table =
            std::fs::read_to_string(root.join(member).join("Cargo.toml"))
                .unwrap()
                .parse()
                .unwrap();
        let name = crate_manifest["package"]["name"]
            .as_str()
            .unwrap()
            .to_owned();
        assert_eq!(&name, member, "crate folders are named as their package");
        let internal = |table: &str| -> Vec<String> {
            crate_manifest
                .get(table)
                .and_then(|t| t.as_table())
                .map(|t| t.keys().filter(|k| members.contains(k)).cloned().collect())
                .unwrap_or_default()
        };
        out.insert(
            name,
            (internal("dependencies"), internal("dev-dependencies")),
        );
    }
    out
}

#[test]
fn dependency_edges_follow_the_code_map() {
    let edges = edges();
    assert!(edges.contains_key("envs") && edges.contains_key("cli"));
    for (krate, (deps, dev_deps)) in &edges {
        for dep in deps {
            let allowed = if LEAVES.contains(&krate.as_str()) {
                false
            } else if WIRE.contains(&krate.as_str()) {
                LEAVES.contains(&dep.as_str())
            } else if SERVICES.contains(&krate.as_str()) {
                LEAVES.contains(&dep.as_str()) || WIRE.contains(&dep.as_str())
            } else {
                krate == "cli" || krate == "tests"
            };
            assert!(
                allowed && dep != "tests" && !DEV_SUPPORT.contains(&dep.as_str()),
                "forbidden dependency edge {krate} -> {dep} (see ARCHITECTURE.md, code map)"
            );
        }
        for dep in dev_deps {
            assert!(
                dep != "tests",
                "nothing may depend on `tests` ({krate} does)"
            );
        }
    }
}
