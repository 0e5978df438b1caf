//! The link's custody journal: what the link accepted, so that a restarted link loses
//! nothing it took custody of and reports the expiry of what expired while it was down.
//!
//! File `custody.bin` in the link's state directory: frames of
//!
//! ```text
//! u32 LE  length of the CBOR record
//! u32 LE  CRC-32 (IEEE) of the CBOR record
//! ...     CBOR of an [`Entry`]
//! ```
//!
//! - `accepted` (the bundle's bytes) is written and `fsync`ed **before** the sender is
//!   told `custody_accepted`: a sender stops offering at that report, so from then on
//!   the journal is the bundle's only copy on the ground side of the link;
//! - `delivered` (first delivery) and `finished` (how custody ended) are written without
//!   a sync: if they are lost in a crash, the restarted link sends the bundle again (the
//!   receiver deduplicates it) or reports its end again;
//! - a torn last frame (a crash mid-write) is cut off; a damaged frame elsewhere is
//!   skipped (the reader resynchronises on the next intact frame) and counted;
//! - the journal is rewritten with only what is still in custody or remembered
//!   ([`CustodyJournal::compact`]) when it has grown to [`COMPACT_FACTOR`] times that
//!   and at least [`COMPACT_MIN_BYTES`], so it stays bounded by the queue's capacity.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shared::link::{Direction, FINISHED_GRACE_S, LinkModel, Offer};
use shared::protocol::{BundleEvent, MessageId, Priority};

/// Compaction once the file is this many times the live records' size...
pub const COMPACT_FACTOR: u64 = 4;
/// ...and at least this large, bytes.
pub const COMPACT_MIN_BYTES: u64 = 16 * 1024 * 1024;
/// Mission seconds between sweeps of the finished bundles.
pub const FORGET_PERIOD_S: f64 = 60.0;
/// Largest frame read back, bytes (a bundle is at most 4 MiB).
const MAX_FRAME: usize = 8 * 1024 * 1024;

/// One journal entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "e", rename_all = "snake_case")]
pub enum Entry {
    Accepted {
        dir: u8,
        accepted_at: f64,
        priority: u8,
        created: f64,
        expires_at: f64,
        #[serde(with = "serde_bytes")]
        bytes: Vec<u8>,
    },
    Delivered {
        dir: u8,
        id: MessageId,
    },
    Finished {
        dir: u8,
        id: MessageId,
        event: BundleEvent,
        expires_at: f64,
    },
}

fn dir_of(d: u8) -> Direction {
    if d == 0 {
        Direction::Uplink
    } else {
        Direction::Downlink
    }
}

struct Live {
    entry: Entry,
    delivered: bool,
    size: u64,
}

/// The open journal and what it holds.
pub struct CustodyJournal {
    path: PathBuf,
    file: File,
    bytes: u64,
    live: HashMap<(u8, MessageId), Live>,
    finished: HashMap<(u8, MessageId), (BundleEvent, f64)>,
    live_bytes: u64,
    next_forget: f64,
}

/// What was found on opening.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Restored {
    /// Bundles back in custody.
    pub bundles: usize,
    /// Of which were delivered at least once before the restart.
    pub delivered: usize,
    /// Finished bundles remembered (to answer repeated offers).
    pub finished: usize,
    /// Damaged stretches skipped and bytes of a torn tail cut off.
    pub damaged: usize,
    pub torn_bytes: usize,
}

fn frame(e: &Entry) -> std::io::Result<Vec<u8>> {
    shared::framing::frame(e)
}

fn ctx(path: &Path, e: std::io::Error) -> anyhow::Error {
    anyhow::anyhow!("custody journal {}: {e}", path.display())
}

impl CustodyJournal {
    /// Opens (creating) the journal in `dir` and puts every bundle it holds back into
    /// `model`'s custody (see the module docs).
    pub fn open(dir: &Path, model: &mut LinkModel) -> anyhow::Result<(Self, Restored)> {
        std::fs::create_dir_all(dir).map_err(|e| ctx(dir, e))?;
        let path = dir.join("custody.bin");
        let mut b = Vec::new();
        if path.exists() {
            File::open(&path)
                .and_then(|mut f| f.read_to_end(&mut b))
                .map_err(|e| ctx(&path, e))?;
        }
        let mut restored = Restored::default();
        let mut j = CustodyJournal {
            path: path.clone(),
            file: OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(|e| ctx(&path, e))?,
            bytes: 0,
            live: HashMap::new(),
            finished: HashMap::new(),
            live_bytes: 0,
            next_forget: f64::NEG_INFINITY,
        };
        let scan = shared::framing::scan::<Entry>(&b, MAX_FRAME);
        restored.damaged = scan.skipped;
        restored.torn_bytes = scan.tail_bytes;
        for e in scan.records {
            let size = frame(&e).map(|f| f.len() as u64).unwrap_or(0);
            j.absorb(e, size);
        }
        for ((d, id), l) in &j.live {
            if let Entry::Accepted {
                accepted_at,
                priority,
                created,
                expires_at,
                bytes,
                ..
            } = &l.entry
            {
                let Ok(priority) = Priority::try_from(*priority) else {
                    continue;
                };
                model.readmit(
                    dir_of(*d),
                    Offer {
                        id: *id,
                        priority,
                        created: *created,
                        expires_at: *expires_at,
                        bytes: bytes.clone(),
                    },
                    *accepted_at,
                    l.delivered,
                );
                restored.bundles += 1;
                restored.delivered += usize::from(l.delivered);
            }
        }
        for ((d, id), (ev, exp)) in &j.finished {
            model.remember_finished(dir_of(*d), *id, ev.clone(), *exp);
        }
        restored.finished = j.finished.len();
        // Start from a clean file holding exactly what was restored.
        j.compact()?;
        Ok((j, restored))
    }

    fn absorb(&mut self, e: Entry, size: u64) {
        match &e {
            Entry::Accepted { dir, bytes, .. } => {
                let Ok(env) = shared::protocol::RoutingHeader::read(bytes) else {
                    return;
                };
                self.live_bytes += size;
                self.live.insert(
                    (*dir, env.id),
                    Live {
                        entry: e,
                        delivered: false,
                        size,
                    },
                );
            }
            Entry::Delivered { dir, id } => {
                if let Some(l) = self.live.get_mut(&(*dir, *id)) {
                    l.delivered = true;
                }
            }
            Entry::Finished {
                dir,
                id,
                event,
                expires_at,
            } => {
                if let Some(l) = self.live.remove(&(*dir, *id)) {
                    self.live_bytes -= l.size;
                }
                self.finished
                    .insert((*dir, *id), (event.clone(), *expires_at));
            }
        }
    }

    fn write(&mut self, e: &Entry, sync: bool) -> anyhow::Result<()> {
        let f = frame(e).map_err(|x| ctx(&self.path, x))?;
        self.file.write_all(&f).map_err(|x| ctx(&self.path, x))?;
        if sync {
            self.file.sync_data().map_err(|x| ctx(&self.path, x))?;
        }
        self.bytes += f.len() as u64;
        self.absorb(e.clone(), f.len() as u64);
        Ok(())
    }

    /// Journals bundles just accepted, with one sync for all of them. Only after this
    /// returns may the senders be told `custody_accepted`.
    pub fn accepted(&mut self, dir: Direction, offers: &[(f64, &Offer)]) -> anyhow::Result<()> {
        for (at, o) in offers {
            let e = Entry::Accepted {
                dir: dir as u8,
                accepted_at: *at,
                priority: o.priority.index() as u8,
                created: o.created,
                expires_at: o.expires_at,
                bytes: o.bytes.clone(),
            };
            self.write(&e, false)?;
        }
        if !offers.is_empty() {
            self.file.sync_data().map_err(|x| ctx(&self.path, x))?;
        }
        Ok(())
    }

    /// A bundle in custody was delivered for the first time.
    pub fn delivered(&mut self, dir: Direction, id: MessageId) -> anyhow::Result<()> {
        let first = self
            .live
            .get(&(dir as u8, id))
            .is_some_and(|l| !l.delivered);
        if first {
            self.write(&Entry::Delivered { dir: dir as u8, id }, false)?;
        }
        Ok(())
    }

    /// Custody of a bundle ended (`event` is the terminal report).
    pub fn finished(
        &mut self,
        dir: Direction,
        id: MessageId,
        event: &BundleEvent,
    ) -> anyhow::Result<()> {
        let Some(l) = self.live.get(&(dir as u8, id)) else {
            return Ok(());
        };
        let expires_at = match &l.entry {
            Entry::Accepted { expires_at, .. } => *expires_at,
            _ => f64::INFINITY,
        };
        self.write(
            &Entry::Finished {
                dir: dir as u8,
                id,
                event: event.clone(),
                expires_at,
            },
            false,
        )?;
        if self.bytes > COMPACT_MIN_BYTES && self.bytes > COMPACT_FACTOR * self.live_bytes.max(1) {
            self.compact()?;
        }
        Ok(())
    }

    /// Forgets finished bundles whose lifetime ended [`FINISHED_GRACE_S`] before `now`
    /// (as the model does). A sweep of the whole map, so at most once per
    /// [`FORGET_PERIOD_S`] of mission time (the link calls this at every wake-up).
    pub fn forget(&mut self, now: f64) {
        if now < self.next_forget {
            return;
        }
        self.next_forget = now + FORGET_PERIOD_S;
        self.finished
            .retain(|_, (_, exp)| *exp + FINISHED_GRACE_S > now);
    }

    /// Rewrites the journal with what is live or remembered.
    pub fn compact(&mut self) -> anyhow::Result<()> {
        let tmp = self.path.with_extension("bin.tmp");
        let mut out = Vec::new();
        let mut entries: Vec<Entry> = Vec::new();
        for ((d, id), l) in &self.live {
            entries.push(l.entry.clone());
            if l.delivered {
                entries.push(Entry::Delivered { dir: *d, id: *id });
            }
        }
        for ((d, id), (ev, exp)) in &self.finished {
            entries.push(Entry::Finished {
                dir: *d,
                id: *id,
                event: ev.clone(),
                expires_at: *exp,
            });
        }
        for e in &entries {
            out.extend(frame(e).map_err(|x| ctx(&self.path, x))?);
        }
        {
            let mut f = File::create(&tmp).map_err(|x| ctx(&tmp, x))?;
            f.write_all(&out).map_err(|x| ctx(&tmp, x))?;
            f.sync_all().map_err(|x| ctx(&tmp, x))?;
        }
        std::fs::rename(&tmp, &self.path).map_err(|x| ctx(&self.path, x))?;
        if let Some(d) = self.path.parent()
            && let Ok(f) = File::open(d)
        {
            let _ = f.sync_all();
        }
        self.file = OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(|x| ctx(&self.path, x))?;
        self.bytes = out.len() as u64;
        // Sizes of the live entries as now written.
        let mut live_bytes = 0;
        for l in self.live.values_mut() {
            l.size = frame(&l.entry).map(|f| f.len() as u64).unwrap_or(0);
            live_bytes += l.size;
        }
        self.live_bytes = live_bytes;
        Ok(())
    }

    /// Bundles in custody according to the journal.
    pub fn live(&self) -> usize {
        self.live.len()
    }

    /// Size of the journal file, bytes.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}
