//! The rover's on-disk command journal: append-only, fsynced, survives restarts and
//! damage.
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
//! concerns (and before it acknowledges the bundle to the link), so nothing the rover
//! acknowledged is lost. Accepted commands are kept as their original envelope bytes, so
//! replaying the journal re-checks them exactly as they were first checked.
//!
//! Beside it, `journal.head` (CBOR, replaced atomically after every append) holds the
//! journal's length, its record count, the highest downlink sequence number reserved
//! and the highest command sequence number accepted. It is what tells a torn last record
//! (a crash mid-write: the file is longer than the head says, and the extra bytes are
//! one incomplete frame) from damage (a cut file, shorter than the head says; a flipped
//! byte or a bad frame in the middle):
//!
//! - a torn last record is cut off, with a warning ([`Damage::torn`]);
//! - damage is salvaged: every intact frame is kept (the reader resynchronises on the
//!   next frame whose length and CRC check out), the damaged file is kept beside as
//!   `journal.damaged-<n>.bin`, a fresh journal is written from what was salvaged, and
//!   [`Damage`] says what was lost. The command gate then keeps every sequence number
//!   the head names as used (no downlink number is reused, no lost command is applied a
//!   second time) and the rover comes up safe-stopped until the ground resumes it.
//!
//! The journal is compacted ([`Journal::rewrite`]) when the gate replaces its records
//! by a snapshot, so it stays bounded on long missions.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shared::protocol::{Envelope, MessageId};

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
    /// The gate's whole state, replacing every record before it (compaction): `state` is
    /// the gate's snapshot as CBOR (`commanding::Snapshot`); the journal itself keeps
    /// only its sequence marks.
    Snapshot {
        seq_floor: u64,
        command_seq: u64,
        #[serde(with = "serde_bytes")]
        state: Vec<u8>,
    },
    /// The journal was found damaged and salvaged at start-up.
    Recovered { detail: String },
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

/// The head file: what the journal held after its last complete append.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Head {
    /// Length of `journal.bin`, bytes.
    pub bytes: u64,
    pub records: u64,
    /// Highest downlink sequence number reserved (numbers below may have been used).
    pub seq_floor: u64,
    /// Highest sequence number of an accepted command.
    pub command_seq: u64,
}

/// What was wrong with the journal at start-up.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    /// Only an incomplete last record (a crash mid-write): nothing acknowledged is lost.
    pub torn: bool,
    /// Bytes that could not be read back as records.
    pub lost_bytes: u64,
    /// Intact records salvaged.
    pub salvaged: u64,
    /// What the head said the journal held (when there was a head).
    pub head: Option<Head>,
    /// Where the damaged file was kept.
    pub kept_as: Option<PathBuf>,
    /// For the operator.
    pub detail: String,
}

/// The open journal.
pub struct Journal {
    path: PathBuf,
    head_path: PathBuf,
    file: File,
    head: Head,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// What a record adds to the head's sequence marks.
fn mark(head: &mut Head, rec: &Record) {
    match rec {
        Record::SeqReserve { next_seq } => head.seq_floor = head.seq_floor.max(*next_seq),
        Record::Accepted { envelope, .. } => {
            if let Ok(env) = Envelope::decode_unverified(envelope) {
                head.command_seq = head.command_seq.max(env.seq);
            }
        }
        Record::Snapshot {
            seq_floor,
            command_seq,
            ..
        } => {
            head.seq_floor = head.seq_floor.max(*seq_floor);
            head.command_seq = head.command_seq.max(*command_seq);
        }
        _ => {}
    }
}

impl Journal {
    /// Opens (creating) the journal in `dir` and returns it with every intact record and
    /// what was wrong with it, if anything (see the module docs).
    pub fn open(dir: &Path) -> Result<(Journal, Vec<Record>, Option<Damage>), JournalError> {
        let path = dir.join("journal.bin");
        let head_path = dir.join("journal.head");
        let io = io_err(&path);
        std::fs::create_dir_all(dir).map_err(&io)?;
        let mut bytes = Vec::new();
        if path.exists() {
            File::open(&path)
                .and_then(|mut f| f.read_to_end(&mut bytes))
                .map_err(&io)?;
        }
        let head: Option<Head> = std::fs::read(&head_path)
            .ok()
            .and_then(|b| ciborium::from_reader(b.as_slice()).ok());
        let scan = scan(&bytes);
        let mut marks = Head::default();
        for r in &scan.records {
            mark(&mut marks, r);
        }
        let cut = head.is_some_and(|h| (scan.clean_len as u64) < h.bytes);
        let damaged = scan.skipped > 0 || cut;
        let mut damage = None;
        if damaged {
            // Keep the damaged file, write a fresh one from what was salvaged.
            let mut n = 0;
            let kept = loop {
                let p = dir.join(format!("journal.damaged-{n}.bin"));
                if !p.exists() {
                    break p;
                }
                n += 1;
            };
            std::fs::rename(&path, &kept).map_err(&io)?;
            let lost = bytes.len() as u64 - scan.intact_bytes;
            let detail = format!(
                "journal {} was damaged: {} of {} bytes unreadable{}; {} intact records salvaged; the damaged file is kept as {}",
                path.display(),
                lost,
                bytes.len(),
                match head {
                    Some(h) if cut => format!(
                        " (it ends at {} bytes where its head says {}: it was cut, {} of its {} records are lost)",
                        scan.clean_len,
                        h.bytes,
                        h.records.saturating_sub(scan.records.len() as u64),
                        h.records
                    ),
                    _ => String::new(),
                },
                scan.records.len(),
                kept.display()
            );
            tracing::error!("{detail}");
            damage = Some(Damage {
                torn: false,
                lost_bytes: lost,
                salvaged: scan.records.len() as u64,
                head,
                kept_as: Some(kept),
                detail,
            });
        } else if scan.clean_len < bytes.len() {
            let detail = format!(
                "journal {}: cut off a torn last record ({} bytes after offset {}; a crash mid-write)",
                path.display(),
                bytes.len() - scan.clean_len,
                scan.clean_len
            );
            tracing::warn!("{detail}");
            let f = OpenOptions::new().write(true).open(&path).map_err(&io)?;
            f.set_len(scan.clean_len as u64).map_err(&io)?;
            f.sync_all().map_err(&io)?;
            damage = Some(Damage {
                torn: true,
                lost_bytes: (bytes.len() - scan.clean_len) as u64,
                salvaged: scan.records.len() as u64,
                head,
                kept_as: None,
                detail,
            });
        }
        // The head's marks survive damage to the journal.
        if let Some(h) = head {
            marks.seq_floor = marks.seq_floor.max(h.seq_floor);
            marks.command_seq = marks.command_seq.max(h.command_seq);
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(&io)?;
        let mut j = Journal {
            path: path.clone(),
            head_path,
            file,
            head: Head {
                bytes: 0,
                records: 0,
                ..marks
            },
        };
        if damaged {
            // A fresh journal: the salvaged records, then what happened.
            let mut records = scan.records;
            if let Some(d) = &damage {
                records.push(Record::Recovered {
                    detail: d.detail.clone(),
                });
            }
            j.rewrite(&records)?;
            return Ok((j, records, damage));
        }
        j.head.bytes = scan.clean_len as u64;
        j.head.records = scan.records.len() as u64;
        j.write_head()?;
        Ok((j, scan.records, damage))
    }

    fn write_head(&mut self) -> Result<(), JournalError> {
        let head_path = self.head_path.clone();
        let io = io_err(&head_path);
        let mut b = Vec::new();
        ciborium::into_writer(&self.head, &mut b)
            .map_err(|e| io(std::io::Error::other(e.to_string())))?;
        let tmp = self.head_path.with_extension("head.tmp");
        let mut f = File::create(&tmp).map_err(&io)?;
        f.write_all(&b).map_err(&io)?;
        f.sync_data().map_err(&io)?;
        std::fs::rename(&tmp, &self.head_path).map_err(&io)?;
        Ok(())
    }

    /// Appends a record and syncs it to disk. On an error nothing may be assumed written:
    /// the caller must not act on the record (not answer, not acknowledge).
    pub fn append(&mut self, rec: &Record) -> Result<(), JournalError> {
        let path = self.path.clone();
        let io = io_err(&path);
        let frame = frame(rec).map_err(&io)?;
        if let Err(e) = self
            .file
            .write_all(&frame)
            .and_then(|()| self.file.sync_data())
        {
            // Leave no partial frame behind (it would read as damage); if even that
            // fails, the next start cuts it as a torn last record.
            let _ = self.file.set_len(self.head.bytes);
            return Err(io(e));
        }
        self.head.bytes += frame.len() as u64;
        self.head.records += 1;
        mark(&mut self.head, rec);
        // The record is durable: that is what counts. A head that cannot be replaced (a
        // full disk) is only behind, which the next open reads as a clean journal
        // longer than its head; the next append that can write it catches it up.
        if let Err(e) = self.write_head() {
            tracing::warn!("journal head not updated (the record itself is written): {e}");
        }
        Ok(())
    }

    /// Replaces the whole journal by `records` (compaction, or a fresh journal after
    /// damage): written beside, synced, then renamed over the old one.
    pub fn rewrite(&mut self, records: &[Record]) -> Result<(), JournalError> {
        let path = self.path.clone();
        let io = io_err(&path);
        let tmp = self.path.with_extension("bin.tmp");
        let mut bytes = Vec::new();
        for r in records {
            bytes.extend(frame(r).map_err(&io)?);
        }
        {
            let mut f = File::create(&tmp).map_err(&io)?;
            f.write_all(&bytes).map_err(&io)?;
            f.sync_all().map_err(&io)?;
        }
        // The head first: a crash before the rename leaves the old, longer journal,
        // which reads clean against the shorter head; after it, the two agree.
        self.head.bytes = bytes.len() as u64;
        self.head.records = records.len() as u64;
        for r in records {
            mark(&mut self.head, r);
        }
        self.write_head()?;
        std::fs::rename(&tmp, &self.path).map_err(&io)?;
        if let Some(dir) = self.path.parent()
            && let Ok(d) = File::open(dir)
        {
            let _ = d.sync_all();
        }
        self.file = OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(&io)?;
        Ok(())
    }

    pub fn records(&self) -> u64 {
        self.head.records
    }

    /// Length of the journal file, bytes.
    pub fn bytes(&self) -> u64 {
        self.head.bytes
    }

    /// The sequence marks that survive damage (see the module docs).
    pub fn head(&self) -> Head {
        self.head
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn frame(rec: &Record) -> Result<Vec<u8>, std::io::Error> {
    shared::framing::frame(rec)
}

fn scan(bytes: &[u8]) -> shared::framing::Scan<Record> {
    shared::framing::scan(bytes, MAX_RECORD)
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

    fn accepted(i: u8) -> Record {
        Record::Accepted {
            t: i as f64,
            envelope: vec![i; 40],
        }
    }

    #[test]
    fn records_survive_reopen_and_torn_tail_is_cut() {
        let d = tmpdir("reopen");
        {
            let (mut j, recs, damage) = Journal::open(&d).unwrap();
            assert!(recs.is_empty() && damage.is_none());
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
        let (j, recs, damage) = Journal::open(&d).unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(j.records(), 2);
        assert!(damage.unwrap().torn);
        assert_eq!(
            recs[0],
            Record::Accepted {
                t: 1.0,
                envelope: vec![1, 2, 3]
            }
        );
        assert_eq!(j.head().seq_floor, 1000);
        let _ = std::fs::remove_dir_all(&d);
    }

    /// A journal cut in the middle of the file used to be taken for a torn last record:
    /// the rover started silently with half its records. The head tells them apart.
    #[test]
    fn a_cut_journal_is_damage_not_a_torn_record() {
        let d = tmpdir("cut");
        {
            let (mut j, _, _) = Journal::open(&d).unwrap();
            for i in 0..20 {
                j.append(&accepted(i)).unwrap();
            }
            j.append(&Record::SeqReserve { next_seq: 5000 }).unwrap();
            for i in 20..40 {
                j.append(&accepted(i)).unwrap();
            }
        }
        let p = d.join("journal.bin");
        let len = std::fs::metadata(&p).unwrap().len();
        let f = OpenOptions::new().write(true).open(&p).unwrap();
        f.set_len(len / 2 + 3).unwrap();
        drop(f);
        let (j, recs, damage) = Journal::open(&d).unwrap();
        let damage = damage.unwrap();
        assert!(!damage.torn, "{damage:?}");
        assert!(damage.detail.contains("cut"), "{}", damage.detail);
        assert!(damage.kept_as.as_ref().unwrap().exists());
        // The marks survive: no downlink number below 5000 is handed out again.
        assert_eq!(j.head().seq_floor, 5000);
        assert!(recs.len() < 41);
        assert!(matches!(recs.last(), Some(Record::Recovered { .. })));
        // The fresh journal reopens clean.
        drop(j);
        let (_, again, damage) = Journal::open(&d).unwrap();
        assert!(damage.is_none());
        assert_eq!(again.len(), recs.len());
        let _ = std::fs::remove_dir_all(&d);
    }

    /// A flipped byte in the middle used to make the rover refuse to start, with no way
    /// on: now the intact records on both sides are salvaged.
    #[test]
    fn a_flipped_byte_loses_one_record_only() {
        let d = tmpdir("flip");
        {
            let (mut j, _, _) = Journal::open(&d).unwrap();
            for i in 0..10 {
                j.append(&accepted(i)).unwrap();
            }
        }
        let p = d.join("journal.bin");
        let mut b = std::fs::read(&p).unwrap();
        let frame_len = b.len() / 10;
        b[frame_len * 4 + 20] ^= 0x01;
        std::fs::write(&p, &b).unwrap();
        let (_, recs, damage) = Journal::open(&d).unwrap();
        let damage = damage.unwrap();
        assert!(!damage.torn);
        assert_eq!(damage.salvaged, 9, "{damage:?}");
        assert_eq!(recs.len(), 10, "9 salvaged + the recovery record");
        assert_eq!(recs[4], accepted(5));
        // A short frame with a bad CRC in the middle: the same.
        let (mut j, _, _) = Journal::open(&d).unwrap();
        drop(j.rewrite(&[accepted(1), accepted(2)]));
        let mut b = std::fs::read(&p).unwrap();
        let mut junk = vec![3u8, 0, 0, 0, 9, 9, 9, 9, 1, 2, 3];
        let second = b.len() / 2;
        junk.extend(b.split_off(second));
        b.extend(junk);
        std::fs::write(&p, &b).unwrap();
        drop(j);
        let (_, recs, damage) = Journal::open(&d).unwrap();
        assert!(damage.is_some_and(|d| !d.torn));
        assert_eq!(&recs[..2], &[accepted(1), accepted(2)]);
        let _ = std::fs::remove_dir_all(&d);
    }
}
