//! Tidy checks: the layering of STYLE §1, module docs (STYLE §4), banned
//! calls, and the Architecture Invariants that can be checked mechanically
//! (no wire types in the daemons' domain rooms, no file over 1,000 lines,
//! no import cycle between the core's modules, the crate graph), enforced
//! by reading the workspace itself.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            if path.file_name().is_some_and(|n| n != "target") {
                rust_files(&path, out);
            }
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn sources() -> Vec<PathBuf> {
    let mut files = Vec::new();
    for dir in [
        "src",
        "common/src",
        "worker/src",
        "coordinator/src",
        "proto/src",
        "daemon/src",
        "dashboard/src",
        "tests",
    ] {
        rust_files(&root().join(dir), &mut files);
    }
    assert!(files.len() > 10, "found too few sources: {files:?}");
    files
}

/// Every module opens with a `//!` doc stating its purpose.
#[test]
fn every_module_has_a_doc() {
    let missing: Vec<_> = sources()
        .into_iter()
        .filter(|p| {
            let text = std::fs::read_to_string(p).unwrap_or_default();
            !text.trim_start().starts_with("//!")
        })
        .collect();
    assert!(missing.is_empty(), "modules without a //! doc: {missing:?}");
}

/// `std::env::set_var` and friends are banned: config comes in as values.
#[test]
fn no_environment_mutation() {
    for p in sources() {
        let text = std::fs::read_to_string(&p).unwrap_or_default();
        for banned in ["env::set_var(", "env::remove_var("] {
            assert!(
                !text.contains(banned) || p.ends_with("tidy.rs"),
                "{} calls {banned}",
                p.display()
            );
        }
    }
}

/// The dependency graph of STYLE §1: `common` is pure (no async runtime,
/// no RPC, no anyhow); worker and coordinator never depend on each other.
#[test]
fn layering_holds() {
    let out = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");
    let packages = meta["packages"].as_array().expect("packages");
    let deps_of = |name: &str| -> Vec<String> {
        packages
            .iter()
            .find(|p| p["name"] == name)
            .map(|p| {
                p["dependencies"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter(|d| d["kind"].is_null())
                    .map(|d| d["name"].as_str().unwrap_or_default().to_string())
                    .collect()
            })
            .unwrap_or_default()
    };
    let common = deps_of("paravol-common");
    assert!(!common.is_empty(), "paravol-common not found");
    for banned in [
        "tokio",
        "tonic",
        "quinn",
        "prost",
        "hyper",
        "anyhow",
        "rusqlite",
        "paravol-proto",
    ] {
        assert!(
            !common.contains(&banned.to_string()),
            "common depends on {banned}"
        );
    }
    let worker = deps_of("paravol-worker");
    let coordinator = deps_of("paravol-coordinator");
    assert!(!worker.contains(&"paravol-coordinator".to_string()));
    assert!(!coordinator.contains(&"paravol-worker".to_string()));
    // The shared daemon crate: both daemons use it; it knows no wire types
    // and neither daemon.
    let daemon = deps_of("paravol-daemon");
    assert!(
        packages.iter().any(|p| p["name"] == "paravol-daemon"),
        "the paravol-daemon crate is missing from the workspace"
    );
    for user in [&worker, &coordinator] {
        assert!(user.contains(&"paravol-daemon".to_string()));
    }
    for banned in [
        "tonic",
        "prost",
        "paravol-proto",
        "paravol-worker",
        "paravol-coordinator",
    ] {
        assert!(
            !daemon.contains(&banned.to_string()),
            "paravol-daemon depends on {banned}"
        );
    }
}

/// A file's code lines: comments dropped, and an inline unit-test module
/// (`#[cfg(test)]` then `mod tests {`) cut off with everything after it.
fn code_lines(text: &str) -> Vec<&str> {
    let lines: Vec<&str> = text.lines().collect();
    let end = (0..lines.len())
        .find(|&i| {
            lines[i].trim() == "#[cfg(test)]"
                && lines
                    .get(i + 1)
                    .is_some_and(|n| n.trim_start().starts_with("mod tests {"))
        })
        .unwrap_or(lines.len());
    lines[..end]
        .iter()
        .copied()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect()
}

/// Architecture Invariant: the coordinator's service rooms and registry and
/// the worker's runner see no `pb::`, `tonic` or `prost` types.
#[test]
fn domain_rooms_see_no_wire_types() {
    let mut files = Vec::new();
    rust_files(&root().join("coordinator/src/service"), &mut files);
    for f in [
        "coordinator/src/registry.rs",
        "coordinator/src/job_store.rs",
        "worker/src/runner.rs",
        "worker/src/epoch.rs",
    ] {
        files.push(root().join(f));
    }
    let mut offenders = Vec::new();
    for p in &files {
        let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        for (i, line) in text.lines().enumerate() {
            if line.trim_start().starts_with("//") {
                continue;
            }
            if ["pb::", "tonic", "prost"].iter().any(|w| line.contains(w)) {
                offenders.push(format!("{}:{}: {}", p.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "wire types in domain rooms:\n{}",
        offenders.join("\n")
    );
}

/// Architecture Invariant: workers never parse or resolve a job: the job
/// arrives resolved (`paravol_proto::job_from_wire`), and a store or file is
/// looked up only in the worker's own data root.
#[test]
fn workers_neither_parse_nor_resolve_jobs() {
    let mut files = Vec::new();
    rust_files(&root().join("worker/src"), &mut files);
    let mut offenders = Vec::new();
    for p in &files {
        let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        for line in code_lines(&text) {
            if ["from_toml", ".resolve(", "spec_toml"]
                .iter()
                .any(|w| line.contains(w))
            {
                offenders.push(format!("{}: {}", p.display(), line.trim()));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "the worker parses or resolves jobs:\n{}",
        offenders.join("\n")
    );
}

/// Files allowed over the limit (none: every file was split; an entry that
/// is no longer over fails the test).
const LONG_FILES_ALLOWED: &[&str] = &[];

/// Architecture Invariant: no non-test `.rs` file is over 1,000 lines
/// (files named `tests.rs` and files under `tests/` are tests).
#[test]
fn no_source_file_over_1000_lines() {
    let mut files = Vec::new();
    for dir in ["src", "common", "worker", "coordinator", "proto", "daemon"] {
        rust_files(&root().join(dir), &mut files);
    }
    let mut long = BTreeSet::new();
    for p in files {
        let rel = p
            .strip_prefix(root())
            .unwrap_or(&p)
            .to_string_lossy()
            .into_owned();
        if rel.ends_with("tests.rs") || rel.split('/').any(|c| c == "tests" || c == "benches") {
            continue;
        }
        let n = std::fs::read_to_string(&p)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if n > 1000 {
            long.insert(rel);
        }
    }
    let allowed: BTreeSet<String> = LONG_FILES_ALLOWED.iter().map(|s| s.to_string()).collect();
    let new: Vec<_> = long.difference(&allowed).collect();
    assert!(new.is_empty(), "files over 1,000 lines: {new:?}");
    let stale: Vec<_> = allowed.difference(&long).collect();
    assert!(
        stale.is_empty(),
        "no longer over 1,000 lines, remove from LONG_FILES_ALLOWED: {stale:?}"
    );
}

/// The module path of a file of `common/src` (`schedule::plan`,
/// `schedule` for `schedule/mod.rs`, "" for `lib.rs`).
fn module_of(rel: &Path) -> String {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().into_owned())
        .collect();
    if let Some(last) = parts.last_mut() {
        *last = last.trim_end_matches(".rs").to_string();
    }
    if parts.last().is_some_and(|l| l == "mod" || l == "lib") {
        parts.pop();
    }
    parts.join("::")
}

/// Expands `a::{b, c::{d, e}}` into `a::b`, `a::c::d`, `a::c::e`.
fn expand_use(tree: &str) -> Vec<String> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        return vec![tree.split(" as ").next().unwrap_or(tree).trim().to_string()];
    };
    let prefix = tree[..open].trim_end_matches("::");
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let mut items = Vec::new();
    let (mut depth, mut start) = (0, 0);
    for (i, c) in inner.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&inner[start..]);
    items
        .into_iter()
        .filter(|i| !i.trim().is_empty())
        .flat_map(expand_use)
        .map(|tail| {
            if tail == "self" {
                prefix.to_string()
            } else {
                format!("{prefix}::{tail}")
            }
        })
        .collect()
}

/// Paths written inline in code, `crate::a::b(..)` or `super::a::f(..)`
/// (a `use` with braces is read by [`expand_use`]).
fn inline_paths(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    for start in ["crate::", "super::"] {
        for (i, _) in code.match_indices(start) {
            let before = code[..i].chars().next_back();
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                continue;
            }
            let path: String = code[i..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            let path = path.trim_end_matches(':').to_string();
            if path.len() > start.len() {
                out.push(path);
            }
        }
    }
    out
}

/// Edges `from -> to` between the modules of `common` from their `use
/// crate::…` and `use super::…` lines and inline `crate::…`/`super::…`
/// paths (test code cut off). Edges between a
/// module and its own ancestors are structure, not imports, and are left
/// out.
fn common_module_graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = root().join("common/src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let modules: BTreeSet<String> = files
        .iter()
        .map(|p| module_of(p.strip_prefix(&src).unwrap_or(p)))
        .collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for p in &files {
        if p.ends_with("tests.rs") {
            continue;
        }
        let rel = p.strip_prefix(&src).unwrap_or(p);
        let from = module_of(rel);
        let text = std::fs::read_to_string(p).unwrap_or_default();
        let code = code_lines(&text).join("\n");
        let mut paths = inline_paths(&code);
        for stmt in code.split(';') {
            let stmt = stmt.trim();
            if let Some(tree) = stmt
                .strip_prefix("pub use ")
                .or_else(|| stmt.strip_prefix("pub(crate) use "))
                .or_else(|| stmt.strip_prefix("use "))
            {
                paths.extend(expand_use(tree));
            }
        }
        {
            for path in paths {
                // `super` is the parent module, for a leaf file and a mod.rs alike.
                let absolute = if let Some(rest) = path.strip_prefix("crate::") {
                    rest.to_string()
                } else if let Some(rest) = path.strip_prefix("super::") {
                    let mut base: Vec<&str> = from.split("::").filter(|s| !s.is_empty()).collect();
                    base.pop();
                    base.push(rest);
                    base.join("::")
                } else {
                    continue;
                };
                // The longest prefix that is a module file.
                let segs: Vec<&str> = absolute.split("::").collect();
                let to = (1..=segs.len())
                    .rev()
                    .map(|n| segs[..n].join("::"))
                    .find(|m| modules.contains(m));
                let Some(to) = to else { continue };
                let related = to == from
                    || from.starts_with(&format!("{to}::"))
                    || to.starts_with(&format!("{from}::"));
                if !related && !from.is_empty() {
                    graph.entry(from.clone()).or_default().insert(to);
                }
            }
        }
    }
    graph
}

/// Strongly connected components with more than one module (the cycles).
fn cycles(graph: &BTreeMap<String, BTreeSet<String>>) -> BTreeSet<Vec<String>> {
    let nodes: BTreeSet<&String> = graph.keys().chain(graph.values().flatten()).collect();
    let reach = |start: &String| -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut todo = vec![start.clone()];
        while let Some(n) = todo.pop() {
            for m in graph.get(&n).into_iter().flatten() {
                if seen.insert(m.clone()) {
                    todo.push(m.clone());
                }
            }
        }
        seen
    };
    let reachable: BTreeMap<&String, BTreeSet<String>> =
        nodes.iter().map(|n| (*n, reach(n))).collect();
    let mut out = BTreeSet::new();
    for n in &nodes {
        let component: Vec<String> = nodes
            .iter()
            .filter(|m| reachable[*n].contains(**m) && reachable[**m].contains(*n))
            .map(|m| (*m).clone())
            .collect();
        if component.len() > 1 {
            out.insert(component);
        }
    }
    out
}

/// Import cycles between modules of `common` when this check was written;
/// the helper removing them empties this list (a cycle that is gone fails
/// the test until its entry is removed).
const CYCLES_ALLOWED: &[&[&str]] = &[];

/// Architecture Invariant: no import cycle between the modules of `common`.
#[test]
fn no_import_cycles_in_common() {
    let graph = common_module_graph();
    assert!(
        graph.contains_key("schedule::plan"),
        "the module graph was not read: {graph:?}"
    );
    let found = cycles(&graph);
    let allowed: BTreeSet<Vec<String>> = CYCLES_ALLOWED
        .iter()
        .map(|c| c.iter().map(|s| s.to_string()).collect())
        .collect();
    let new: Vec<_> = found.difference(&allowed).collect();
    assert!(new.is_empty(), "import cycles in common: {new:?}");
    let stale: Vec<_> = allowed.difference(&found).collect();
    assert!(
        stale.is_empty(),
        "these cycles are gone, remove them from CYCLES_ALLOWED: {stale:?}"
    );
}

/// The cycle finder itself: a planted cycle is found, a chain is not.
#[test]
fn the_cycle_finder_finds_planted_cycles() {
    let g = |edges: &[(&str, &str)]| {
        let mut m: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            m.entry(a.to_string()).or_default().insert(b.to_string());
        }
        m
    };
    assert!(cycles(&g(&[("a", "b"), ("b", "c")])).is_empty());
    let found = cycles(&g(&[("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")]));
    assert_eq!(
        found.into_iter().collect::<Vec<_>>(),
        vec![vec!["a".to_string(), "b".into(), "c".into()]]
    );
    assert_eq!(
        expand_use("schedule::{plan::{JobPlan, Phase}, NodeId, self}"),
        vec![
            "schedule::plan::JobPlan",
            "schedule::plan::Phase",
            "schedule::NodeId",
            "schedule"
        ]
    );
    assert_eq!(module_of(Path::new("schedule/mod.rs")), "schedule");
    assert_eq!(module_of(Path::new("schedule/plan.rs")), "schedule::plan");
}
