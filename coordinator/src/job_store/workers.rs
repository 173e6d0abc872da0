//! Worker registrations in the job store: each registration gets a row
//! whose AUTOINCREMENT id is the worker id, so an id is never handed out
//! twice, also across coordinator restarts, and its 128-bit fencing token
//! (incarnation) is kept with it.
//!
//! Invariant: ids only grow; an id beyond `u32` is an error, never wrapped.

use rusqlite::params;

use super::{JobStore, JobStoreError};

impl JobStore {
    /// Records a new registration of `name`, running paravol `version`,
    /// with fencing token `incarnation`; returns its worker id, never
    /// returned before by this database.
    pub fn register_worker(
        &self,
        name: &str,
        version: &str,
        incarnation: u128,
        now_ms: u64,
    ) -> Result<u32, JobStoreError> {
        let op = "registering a worker";
        let now = self.time(op, now_ms)?;
        let tx = self.write(op)?;
        tx.execute(
            "INSERT INTO workers (name, incarnation, registered_ms, version) VALUES (?1, ?2, ?3, ?4)",
            params![name, format!("{incarnation:032x}"), now, version],
        )
        .map_err(|e| self.error(op, e))?;
        let rowid = tx.last_insert_rowid();
        let id = u32::try_from(rowid)
            .map_err(|_| self.invalid(op, format!("worker id {rowid} is beyond u32")))?;
        self.commit(tx, op)?;
        Ok(id)
    }

    /// The paravol version worker `id` registered with (empty for a
    /// registration recorded before versions were kept), if it registered
    /// here.
    pub fn worker_version(&self, id: u32) -> Result<Option<String>, JobStoreError> {
        use rusqlite::OptionalExtension;
        let op = format!("reading worker {id}");
        self.conn
            .query_row(
                "SELECT version FROM workers WHERE id = ?1",
                [i64::from(id)],
                |row| row.get(0),
            )
            .optional()
            .map_err(|e| self.error(&op, e))
    }

    /// The fencing token recorded for worker `id`, if it registered here.
    pub fn worker_incarnation(&self, id: u32) -> Result<Option<u128>, JobStoreError> {
        use rusqlite::OptionalExtension;
        let op = format!("reading worker {id}");
        let hex: Option<String> = self
            .conn
            .query_row(
                "SELECT incarnation FROM workers WHERE id = ?1",
                [i64::from(id)],
                |row| row.get(0),
            )
            .optional()
            .map_err(|e| self.error(&op, e))?;
        hex.map(|h| {
            u128::from_str_radix(&h, 16)
                .map_err(|_| self.invalid(&op, format!("the stored token {h:?} is not hex")))
        })
        .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_ids_are_never_reused_across_reopenings_and_tokens_are_kept() {
        let dir = std::env::temp_dir().join(format!("paravol-workers-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("jobs.sqlite");
        let token = 0xfeed_beef_0000_0001_2345_6789_abcd_ef01u128;
        let (a, b) = {
            let s = JobStore::open(&db).unwrap();
            let a = s.register_worker("a", "0.1.0", token, 1).unwrap();
            let b = s.register_worker("b", "0.2.0", 7, 2).unwrap();
            (a, b)
        };
        assert!(b > a);
        let s = JobStore::open(&db).unwrap();
        let c = s.register_worker("a", "0.1.0", 9, 3).unwrap();
        assert!(c > b, "an id after a restart is new: {c} after {b}");
        assert_eq!(s.worker_incarnation(a).unwrap(), Some(token));
        assert_eq!(s.worker_incarnation(c + 100).unwrap(), None);
        assert_eq!(s.worker_version(b).unwrap().as_deref(), Some("0.2.0"));
        assert_eq!(s.worker_version(c + 100).unwrap(), None);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_version_2_database_migrates_and_keeps_its_workers() {
        let dir = std::env::temp_dir().join(format!("paravol-workers-v2-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("jobs.sqlite");
        {
            // A database as schema version 2 left it.
            let conn = rusqlite::Connection::open(&db).unwrap();
            conn.execute_batch(
                "CREATE TABLE schema_version (version INTEGER NOT NULL);
                 INSERT INTO schema_version (version) VALUES (0);",
            )
            .unwrap();
            for sql in &super::super::MIGRATIONS[..2] {
                conn.execute_batch(sql).unwrap();
            }
            conn.execute("UPDATE schema_version SET version = 2", [])
                .unwrap();
            conn.execute(
                "INSERT INTO workers (name, incarnation, registered_ms) VALUES ('old', ?1, 5)",
                [format!("{:032x}", 42u128)],
            )
            .unwrap();
        }
        let s = JobStore::open(&db).unwrap();
        assert_eq!(s.worker_incarnation(1).unwrap(), Some(42));
        assert_eq!(s.worker_version(1).unwrap().as_deref(), Some(""));
        let id = s.register_worker("new", "0.1.0", 7, 6).unwrap();
        assert_eq!(id, 2);
        assert_eq!(s.worker_version(id).unwrap().as_deref(), Some("0.1.0"));
        let v: i64 = s
            .conn
            .query_row("SELECT version FROM schema_version", [], |r| r.get(0))
            .unwrap();
        assert_eq!(v, super::super::SCHEMA_VERSION);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
