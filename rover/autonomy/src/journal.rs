//! The rover's on-disk command journal: append-only, fsynced, survives restarts.
//!
//! File `journal.bin` in the state directory: a sequence of records, each
//!
//! ```text
//! u32 LE  length of the CBOR record
//! u32 LE  CRC-32 (IEEE) of the CBOR record
//! ...     CBOR of a [`Record`]
//! ```
//!
//! Every record is written and `fsync`ed before the rover answers the command it
//! concerns, so nothing the rover acknowledged is lost. A torn last record (a crash
//! mid-write) is detected by its length or CRC and cut off on open, with a warning.
//! Accepted commands are kept as their original envelope bytes, so replaying the
//! journal re-checks them exactly as they were first checked.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shared::protocol::MessageId;

/// Largest record accepted when reading, bytes.
const MAX_RECORD: usize = 64 * 1024 * 1024;

/// Errors of the journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("journal {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("journal {path}: record {index} does not decode: {detail}")]
    Corrupt {
        path: String,
        index: usize,
        detail: String,
    },
}

/// One journal record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "r", rename_all = "snake_case")]
pub enum Record {
    /// A command was accepted; `envelope` holds its bytes as received.
    Accepted {
        t: f64,
        #[serde(with = "serde_bytes")]
        envelope: Vec<u8>,
    },
    /// A command was rejected (kept for audit and to answer duplicates the same way).
    Rejected {
        t: f64,
        id: Option<MessageId>,
        seq: Option<u64>,
        code: String,
        reason: String,
    },
    /// An accepted command took effect in the control cycle.
    Applied { t: f64, id: MessageId },
    /// The rover's own downlink sequence numbers up to `next_seq` may have been used.
    SeqReserve { next_seq: u64 },
    /// The autonomy changed the accepted state by itself (a subgoal reached, a safe
    /// stop), so that a restarted rover resumes where it was.
    Autonomy { t: f64, change: AutonomyChange },
}

/// A state change the autonomy makes without a command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "c", rename_all = "snake_case")]
pub enum AutonomyChange {
    /// Subgoal `route_index` of the current route was reached.
    SubgoalReached { route_index: usize },
    /// The autonomy stopped itself (no safe trajectory for too long).
    SafeStopped { reason: String },
}

/// The open journal.
pub struct Journal {
    path: PathBuf,
    file: File,
    records: u64,
}

impl Journal {
    /// Opens (creating) the journal in `dir` and returns it with every intact record.
    pub fn open(dir: &Path) -> Result<(Journal, Vec<Record>), JournalError> {
        let path = dir.join("journal.bin");
        let io = |source| JournalError::Io {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let mut bytes = Vec::new();
        if path.exists() {
            File::open(&path)
                .and_then(|mut f| f.read_to_end(&mut bytes))
                .map_err(io)?;
        }
        let (records, good_len) = parse(&bytes, &path)?;
        if good_len < bytes.len() {
            tracing::warn!(
                "journal {}: cutting off a torn last record ({} bytes after offset {good_len})",
                path.display(),
                bytes.len() - good_len
            );
            let f = OpenOptions::new().write(true).open(&path).map_err(io)?;
            f.set_len(good_len as u64).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io)?;
        let n = records.len() as u64;
        Ok((
            Journal {
                path,
                file,
                records: n,
            },
            records,
        ))
    }

    /// Appends a record and syncs it to disk.
    pub fn append(&mut self, rec: &Record) -> Result<(), JournalError> {
        let io = |source| JournalError::Io {
            path: self.path.display().to_string(),
            source,
        };
        let mut body = Vec::new();
        ciborium::into_writer(rec, &mut body)
            .map_err(|e| io(std::io::Error::other(format!("encoding a record: {e}"))))?;
        let mut frame = Vec::with_capacity(body.len() + 8);
        frame.extend_from_slice(&(body.len() as u32).to_le_bytes());
        frame.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        frame.extend_from_slice(&body);
        self.file.write_all(&frame).map_err(io)?;
        self.file.sync_data().map_err(io)?;
        self.records += 1;
        Ok(())
    }

    pub fn records(&self) -> u64 {
        self.records
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn parse(bytes: &[u8], path: &Path) -> Result<(Vec<Record>, usize), JournalError> {
    let mut out = Vec::new();
    let mut off = 0usize;
    while off + 8 <= bytes.len() {
        let len = u32::from_le_bytes([bytes[off], bytes[off + 1], bytes[off + 2], bytes[off + 3]])
            as usize;
        let crc = u32::from_le_bytes([
            bytes[off + 4],
            bytes[off + 5],
            bytes[off + 6],
            bytes[off + 7],
        ]);
        if len > MAX_RECORD || off + 8 + len > bytes.len() {
            break; // torn tail
        }
        let body = &bytes[off + 8..off + 8 + len];
        if crc32fast::hash(body) != crc {
            if off + 8 + len == bytes.len() {
                break; // torn tail
            }
            return Err(JournalError::Corrupt {
                path: path.display().to_string(),
                index: out.len(),
                detail: "CRC mismatch in the middle of the journal".into(),
            });
        }
        let rec: Record = ciborium::from_reader(body).map_err(|e| JournalError::Corrupt {
            path: path.display().to_string(),
            index: out.len(),
            detail: e.to_string(),
        })?;
        out.push(rec);
        off += 8 + len;
    }
    Ok((out, off))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("rgd-journal-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn records_survive_reopen_and_torn_tail_is_cut() {
        let d = tmpdir("reopen");
        {
            let (mut j, recs) = Journal::open(&d).unwrap();
            assert!(recs.is_empty());
            j.append(&Record::Accepted {
                t: 1.0,
                envelope: vec![1, 2, 3],
            })
            .unwrap();
            j.append(&Record::SeqReserve { next_seq: 1000 }).unwrap();
        }
        // Simulate a crash in the middle of a third record.
        let p = d.join("journal.bin");
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(&[50, 0, 0, 0, 1, 2]).unwrap();
        drop(f);
        let (j, recs) = Journal::open(&d).unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(j.records(), 2);
        assert_eq!(
            recs[0],
            Record::Accepted {
                t: 1.0,
                envelope: vec![1, 2, 3]
            }
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}
