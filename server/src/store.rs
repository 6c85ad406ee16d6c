//! The embedded ACID store of session configurations: SQLite (bundled) in the data dir.
//!
//! Writes are synchronous (`synchronous=FULL` in WAL mode), so an acknowledged config
//! survives `kill -9` and power loss. The methods block; async callers run them on the
//! blocking pool.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension, params};

/// Why the store failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The data directory could not be created.
    #[error("cannot create data dir {path}: {source}")]
    DataDir {
        /// The directory.
        path: PathBuf,
        /// The IO error.
        source: std::io::Error,
    },
    /// SQLite reported an error.
    #[error("database: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// A previous panic while holding the connection.
    #[error("database connection poisoned")]
    Poisoned,
}

/// Session configurations, keyed by session id, as canonical JSON.
#[derive(Debug)]
pub struct Store {
    /// The one connection; SQLite serialises writers anyway.
    connection: Mutex<Connection>,
    /// The database file.
    path: PathBuf,
}

impl Store {
    /// Opens (or creates) `zmpc.sqlite3` in `data_dir`.
    pub fn open(data_dir: &Path) -> Result<Self, StoreError> {
        std::fs::create_dir_all(data_dir).map_err(|source| StoreError::DataDir {
            path: data_dir.to_path_buf(),
            source,
        })?;
        let path = data_dir.join("zmpc.sqlite3");
        let connection = Connection::open(&path)?;
        connection.pragma_update(None, "journal_mode", "WAL")?;
        connection.pragma_update(None, "synchronous", "FULL")?;
        connection.execute_batch(
            "CREATE TABLE IF NOT EXISTS sessions (
                 id TEXT PRIMARY KEY NOT NULL,
                 config TEXT NOT NULL,
                 updated_at_ms INTEGER NOT NULL
             )",
        )?;
        Ok(Self {
            connection: Mutex::new(connection),
            path,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn with<T>(&self, operation: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> Result<T, StoreError> {
        let connection = self.connection.lock().map_err(|_| StoreError::Poisoned)?;
        Ok(operation(&connection)?)
    }

    /// Writes the config of `id` durably. Returns whether the session already existed.
    pub fn put(&self, id: &str, config_json: &str) -> Result<bool, StoreError> {
        let now_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |elapsed| elapsed.as_millis() as i64);
        self.with(|connection| {
            let existed: Option<i64> = connection
                .query_row("SELECT 1 FROM sessions WHERE id = ?1", params![id], |row| row.get(0))
                .optional()?;
            connection.execute(
                "INSERT INTO sessions (id, config, updated_at_ms) VALUES (?1, ?2, ?3)
                 ON CONFLICT(id) DO UPDATE SET config = excluded.config, updated_at_ms = excluded.updated_at_ms",
                params![id, config_json, now_ms],
            )?;
            Ok(existed.is_some())
        })
    }

    /// Removes `id`. Returns whether it existed.
    pub fn delete(&self, id: &str) -> Result<bool, StoreError> {
        self.with(|connection| Ok(connection.execute("DELETE FROM sessions WHERE id = ?1", params![id])? > 0))
    }

    /// Every stored (id, config JSON), ordered by id.
    pub fn load_all(&self) -> Result<Vec<(String, String)>, StoreError> {
        self.with(|connection| {
            let mut statement = connection.prepare("SELECT id, config FROM sessions ORDER BY id")?;
            let rows = statement.query_map([], |row| Ok((row.get(0)?, row.get(1)?)))?;
            rows.collect()
        })
    }

    /// Folds the write-ahead log into the database file, at shutdown.
    pub fn checkpoint(&self) -> Result<(), StoreError> {
        self.with(|connection| connection.execute_batch("PRAGMA wal_checkpoint(TRUNCATE)"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_persist_across_reopen() {
        let dir = std::env::temp_dir().join(format!("zmpc-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        {
            let store = Store::open(&dir).expect("opens");
            assert!(!store.put("b", r#"{"np": 10}"#).expect("put"));
            assert!(!store.put("a", "{}").expect("put"));
            assert!(store.put("b", r#"{"np": 12}"#).expect("replace"));
        }
        let store = Store::open(&dir).expect("reopens");
        assert_eq!(
            store.load_all().expect("loads"),
            vec![
                ("a".to_string(), "{}".to_string()),
                ("b".to_string(), r#"{"np": 12}"#.to_string())
            ]
        );
        assert!(store.delete("a").expect("delete"));
        assert!(!store.delete("a").expect("delete again"));
        store.checkpoint().expect("checkpoint");
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
