//! The data root: the one directory a daemon (or a one-process front end)
//! opens job files under. It implements `common`'s [`DatasetOpener`], so a
//! job's `dataset.store` / `dataset.file` is looked up here and read by
//! `common`'s readers.
//!
//! Invariants:
//! - a path it hands out is canonical (symbolic links resolved) and lies
//!   inside the canonical data root: a relative name with `..`, an absolute
//!   name, or a link that leads out is refused with
//!   [`JobError::OutsideDataRoot`];
//! - it names only regular files (a directory is refused);
//! - the root is canonicalised on each lookup, not at construction, so a
//!   daemon whose root is missing still serves scene jobs and fails only
//!   the jobs that name a file, with an error that names the root.

use std::path::{Component, Path, PathBuf};

use paravol_common::job::{DatasetOpener, JobError};

/// A directory that job files are confined to.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DataRoot {
    root: PathBuf,
}

impl DataRoot {
    /// The data root at `root` (not checked until a file is looked up).
    pub fn new(root: impl Into<PathBuf>) -> DataRoot {
        DataRoot { root: root.into() }
    }

    /// The root as given.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// The canonical path of `rel` under the canonical root, refusing
    /// anything that leaves it (symbolic links included); `field` names the
    /// job key in errors.
    pub fn confine(&self, field: &str, rel: &Path) -> Result<PathBuf, JobError> {
        let outside = |why: String| JobError::OutsideDataRoot {
            field: field.to_string(),
            path: rel.display().to_string(),
            root: Some(self.root.clone()),
            why,
        };
        for component in rel.components() {
            match component {
                Component::Prefix(_) | Component::RootDir => {
                    return Err(outside(
                        "it is absolute; give a path relative to the data root".into(),
                    ));
                }
                Component::ParentDir => return Err(outside("it has a `..` component".into())),
                Component::CurDir | Component::Normal(_) => {}
            }
        }
        let invalid = |reason: String| JobError::Invalid {
            field: field.to_string(),
            reason,
        };
        let root = self.root.canonicalize().map_err(|e| {
            invalid(format!(
                "the data root {} cannot be used: {e}",
                self.root.display()
            ))
        })?;
        let canonical = match root.join(rel).canonicalize() {
            Ok(path) => path,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(JobError::NotFound {
                    field: field.to_string(),
                    path: rel.display().to_string(),
                });
            }
            Err(e) => {
                return Err(invalid(format!(
                    "{} cannot be resolved under the data root: {e}",
                    rel.display()
                )));
            }
        };
        if !canonical.starts_with(&root) {
            return Err(outside(format!(
                "it leads to {} through a symbolic link",
                canonical.display()
            )));
        }
        if !canonical.is_file() {
            return Err(invalid(format!("{} is not a file", rel.display())));
        }
        Ok(canonical)
    }
}

impl DatasetOpener for DataRoot {
    fn locate(&self, field: &str, rel: &Path) -> Result<PathBuf, JobError> {
        self.confine(field, rel)
    }

    fn root(&self) -> Option<&Path> {
        Some(&self.root)
    }
}

#[cfg(test)]
mod tests {
    use paravol_common::job::{DatasetRef, JobSpec};
    use paravol_common::scene::{SceneSource, make_scene};
    use paravol_common::store::write_store;

    use super::*;

    /// A fresh directory holding `volumes/small.pvs` (the simple scene, 24³
    /// in 8³ cells), removed on drop.
    struct Root(PathBuf);

    impl Drop for Root {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn root(tag: &str) -> Root {
        let dir =
            std::env::temp_dir().join(format!("paravol-data-root-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("volumes")).unwrap();
        let source = SceneSource::new(make_scene("simple", 24).unwrap(), 8).unwrap();
        write_store(&source, &dir.join("volumes/small.pvs"), &mut |_, _| {}).unwrap();
        Root(dir)
    }

    const STORE: &str = "[dataset]\nstore = \"volumes/small.pvs\"\n[path]\nkind = \"orbit\"\naxis = \"x\"\nstep_deg = 2.0\nframes = 3\n";

    /// What resolving the store job with `store` replaced by `path` under
    /// `root` gives, the root written as `<root>`.
    fn outcome(root: &Path, path: &str) -> String {
        let text = STORE.replace("volumes/small.pvs", path);
        let result = JobSpec::from_toml(&text).and_then(|s| s.resolve(&DataRoot::new(root)));
        let canonical = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
        let text = match result {
            Ok(job) => format!("ok: {:?}", job.dataset),
            Err(e) => e.to_string(),
        };
        text.replace(&canonical.display().to_string(), "<root>")
            .replace(&root.display().to_string(), "<root>")
    }

    #[test]
    fn confines_paths_to_the_root() {
        let r = root("confine");
        let dir = r.0.as_path();
        std::fs::create_dir_all(dir.join("dir.pvs")).unwrap();
        let cases = [
            (
                "volumes/small.pvs",
                "ok: Store { path: \"<root>/volumes/small.pvs\" }",
            ),
            (
                "./volumes/small.pvs",
                "ok: Store { path: \"<root>/volumes/small.pvs\" }",
            ),
            (
                "/etc/passwd.pvs",
                "dataset.store: \"/etc/passwd.pvs\" is outside the data root <root> (it is absolute; give a path relative to the data root)",
            ),
            (
                "../../etc/passwd.pvs",
                "dataset.store: \"../../etc/passwd.pvs\" is outside the data root <root> (it has a `..` component)",
            ),
            (
                "volumes/x.pvs",
                "dataset.store: volumes/x.pvs does not exist under the data root",
            ),
            ("dir.pvs", "dataset.store: dir.pvs is not a file"),
        ];
        for (path, want) in cases {
            assert_eq!(outcome(dir, path), want, "{path}");
        }
        // The confinement itself, without a job around it.
        let data = DataRoot::new(dir);
        let err = data
            .confine("dataset.file", Path::new("a/../b.raw"))
            .unwrap_err();
        assert!(matches!(err, JobError::OutsideDataRoot { .. }), "{err}");
        assert!(err.to_string().starts_with("dataset.file: "), "{err}");
        assert_eq!(data.root(), Some(dir));
    }

    #[test]
    fn a_missing_root_is_named() {
        let r = root("missing");
        let missing = r.0.join("no-such-root");
        let err = outcome(&missing, "volumes/small.pvs");
        assert!(
            err.starts_with("dataset.store: the data root <root> cannot be used: "),
            "{err}"
        );
        // Scene jobs need no root at all.
        let scene = JobSpec::from_toml("[dataset]\nscene = \"simple\"\nsize = 8\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 1\n").unwrap();
        let job = scene.resolve(&DataRoot::new(&missing)).unwrap();
        assert!(matches!(job.dataset, DatasetRef::Scene { .. }));
    }

    #[cfg(unix)]
    #[test]
    fn symbolic_links_may_not_escape() {
        use std::os::unix::fs::symlink;
        let outside = root("outside");
        let r = root("links");
        let dir = r.0.as_path();
        symlink(
            outside.0.join("volumes/small.pvs"),
            dir.join("volumes/link.pvs"),
        )
        .unwrap();
        symlink(outside.0.join("volumes"), dir.join("elsewhere")).unwrap();
        symlink(dir.join("volumes/small.pvs"), dir.join("inside.pvs")).unwrap();
        symlink(dir.join("gone.pvs"), dir.join("dangling.pvs")).unwrap();
        for path in ["volumes/link.pvs", "elsewhere/small.pvs"] {
            let text = outcome(dir, path);
            assert!(
                text.starts_with(&format!(
                    "dataset.store: \"{path}\" is outside the data root <root>"
                )) && text.contains("through a symbolic link"),
                "{text}"
            );
        }
        // A link that stays inside the root is fine; a dangling one is a
        // missing file.
        assert_eq!(
            outcome(dir, "inside.pvs"),
            "ok: Store { path: \"<root>/volumes/small.pvs\" }"
        );
        assert_eq!(
            outcome(dir, "dangling.pvs"),
            "dataset.store: dangling.pvs does not exist under the data root"
        );
    }
}
