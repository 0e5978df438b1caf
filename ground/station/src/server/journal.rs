//! The ground command server's journal: the uplink sequence, every request, every
//! decision and every command radiated, so that a restarted server continues the
//! sequence, keeps the queue and its history, and tracks what it sent before.
//!
//! File `server.bin` in the server's state directory, frames of `shared::framing`
//! (length, CRC-32, CBOR of an [`Entry`]), the format of the rover's and the link's
//! journals. `Seq`, `Submitted`, `Decided` and `Sent` are `fsync`ed before the server
//! answers or radiates (write-ahead: a command is in the journal before it is on the
//! uplink, so a crash cannot lose one that the rover may apply); `Stage` (a command's
//! stages as heard) is written without a sync: a lost one is heard again, or the
//! command shows its last journaled stage. A torn last frame is cut off; a damaged one
//! elsewhere is skipped and counted.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shared::protocol::Command;

use crate::station::CommandRecord;

/// Largest frame read back, bytes (a command is at most one envelope).
const MAX_FRAME: usize = 2 * shared::protocol::MAX_ENVELOPE_BYTES + 4096;

/// One journal entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "e", rename_all = "snake_case")]
pub enum Entry {
    /// The server started (mission time, Unix ms).
    Start { t: f64, wall_ms: i64 },
    /// Uplink sequence numbers below `next_seq` may have been used.
    Seq { next_seq: u64 },
    /// A request was queued.
    Submitted {
        id: u64,
        token: String,
        operator: String,
        t: f64,
        command: Command,
        life_s: f64,
        hazard: Option<String>,
    },
    /// A second operator approved (or an operator cancelled) request `id`.
    Decided {
        id: u64,
        operator: String,
        t: f64,
        approved: bool,
    },
    /// Request `id` was signed as uplink command `seq`; `bytes` is the envelope radiated.
    Sent {
        id: u64,
        seq: u64,
        t: f64,
        life_s: f64,
        #[serde(with = "serde_bytes")]
        bytes: Vec<u8>,
    },
    /// The stages of request `id`'s command as heard so far.
    Stage { id: u64, record: Box<CommandRecord> },
    /// `operator` took the uplink authority for this site at `t`; the sequence went on
    /// at `next_seq`.
    Takeover {
        operator: String,
        t: f64,
        next_seq: u64,
    },
}

/// What opening the journal found.
#[derive(Debug, Default)]
pub struct Opened {
    pub entries: Vec<Entry>,
    /// Damaged stretches skipped.
    pub damaged: usize,
    /// Bytes of a torn last frame, cut off.
    pub torn_bytes: usize,
}

/// The journal file, open for appending.
pub struct Journal {
    path: PathBuf,
    file: File,
    bytes: u64,
}

fn io(path: &Path, e: std::io::Error) -> anyhow::Error {
    anyhow::anyhow!("server journal {}: {e}", path.display())
}

impl Journal {
    /// The state directory the journal is in.
    pub fn dir(&self) -> &Path {
        self.path.parent().unwrap_or(Path::new("."))
    }

    /// Opens (or creates) `dir/server.bin` and reads it back.
    pub fn open(dir: &Path) -> anyhow::Result<(Journal, Opened)> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let path = dir.join("server.bin");
        let mut b = Vec::new();
        if path.exists() {
            File::open(&path)
                .and_then(|mut f| f.read_to_end(&mut b))
                .map_err(|e| io(&path, e))?;
        }
        let scan = shared::framing::scan::<Entry>(&b, MAX_FRAME);
        let mut keep = b.len();
        if scan.tail_bytes > 0 {
            // A torn last frame (a crash mid-write): cut it off, so that appends follow
            // the last intact frame.
            keep = b.len() - scan.tail_bytes;
            let f = OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(|e| io(&path, e))?;
            f.set_len(keep as u64).map_err(|e| io(&path, e))?;
            f.sync_all().map_err(|e| io(&path, e))?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| io(&path, e))?;
        Ok((
            Journal {
                path,
                file,
                bytes: keep as u64,
            },
            Opened {
                entries: scan.records,
                damaged: scan.skipped,
                torn_bytes: scan.tail_bytes,
            },
        ))
    }

    /// Appends `e`; with `sync`, waits until it is on disk.
    pub fn append(&mut self, e: &Entry, sync: bool) -> anyhow::Result<()> {
        let f = shared::framing::frame(e).map_err(|x| io(&self.path, x))?;
        self.file.write_all(&f).map_err(|x| io(&self.path, x))?;
        if sync {
            self.file.sync_data().map_err(|x| io(&self.path, x))?;
        }
        self.bytes += f.len() as u64;
        Ok(())
    }

    /// Bytes in the journal.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn entries_survive_a_reopen_and_a_torn_tail_is_cut_off() {
        let dir = std::env::temp_dir().join(format!("server-journal-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (mut j, o) = Journal::open(&dir).unwrap();
        assert!(o.entries.is_empty());
        j.append(&Entry::Seq { next_seq: 7 }, true).unwrap();
        j.append(
            &Entry::Decided {
                id: 1,
                operator: "bob".into(),
                t: 3.0,
                approved: true,
            },
            true,
        )
        .unwrap();
        drop(j);
        // a crash mid-write: half a frame at the end
        let mut f = OpenOptions::new()
            .append(true)
            .open(dir.join("server.bin"))
            .unwrap();
        f.write_all(&[40, 0, 0, 0, 1, 2]).unwrap();
        drop(f);
        let (mut j, o) = Journal::open(&dir).unwrap();
        assert_eq!(o.entries.len(), 2);
        assert_eq!(o.torn_bytes, 6);
        assert_eq!(o.entries[0], Entry::Seq { next_seq: 7 });
        j.append(&Entry::Seq { next_seq: 8 }, true).unwrap();
        drop(j);
        let (_, o) = Journal::open(&dir).unwrap();
        assert_eq!(o.entries.len(), 3);
        assert_eq!((o.torn_bytes, o.damaged), (0, 0));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
