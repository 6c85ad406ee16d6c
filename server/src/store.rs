//! The embedded ACID store of session configurations: SQLite (bundled) in the data dir.
//!
//! Writes are synchronous (`synchronous=FULL` in WAL mode), so an acknowledged config
//! survives `kill -9` and power loss. The methods block; async callers run them on the
//! blocking pool.
//!
//! Every row carries the HLC timestamp of the write that made it (`stamp`, as zenoh
//! prints it), and a delete leaves a tombstone with its own, so that a cluster's
//! servers order concurrent writes alike (the last writer wins) and a server that
//! rejoins learns of deletes made while it was away. A row written before stamps
//! existed has none and loses to any stamped write. Tombstones are kept up to
//! [`MAX_TOMBSTONES`], the oldest pruned first.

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

/// The most tombstones kept (about 100 bytes each).
pub const MAX_TOMBSTONES: usize = 100_000;

/// One stored session: its config (`None` for a tombstone) and the stamp of the write.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredRecord {
    /// The session id.
    pub id: String,
    /// The config as canonical JSON, or `None` once deleted.
    pub config: Option<String>,
    /// The HLC timestamp of the write, if it had one.
    pub stamp: Option<String>,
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
             );
             CREATE TABLE IF NOT EXISTS tombstones (
                 id TEXT PRIMARY KEY NOT NULL,
                 stamp TEXT NOT NULL,
                 deleted_at_ms INTEGER NOT NULL
             )",
        )?;
        let stamped: bool = connection
            .prepare("SELECT 1 FROM pragma_table_info('sessions') WHERE name = 'stamp'")?
            .exists([])?;
        if !stamped {
            connection.execute_batch("ALTER TABLE sessions ADD COLUMN stamp TEXT")?;
        }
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

    /// Writes the config of `id` durably with the stamp of its write, replacing any
    /// tombstone. Returns whether the session already existed.
    pub fn put(&self, id: &str, config_json: &str, stamp: &str) -> Result<bool, StoreError> {
        self.with(|connection| {
            let transaction = connection.unchecked_transaction()?;
            let existed: Option<i64> = transaction
                .query_row("SELECT 1 FROM sessions WHERE id = ?1", params![id], |row| row.get(0))
                .optional()?;
            transaction.execute(
                "INSERT INTO sessions (id, config, updated_at_ms, stamp) VALUES (?1, ?2, ?3, ?4)
                 ON CONFLICT(id) DO UPDATE SET config = excluded.config, updated_at_ms = excluded.updated_at_ms,
                 stamp = excluded.stamp",
                params![id, config_json, now_ms(), stamp],
            )?;
            transaction.execute("DELETE FROM tombstones WHERE id = ?1", params![id])?;
            transaction.commit()?;
            Ok(existed.is_some())
        })
    }

    /// Removes `id`, leaving a tombstone with the stamp of the delete. Returns whether
    /// it existed.
    pub fn delete(&self, id: &str, stamp: &str) -> Result<bool, StoreError> {
        self.with(|connection| {
            let transaction = connection.unchecked_transaction()?;
            let existed = transaction.execute("DELETE FROM sessions WHERE id = ?1", params![id])? > 0;
            transaction.execute(
                "INSERT INTO tombstones (id, stamp, deleted_at_ms) VALUES (?1, ?2, ?3)
                 ON CONFLICT(id) DO UPDATE SET stamp = excluded.stamp, deleted_at_ms = excluded.deleted_at_ms",
                params![id, stamp, now_ms()],
            )?;
            transaction.execute(
                "DELETE FROM tombstones WHERE id IN (SELECT id FROM tombstones
                 ORDER BY deleted_at_ms DESC LIMIT -1 OFFSET ?1)",
                params![MAX_TOMBSTONES as i64],
            )?;
            transaction.commit()?;
            Ok(existed)
        })
    }

    /// The stored record of `id`, tombstone or config, if there is one.
    pub fn record(&self, id: &str) -> Result<Option<StoredRecord>, StoreError> {
        self.with(|connection| {
            let live = connection
                .query_row("SELECT config, stamp FROM sessions WHERE id = ?1", params![id], |row| {
                    Ok(StoredRecord {
                        id: id.to_string(),
                        config: Some(row.get(0)?),
                        stamp: row.get(1)?,
                    })
                })
                .optional()?;
            match live {
                Some(record) => Ok(Some(record)),
                None => connection
                    .query_row("SELECT stamp FROM tombstones WHERE id = ?1", params![id], |row| {
                        Ok(StoredRecord {
                            id: id.to_string(),
                            config: None,
                            stamp: Some(row.get(0)?),
                        })
                    })
                    .optional(),
            }
        })
    }

    /// Every stored (id, config JSON), ordered by id.
    pub fn load_all(&self) -> Result<Vec<(String, String)>, StoreError> {
        self.with(|connection| {
            let mut statement = connection.prepare("SELECT id, config FROM sessions ORDER BY id")?;
            let rows = statement.query_map([], |row| Ok((row.get(0)?, row.get(1)?)))?;
            rows.collect()
        })
    }

    /// Every stored record, configs then tombstones, each ordered by id.
    pub fn records(&self) -> Result<Vec<StoredRecord>, StoreError> {
        self.with(|connection| {
            let mut records = Vec::new();
            let mut statement = connection.prepare("SELECT id, config, stamp FROM sessions ORDER BY id")?;
            for record in statement.query_map([], |row| {
                Ok(StoredRecord {
                    id: row.get(0)?,
                    config: Some(row.get(1)?),
                    stamp: row.get(2)?,
                })
            })? {
                records.push(record?);
            }
            let mut statement = connection.prepare("SELECT id, stamp FROM tombstones ORDER BY id")?;
            for record in statement.query_map([], |row| {
                Ok(StoredRecord {
                    id: row.get(0)?,
                    config: None,
                    stamp: Some(row.get(1)?),
                })
            })? {
                records.push(record?);
            }
            Ok(records)
        })
    }

    /// Folds the write-ahead log into the database file, at shutdown.
    pub fn checkpoint(&self) -> Result<(), StoreError> {
        self.with(|connection| connection.execute_batch("PRAGMA wal_checkpoint(TRUNCATE)"))
    }
}

/// Milliseconds since the Unix epoch, for the rows' wall-clock columns.
fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |elapsed| elapsed.as_millis() as i64)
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
            assert!(!store.put("b", r#"{"np": 10}"#, "1/1").expect("put"));
            assert!(!store.put("a", "{}", "2/1").expect("put"));
            assert!(store.put("b", r#"{"np": 12}"#, "3/1").expect("replace"));
        }
        let store = Store::open(&dir).expect("reopens");
        assert_eq!(
            store.load_all().expect("loads"),
            vec![
                ("a".to_string(), "{}".to_string()),
                ("b".to_string(), r#"{"np": 12}"#.to_string())
            ]
        );
        assert!(store.delete("a", "4/1").expect("delete"));
        assert!(!store.delete("a", "5/1").expect("delete again"));
        let tombstone = StoredRecord {
            id: "a".to_string(),
            config: None,
            stamp: Some("5/1".to_string()),
        };
        assert_eq!(store.record("a").expect("record"), Some(tombstone.clone()));
        assert_eq!(
            store.records().expect("records"),
            vec![
                StoredRecord {
                    id: "b".to_string(),
                    config: Some(r#"{"np": 12}"#.to_string()),
                    stamp: Some("3/1".to_string()),
                },
                tombstone
            ]
        );
        // A put over a tombstone removes it.
        store.put("a", "{}", "6/1").expect("put again");
        assert_eq!(
            store.record("a").expect("record").and_then(|r| r.config),
            Some("{}".to_string())
        );
        assert_eq!(store.records().expect("records").len(), 2);
        store.checkpoint().expect("checkpoint");
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn a_store_from_before_stamps_is_upgraded_in_place() {
        let dir = std::env::temp_dir().join(format!("zmpc-store-legacy-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        {
            let connection = Connection::open(dir.join("zmpc.sqlite3")).expect("open");
            connection
                .execute_batch(
                    "CREATE TABLE sessions (id TEXT PRIMARY KEY NOT NULL, config TEXT NOT NULL,
                     updated_at_ms INTEGER NOT NULL);
                     INSERT INTO sessions VALUES ('old', '{}', 0);",
                )
                .expect("legacy schema");
        }
        let store = Store::open(&dir).expect("upgrades");
        assert_eq!(
            store.record("old").expect("record"),
            Some(StoredRecord {
                id: "old".to_string(),
                config: Some("{}".to_string()),
                stamp: None
            })
        );
        drop(store);
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
