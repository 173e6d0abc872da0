//! Tidy checks: the layering of STYLE §1, module docs (STYLE §4) and banned
//! calls, enforced by reading the workspace itself.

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
}
