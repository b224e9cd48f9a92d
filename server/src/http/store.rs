//! Durable missions (design.md "Storage"): every mission's spec and the journal of its changes in one
//! SQLite file (WAL, `synchronous = FULL`), written by one thread.
//!
//! The journal is the source of truth: the [`Change`]s a mission's core applied, in the order it
//! applied them, except the ones that are derived or runtime-only (the filter's maps, which a replay
//! recomputes, and heartbeats). Replaying a journal through a fresh core, running the filter on
//! every step it closes, rebuilds the mission exactly: the same readings in the same order give the
//! same numbers. Agents' tokens are journaled as SHA-256 hashes only.
//!
//! Besides the journal the store keeps two tables for people and tools that read the file:
//! `measurements` (every accepted reading, by (mission, agent, sequence)) and `agents` (index, name,
//! token hash).
//!
//! Durability: [`Store::append`] returns a receiver that resolves once the entries are committed;
//! the HTTP handlers answer only then, so an acknowledged measurement survives a crash. Entries
//! queued while the writer commits go into its next transaction (group commit).

use std::path::{Path, PathBuf};
use std::sync::{Arc, mpsc};

use rusqlite::{Connection, params};
use tokio::sync::oneshot;

use crate::api::MissionSpec;
use crate::mission::lockstep::Change;
use crate::model::estimator::Assimilation;

/// A mission as stored: its spec and journal, for replay at start.
#[derive(Debug)]
pub struct StoredMission {
    pub id: u64,
    /// The spec, or why it could not be read (the mission is then skipped and reported).
    pub spec: Result<MissionSpec, UnreadableSpec>,
    pub journal: Vec<Entry>,
}

/// One journal entry as stored: its sequence number and its change, or why it could not be read
/// (a restore quarantines it).
#[derive(Debug)]
pub struct Entry {
    pub seq: i64,
    pub change: Result<Change, UnreadableEntry>,
}

/// A stored spec that does not read back as a [`MissionSpec`].
#[derive(Debug, thiserror::Error)]
#[error("its stored spec does not read: {source}")]
pub struct UnreadableSpec {
    pub source: serde_json::Error,
}

/// A journal row whose text does not read back as a [`Change`].
#[derive(Debug, thiserror::Error)]
#[error("journal entry {seq} does not read: {source}")]
pub struct UnreadableEntry {
    pub seq: i64,
    pub source: serde_json::Error,
}

/// What the writer thread is asked to do.
enum Job {
    Create {
        id: u64,
        spec: String,
    },
    Append {
        mission: u64,
        entries: Vec<Change>,
    },
    Delete {
        mission: u64,
    },
    Quarantine {
        mission: u64,
        seq: i64,
        reason: String,
    },
}

type Reply = oneshot::Sender<Result<(), StoreError>>;

/// A job queued for the writer, and who waits for its result (no one for a test's jobs).
struct Queued {
    job: Job,
    reply: Option<Reply>,
}

/// The store: a handle to its writer thread.
pub struct Store {
    tx: std::sync::Mutex<mpsc::Sender<Queued>>,
    path: PathBuf,
}

/// What went wrong in the store: opening it, or a write its writer thread was asked for (a
/// writer's error reaches 503 bodies and logs as "the store failed: …").
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite could not open the file, create the schema or read the missions back.
    #[error("database {path}: {source}")]
    Sqlite {
        path: String,
        source: rusqlite::Error,
    },
    /// The writer thread did not start. (The message names a mission 0 that has nothing to do
    /// with it; kept as it has always read.)
    #[error("database {path}: mission 0: cannot start the writer thread: {error}")]
    WriterThread { path: String, error: std::io::Error },
    /// The writer did not commit a job: rolled back alone, or with its whole transaction.
    #[error("database {path}: {source}")]
    Write { path: String, source: WriteError },
    /// A new mission's spec does not serialise (nothing was sent to the writer).
    #[error("mission {id}'s spec does not serialise: {source}")]
    SpecNotSerialisable { id: u64, source: serde_json::Error },
}

/// Why the writer did not commit one job.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// A statement of the job failed (the job is rolled back alone).
    #[error(transparent)]
    Sqlite(#[from] rusqlite::Error),
    /// The group's transaction did not begin or did not commit: every job in it fails with it.
    #[error(transparent)]
    Transaction(Arc<rusqlite::Error>),
    /// An append to a mission that is not in the database (deleted meanwhile).
    #[error("mission {0} is not in the database (deleted)")]
    MissionGone(u64),
    /// Reading the mission's next journal sequence number failed.
    #[error("mission {mission}: {source}")]
    NextSeq {
        mission: u64,
        source: rusqlite::Error,
    },
    /// A change, or a reading's values, does not serialise.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

const SCHEMA: &str = "
    PRAGMA journal_mode = WAL;
    PRAGMA synchronous = FULL;
    CREATE TABLE IF NOT EXISTS missions (
        id INTEGER PRIMARY KEY,
        spec TEXT NOT NULL,
        next_seq INTEGER NOT NULL DEFAULT 0
    );
    CREATE TABLE IF NOT EXISTS journal (
        mission INTEGER NOT NULL,
        seq INTEGER NOT NULL,
        change TEXT NOT NULL,
        PRIMARY KEY (mission, seq)
    ) WITHOUT ROWID;
    CREATE TABLE IF NOT EXISTS measurements (
        mission INTEGER NOT NULL,
        agent INTEGER NOT NULL,
        sequence INTEGER NOT NULL,
        time REAL NOT NULL,
        x REAL NOT NULL,
        y REAL NOT NULL,
        vals TEXT NOT NULL,
        PRIMARY KEY (mission, agent, sequence)
    ) WITHOUT ROWID;
    CREATE TABLE IF NOT EXISTS quarantine (
        mission INTEGER NOT NULL,
        seq INTEGER NOT NULL,
        change TEXT NOT NULL,
        reason TEXT NOT NULL,
        PRIMARY KEY (mission, seq)
    ) WITHOUT ROWID;
    CREATE TABLE IF NOT EXISTS agents (
        mission INTEGER NOT NULL,
        agent INTEGER NOT NULL,
        name TEXT,
        token_sha256 TEXT NOT NULL,
        PRIMARY KEY (mission, agent)
    ) WITHOUT ROWID;
";

fn sqlite(path: &Path) -> impl Fn(rusqlite::Error) -> StoreError + '_ {
    move |source| StoreError::Sqlite {
        path: path.display().to_string(),
        source,
    }
}

impl Store {
    /// Opens (or creates) the database at `path` and reads back every stored mission.
    pub fn open(path: &Path) -> Result<(Self, Vec<StoredMission>), StoreError> {
        let err = sqlite(path);
        let conn = Connection::open(path).map_err(&err)?;
        conn.execute_batch(SCHEMA).map_err(&err)?;
        let missions = load(&conn, path)?;
        let (tx, rx) = mpsc::channel();
        let writer_path = path.to_path_buf();
        std::thread::Builder::new()
            .name("clarity-store".into())
            .spawn(move || write_loop(conn, rx, &writer_path))
            .map_err(|error| StoreError::WriterThread {
                path: path.display().to_string(),
                error,
            })?;
        Ok((
            Self {
                tx: std::sync::Mutex::new(tx),
                path: path.to_path_buf(),
            },
            missions,
        ))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn send(&self, job: Job) -> oneshot::Receiver<Result<(), StoreError>> {
        let (reply, rx) = oneshot::channel();
        let tx = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        // A dead writer drops the reply: the receiver then reports the store as gone.
        let _ = tx.send(Queued {
            job,
            reply: Some(reply),
        });
        rx
    }

    /// Stores a new mission's spec.
    pub fn create(&self, id: u64, spec: &MissionSpec) -> oneshot::Receiver<Result<(), StoreError>> {
        match serde_json::to_string(spec) {
            Ok(spec) => self.send(Job::Create { id, spec }),
            Err(source) => failed(StoreError::SpecNotSerialisable { id, source }),
        }
    }

    /// Appends journal entries (in the order the core applied them; call under the core's lock).
    pub fn append(
        &self,
        mission: u64,
        entries: Vec<Change>,
    ) -> oneshot::Receiver<Result<(), StoreError>> {
        self.send(Job::Append { mission, entries })
    }

    /// Moves journal entry `seq` of `mission`, which a restore could not apply, to the
    /// `quarantine` table with the reason: later restores do not meet it again, and it is kept for
    /// whoever inspects the file.
    pub fn quarantine(
        &self,
        mission: u64,
        seq: i64,
        reason: String,
    ) -> oneshot::Receiver<Result<(), StoreError>> {
        self.send(Job::Quarantine {
            mission,
            seq,
            reason,
        })
    }

    /// Forgets a deleted mission.
    pub fn delete(&self, mission: u64) -> oneshot::Receiver<Result<(), StoreError>> {
        self.send(Job::Delete { mission })
    }
}

fn failed(error: StoreError) -> oneshot::Receiver<Result<(), StoreError>> {
    let (tx, rx) = oneshot::channel();
    let _ = tx.send(Err(error));
    rx
}

/// A stored spec. A spec stored before missions chose their assimilation has no `assimilation`:
/// it ran the white update (the only one then), so it is restored as `white`, and its replay gives
/// the maps it gave before, bit for bit. (A new request without the field gets `conservative`.)
/// Specs stored since always carry the field.
pub fn stored_spec(text: &str) -> Result<MissionSpec, serde_json::Error> {
    let mut value: serde_json::Value = serde_json::from_str(text)?;
    if let Some(fields) = value.as_object_mut() {
        fields
            .entry("assimilation")
            .or_insert_with(|| Assimilation::White.name().into());
    }
    serde_json::from_value(value)
}

fn load(conn: &Connection, path: &Path) -> Result<Vec<StoredMission>, StoreError> {
    let err = sqlite(path);
    let mut missions = Vec::new();
    let mut stmt = conn
        .prepare("SELECT id, spec FROM missions ORDER BY id")
        .map_err(&err)?;
    let rows = stmt
        .query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?)))
        .map_err(&err)?;
    let mut specs = Vec::new();
    for row in rows {
        specs.push(row.map_err(&err)?);
    }
    let mut entries = conn
        .prepare("SELECT seq, change FROM journal WHERE mission = ?1 ORDER BY seq")
        .map_err(&err)?;
    for (id, spec) in specs {
        let id = id as u64;
        let spec = stored_spec(&spec).map_err(|source| UnreadableSpec { source });
        let rows = entries
            .query_map(params![id as i64], |r| {
                Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?))
            })
            .map_err(&err)?;
        let mut journal = Vec::new();
        for row in rows {
            let (seq, text) = row.map_err(&err)?;
            journal.push(Entry {
                seq,
                change: serde_json::from_str(&text)
                    .map_err(|source| UnreadableEntry { seq, source }),
            });
        }
        missions.push(StoredMission { id, spec, journal });
    }
    Ok(missions)
}

fn write_loop(mut conn: Connection, rx: mpsc::Receiver<Queued>, path: &Path) {
    while let Ok(first) = rx.recv() {
        // Group commit: everything queued so far goes into one transaction.
        let mut jobs = vec![first];
        while let Ok(more) = rx.try_recv() {
            jobs.push(more);
        }
        let results = commit(&mut conn, &jobs);
        for (queued, result) in jobs.into_iter().zip(results) {
            if let Some(reply) = queued.reply {
                let _ = reply.send(result.map_err(|source| StoreError::Write {
                    path: path.display().to_string(),
                    source,
                }));
            }
        }
    }
}

/// Commits `jobs` in one transaction, each in a savepoint of its own: a job that fails (an append
/// to a mission deleted meanwhile) is rolled back alone and only its sender hears of it; the
/// others are committed as if it had never been queued. One result per job, in order; all fail
/// only when the transaction itself does (the disk).
fn commit(conn: &mut Connection, jobs: &[Queued]) -> Vec<Result<(), WriteError>> {
    let all = |e: rusqlite::Error| {
        let e = Arc::new(e);
        jobs.iter()
            .map(|_| Err(WriteError::Transaction(e.clone())))
            .collect()
    };
    let mut tx = match conn.transaction() {
        Ok(tx) => tx,
        Err(e) => return all(e),
    };
    let mut results = Vec::with_capacity(jobs.len());
    for queued in jobs {
        let result = match tx.savepoint() {
            Ok(sp) => match run_job(&sp, &queued.job) {
                Ok(()) => sp.commit().map_err(WriteError::from),
                // Dropping the savepoint rolls the job back.
                Err(e) => Err(e),
            },
            Err(e) => Err(e.into()),
        };
        results.push(result);
    }
    match tx.commit() {
        Ok(()) => results,
        Err(e) => all(e),
    }
}

/// One job's statements.
fn run_job(tx: &Connection, job: &Job) -> Result<(), WriteError> {
    match job {
        Job::Create { id, spec } => {
            tx.execute(
                "INSERT INTO missions (id, spec, next_seq) VALUES (?1, ?2, 0)",
                params![*id as i64, spec],
            )?;
        }
        Job::Append { mission, entries } => {
            let m = *mission as i64;
            let mut seq: i64 = tx
                .query_row(
                    "SELECT next_seq FROM missions WHERE id = ?1",
                    params![m],
                    |r| r.get(0),
                )
                .map_err(|e| match e {
                    rusqlite::Error::QueryReturnedNoRows => WriteError::MissionGone(*mission),
                    source => WriteError::NextSeq {
                        mission: *mission,
                        source,
                    },
                })?;
            for change in entries {
                let text = serde_json::to_string(change)?;
                tx.execute(
                    "INSERT INTO journal (mission, seq, change) VALUES (?1, ?2, ?3)",
                    params![m, seq, text],
                )?;
                seq += 1;
                side_tables(tx, m, change)?;
            }
            tx.execute(
                "UPDATE missions SET next_seq = ?2 WHERE id = ?1",
                params![m, seq],
            )?;
        }
        Job::Quarantine {
            mission,
            seq,
            reason,
        } => {
            let m = *mission as i64;
            tx.execute(
                "INSERT OR REPLACE INTO quarantine (mission, seq, change, reason)
                 SELECT mission, seq, change, ?3 FROM journal WHERE mission = ?1 AND seq = ?2",
                params![m, seq, reason],
            )?;
            tx.execute(
                "DELETE FROM journal WHERE mission = ?1 AND seq = ?2",
                params![m, seq],
            )?;
        }
        Job::Delete { mission } => {
            let m = *mission as i64;
            for table in ["journal", "measurements", "agents", "quarantine"] {
                tx.execute(
                    &format!("DELETE FROM {table} WHERE mission = ?1"),
                    params![m],
                )?;
            }
            tx.execute("DELETE FROM missions WHERE id = ?1", params![m])?;
        }
    }
    Ok(())
}

/// The readable copies of readings and agents.
fn side_tables(tx: &Connection, m: i64, change: &Change) -> Result<(), WriteError> {
    match change {
        Change::Readings { readings, .. } => {
            for r in readings {
                let vals = serde_json::to_string(&r.values)?;
                tx.execute(
                    "INSERT OR IGNORE INTO measurements (mission, agent, sequence, time, x, y, vals)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                    params![
                        m,
                        r.agent as i64,
                        r.sequence as i64,
                        r.time,
                        r.position[0],
                        r.position[1],
                        vals
                    ],
                )?;
            }
        }
        Change::RegisterAgent { name, token_hash } => {
            let agent: i64 = tx.query_row(
                "SELECT COUNT(*) FROM agents WHERE mission = ?1",
                params![m],
                |r| r.get(0),
            )?;
            tx.execute(
                "INSERT INTO agents (mission, agent, name, token_sha256) VALUES (?1, ?2, ?3, ?4)",
                params![m, agent, name, token_hash],
            )?;
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::tests_support::example_spec;

    #[test]
    fn a_spec_stored_before_the_assimilation_existed_is_restored_as_white() {
        let mut old = serde_json::to_value(example_spec()).unwrap();
        old.as_object_mut().unwrap().remove("assimilation");
        let text = old.to_string();
        assert_eq!(
            stored_spec(&text).unwrap().assimilation,
            Assimilation::White
        );
        // The same JSON as a new request is the default.
        let fresh: MissionSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(fresh.assimilation, Assimilation::Conservative);
        // A stored spec that names it keeps it.
        for a in Assimilation::ALL {
            let mut spec = example_spec();
            spec.assimilation = a;
            let text = serde_json::to_string(&spec).unwrap();
            assert_eq!(stored_spec(&text).unwrap().assimilation, a);
        }
    }

    /// In one group commit, an append to a mission deleted just before fails alone; the other missions' jobs around it are committed.
    #[test]
    fn one_missions_failure_in_a_group_commit_touches_no_other_mission() {
        let dir = std::env::temp_dir().join(format!(
            "clarity-store-test-{}-{}",
            std::process::id(),
            line!()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("db.sqlite");
        let _ = std::fs::remove_file(&path);
        let mut conn = Connection::open(&path).unwrap();
        conn.execute_batch(SCHEMA).unwrap();
        let spec = serde_json::to_string(&example_spec()).unwrap();
        let append = |mission| Job::Append {
            mission,
            entries: vec![Change::Pause, Change::Resume],
        };
        let jobs: Vec<Queued> = vec![
            Job::Create {
                id: 1,
                spec: spec.clone(),
            },
            Job::Create { id: 2, spec },
            append(1),
            Job::Delete { mission: 2 },
            append(2),
            append(1),
        ]
        .into_iter()
        .map(|job| Queued { job, reply: None })
        .collect();
        let results = commit(&mut conn, &jobs);
        assert!(results[..4].iter().all(Result::is_ok), "{results:?}");
        assert!(
            matches!(results[4], Err(WriteError::MissionGone(2))),
            "{results:?}"
        );
        assert!(results[5].is_ok(), "{results:?}");
        drop(conn);
        let (_store, missions) = Store::open(&path).unwrap();
        assert_eq!(missions.len(), 1);
        assert_eq!(missions[0].id, 1);
        let seqs: Vec<i64> = missions[0].journal.iter().map(|e| e.seq).collect();
        assert_eq!(seqs, vec![0, 1, 2, 3]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn missions_are_stored_with_their_assimilation_and_restored_with_it() {
        let dir = std::env::temp_dir().join(format!(
            "clarity-store-test-{}-{}",
            std::process::id(),
            line!()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("db.sqlite");
        let _ = std::fs::remove_file(&path);
        {
            let (store, missions) = Store::open(&path).unwrap();
            assert!(missions.is_empty());
            let mut spec = example_spec();
            spec.assimilation = Assimilation::Exact;
            store.create(1, &spec).blocking_recv().unwrap().unwrap();
            // A mission stored by an older server: its spec has no `assimilation`.
            let mut old = serde_json::to_value(example_spec()).unwrap();
            old.as_object_mut().unwrap().remove("assimilation");
            store
                .send(Job::Create {
                    id: 2,
                    spec: old.to_string(),
                })
                .blocking_recv()
                .unwrap()
                .unwrap();
        }
        let (_store, missions) = Store::open(&path).unwrap();
        let got: Vec<(u64, Assimilation)> = missions
            .iter()
            .map(|m| (m.id, m.spec.as_ref().unwrap().assimilation))
            .collect();
        assert_eq!(
            got,
            vec![(1, Assimilation::Exact), (2, Assimilation::White)]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
