//! Secrets (user, read and join tokens): where they come from and how they
//! are compared.
//!
//! Invariants:
//! - a token is read from a file named in the configuration, else from the
//!   systemd credential `$CREDENTIALS_DIRECTORY/<name>`; surrounding white
//!   space (a trailing newline) is dropped and an empty file is an error;
//! - a [`Secret`] never prints its value (`Debug` and `Display` show
//!   `<secret>`), so logging a configuration cannot leak it;
//! - [`Secret::matches`] and every other comparison of secret values in
//!   the daemons ([`same_bytes`], [`same_str`], [`same_u128`]: tokens,
//!   certificate digests, fencing tokens) run in constant time (`subtle`):
//!   strings are compared by their SHA-256 digests, so neither the bytes
//!   nor the length of a secret leaks through timing.

use std::path::{Path, PathBuf};

use subtle::ConstantTimeEq;

use crate::config::Source;

/// A token held in memory.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<secret>")
    }
}

impl std::fmt::Display for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<secret>")
    }
}

impl Secret {
    /// Wraps a value (at least 8 characters).
    pub fn new(value: impl Into<String>) -> Result<Secret, String> {
        let value = value.into();
        if value.chars().count() < 8 {
            return Err("a token must have at least 8 characters".into());
        }
        Ok(Secret(value))
    }

    /// The value, to send it (never to log it).
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// Whether `candidate` is this token, in constant time (also over
    /// the length: see [`same_str`]).
    pub fn matches(&self, candidate: &str) -> bool {
        same_str(&self.0, candidate)
    }
}

/// Whether two secret strings are equal, in time independent of their
/// bytes and of where they differ: both are hashed (SHA-256, whose time
/// depends only on the length) and the digests compared with `subtle`, so
/// a wrong guess of any length costs the same as a right one.
pub fn same_str(a: &str, b: &str) -> bool {
    use sha2::{Digest, Sha256};
    let (da, db) = (Sha256::digest(a.as_bytes()), Sha256::digest(b.as_bytes()));
    bool::from(da.as_slice().ct_eq(db.as_slice()))
}

/// Whether two equal-length secret byte strings (digests) are equal, in
/// constant time; different lengths are unequal without looking at bytes
/// (the lengths of digests are public).
pub fn same_bytes(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && bool::from(a.ct_eq(b))
}

/// Whether two fencing tokens are equal, in constant time.
pub fn same_u128(a: u128, b: u128) -> bool {
    same_bytes(&a.to_le_bytes(), &b.to_le_bytes())
}

/// Reads a token from `file`.
pub fn from_file(file: &Path) -> Result<Secret, String> {
    let text =
        std::fs::read_to_string(file).map_err(|e| format!("reading {}: {e}", file.display()))?;
    let value = text.trim();
    if value.is_empty() {
        return Err(format!("{} is empty", file.display()));
    }
    Secret::new(value).map_err(|e| format!("{}: {e}", file.display()))
}

/// The token named `credential`: from `file` when set, else from
/// `$CREDENTIALS_DIRECTORY/<credential>` when that file exists (systemd's
/// `LoadCredential=`), else none.
pub fn load(
    file: Option<&Path>,
    credential: &str,
    env: &dyn Source,
) -> Result<Option<Secret>, String> {
    if let Some(f) = file {
        return from_file(f).map(Some);
    }
    let dir = env
        .vars()
        .into_iter()
        .find(|(k, _)| k == "CREDENTIALS_DIRECTORY")
        .map(|(_, v)| PathBuf::from(v));
    match dir.map(|d| d.join(credential)) {
        Some(p) if p.is_file() => from_file(&p).map(Some),
        _ => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    #[test]
    fn tokens_come_from_files_and_credentials_and_never_print() {
        let dir = std::env::temp_dir().join(format!("paravol-secret-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("token");
        std::fs::write(&file, "correct-horse-battery\n").unwrap();
        let s = from_file(&file).unwrap();
        assert_eq!(s.expose(), "correct-horse-battery");
        assert!(s.matches("correct-horse-battery"));
        assert!(!s.matches("correct-horse-batterz"));
        assert!(!s.matches("correct"));
        assert!(!s.matches(""));
        assert_eq!(format!("{s:?} {s}"), "<secret> <secret>");
        // A systemd credential, when no file is named.
        let creds = dir.join("creds");
        std::fs::create_dir_all(&creds).unwrap();
        std::fs::write(creds.join("join_token"), "from-systemd-1234").unwrap();
        let env: HashMap<String, String> = [(
            "CREDENTIALS_DIRECTORY".to_string(),
            creds.display().to_string(),
        )]
        .into();
        let c = load(None, "join_token", &env).unwrap().unwrap();
        assert!(c.matches("from-systemd-1234"));
        assert!(load(None, "token", &env).unwrap().is_none());
        // The named file wins over the credential.
        assert!(
            load(Some(&file), "join_token", &env)
                .unwrap()
                .unwrap()
                .matches("correct-horse-battery")
        );
        // Empty, short and missing files are errors naming the file.
        std::fs::write(dir.join("empty"), "\n").unwrap();
        assert!(from_file(&dir.join("empty")).unwrap_err().contains("empty"));
        std::fs::write(dir.join("short"), "abc").unwrap();
        assert!(from_file(&dir.join("short")).unwrap_err().contains("8"));
        assert!(from_file(&dir.join("nope")).unwrap_err().contains("nope"));
    }

    #[test]
    fn constant_time_comparisons_tell_equal_from_unequal() {
        assert!(same_str("join-token-1234", "join-token-1234"));
        assert!(!same_str("join-token-1234", "join-token-1235"));
        assert!(!same_str("join-token-1234", "join-token-12345"));
        assert!(!same_str("", "x"));
        assert!(same_str("", ""));
        assert!(same_bytes(&[1, 2, 3], &[1, 2, 3]));
        assert!(!same_bytes(&[1, 2, 3], &[1, 2, 4]));
        assert!(!same_bytes(&[1, 2, 3], &[1, 2]));
        let t = 0xfeed_beef_0000_0001_2345_6789_abcd_ef01u128;
        assert!(same_u128(t, t));
        assert!(!same_u128(t, t ^ (1 << 127)));
        assert!(!same_u128(t, t ^ 1));
    }
}
