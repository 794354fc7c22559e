//! Memory snapshots: one [`Memory`] per MCAP file, written atomically, checked on load.
//!
//! A snapshot file holds one message on `/mneme/memory` (CBOR) and a `mneme.snapshot` metadata
//! record with the snapshot format, the memory version, the payload length and its CRC-32; chunk
//! and data-section CRCs are checked as well when a file has them (replay results do). [`SnapshotStore`] keeps numbered files
//! (`snapshot-0000000042.mcap`) in a directory: a new snapshot is written to a temporary file, fsynced,
//! renamed into place and the directory fsynced, so a crash at any moment leaves either the old set
//! or the old set plus the complete new file. Loading takes the newest file that passes every check
//! and reports each newer one it had to pass over.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Cursor, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mneme_learner::{MEMORY_VERSION, Memory, OLDEST_MEMORY_VERSION};

use crate::reader::read_mcap;
use crate::writer::{Compression, McapWriter, WriterOptions};
use crate::{Result, SNAPSHOT_FORMAT, SNAPSHOT_METADATA, SNAPSHOT_PROFILE, StorageError, topics};

/// Snapshot files: one large message, unchunked (floats do not compress, and a chunk would copy
/// every byte once more). Integrity: the payload's CRC-32 in the `mneme.snapshot` record, which
/// is itself checked against the payload, and the record framing; a data-section CRC would be a
/// second pass over the same bytes (it is checked when present, as in files of other writers).
const SNAPSHOT_OPTIONS: WriterOptions = WriterOptions {
    compression: Compression::None,
    chunk_size: 64 << 20,
    profile: SNAPSHOT_PROFILE,
    chunked: false,
    data_crc: false,
};

/// Encodes `memory` as a complete snapshot file (bytes).
pub fn encode_snapshot(memory: &Memory) -> Result<Vec<u8>> {
    let mut w = McapWriter::new(Cursor::new(Vec::new()), SNAPSHOT_OPTIONS)?;
    w.write_memory(0, memory)?;
    Ok(w.finish()?.into_inner())
}

/// The last `/mneme/memory` message and its `mneme.snapshot` metadata, borrowed from an unchunked
/// file; `None` when the file has chunks (then [`read_mcap`] decodes it).
#[allow(clippy::type_complexity)]
fn borrowed_snapshot(bytes: &[u8]) -> Result<Option<(&[u8], u32, Vec<BTreeMap<String, String>>)>> {
    let mut memory_channel = None;
    let mut last: Option<(&[u8], u32)> = None;
    let mut metadata = Vec::new();
    let mut complete = false;
    // Walk the record framing (opcode, u64 length, body) and let the mcap crate parse each body
    // in place: its readers copy every record into a buffer of their own first.
    let mut at = mcap::MAGIC.len();
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap_or_default()) as usize;
        let body = bytes
            .get(at + 9..(at + 9).saturating_add(len))
            .ok_or_else(|| StorageError::Corrupt(format!("record at byte {at} runs past the end")))?;
        at += 9 + len;
        match mcap::parse_record(op, body).map_err(|e| StorageError::Corrupt(e.to_string()))? {
            mcap::records::Record::Chunk { .. } => return Ok(None),
            mcap::records::Record::Channel(c) if c.topic == topics::MEMORY => memory_channel = Some(c.id),
            mcap::records::Record::Message { header, data } if Some(header.channel_id) == memory_channel => {
                let std::borrow::Cow::Borrowed(data) = data else { return Ok(None) };
                last = Some((data, header.sequence));
            }
            mcap::records::Record::Metadata(m) if m.name == SNAPSHOT_METADATA => metadata.push(m.metadata),
            mcap::records::Record::Footer(_) => {
                complete = bytes[at..] == *mcap::MAGIC;
                break;
            }
            _ => {}
        }
    }
    if !complete {
        return Err(StorageError::Corrupt("file ends without footer".into()));
    }
    let (data, sequence) = last.ok_or(StorageError::NoMemory)?;
    Ok(Some((data, sequence, metadata)))
}

/// Checks the data-section CRC recorded in the DataEnd record (0 = not recorded).
fn check_data_crc(bytes: &[u8]) -> Result<()> {
    let footer = mcap::read::footer(bytes).map_err(|e| StorageError::Corrupt(format!("footer: {e}")))?;
    // Footer record: opcode + length + summary_start + summary_offset_start + summary_crc, then magic.
    let footer_at = bytes.len() - mcap::MAGIC.len() - (1 + 8 + 8 + 8 + 4);
    let data_end_at = if footer.summary_start != 0 { footer.summary_start as usize } else { footer_at }
        .checked_sub(1 + 8 + 4)
        .ok_or_else(|| StorageError::Corrupt("no data end record".into()))?;
    if bytes.get(data_end_at) != Some(&0x0F) {
        return Err(StorageError::Corrupt("data end record not where the footer says".into()));
    }
    let stored = u32::from_le_bytes(bytes[data_end_at + 9..data_end_at + 13].try_into().unwrap_or_default());
    if stored != 0 && crc32fast::hash(&bytes[..data_end_at]) != stored {
        return Err(StorageError::Corrupt("data section CRC mismatch".into()));
    }
    Ok(())
}

/// Decodes the last snapshot message of an MCAP file (a snapshot file or a replay result).
///
/// Every check must pass: the file is complete and undamaged, the metadata names a known format and
/// this build's memory version, and the payload has the recorded length and CRC-32.
pub fn decode_snapshot(bytes: &[u8]) -> Result<Memory> {
    if bytes.is_empty() {
        return Err(StorageError::Empty);
    }
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(StorageError::NotMcap);
    }
    check_data_crc(bytes)?;
    let contents;
    let (data, sequence, metadata) = match borrowed_snapshot(bytes)? {
        Some(found) => found,
        None => {
            contents = read_mcap(bytes)?;
            if let Some(d) = contents.damage.first() {
                return Err(StorageError::Corrupt(format!("at byte {}: {}", d.offset, d.what)));
            }
            let message = contents.messages_on(topics::MEMORY).last().ok_or(StorageError::NoMemory)?;
            let metadata = contents
                .metadata
                .iter()
                .filter(|(name, _)| name == SNAPSHOT_METADATA)
                .map(|(_, m)| m.clone())
                .collect();
            (&message.data[..], message.sequence, metadata)
        }
    };
    let meta = metadata
        .iter()
        .rev()
        .find(|m| m.get("sequence") == Some(&sequence.to_string()))
        .ok_or_else(|| StorageError::Corrupt("snapshot metadata record missing".into()))?;
    let field = |k: &str| -> Result<u64> {
        meta.get(k)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| StorageError::Corrupt(format!("snapshot metadata field {k} missing or malformed")))
    };
    let format = field("format")?;
    if format != SNAPSHOT_FORMAT as u64 {
        return Err(StorageError::Version {
            what: "snapshot format",
            found: format,
            supported: SNAPSHOT_FORMAT.to_string(),
        });
    }
    let version = field("memory_version")?;
    if !(OLDEST_MEMORY_VERSION as u64..=MEMORY_VERSION as u64).contains(&version) {
        return Err(StorageError::Version { what: "memory version", found: version, supported: memory_versions() });
    }
    if field("bytes")? != data.len() as u64 || field("crc32")? != crc32fast::hash(data) as u64 {
        return Err(StorageError::Corrupt("snapshot payload length or CRC-32 mismatch".into()));
    }
    let memory: Memory =
        ciborium::from_reader(data).map_err(|e| StorageError::Corrupt(format!("memory payload: {e}")))?;
    if memory.version as u64 != version {
        return Err(StorageError::Corrupt(format!(
            "snapshot metadata says memory version {version}, the payload {}",
            memory.version
        )));
    }
    // An older memory is brought to the current format (it behaves as it did).
    memory.upgraded().map_err(|e| StorageError::Corrupt(format!("memory payload: {e}")))
}

/// The memory versions this build reads, as the version error names them.
fn memory_versions() -> String {
    if OLDEST_MEMORY_VERSION == MEMORY_VERSION {
        MEMORY_VERSION.to_string()
    } else {
        format!("{OLDEST_MEMORY_VERSION} to {MEMORY_VERSION}")
    }
}

/// Reads and decodes a snapshot file.
pub fn read_snapshot_file(path: &Path) -> Result<Memory> {
    let bytes = fs::read(path).map_err(|e| StorageError::io(path, e))?;
    decode_snapshot(&bytes)
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync, rename, fsync of the
/// directory. An existing file at `path` is replaced only by a complete new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    atomically(path, |f| f.write_all(bytes).map_err(|e| StorageError::io(path, e)))
}

/// Runs `write` on a temporary file beside `path`, then fsyncs it, renames it to `path` and fsyncs
/// the directory; on any error the temporary file is removed and `path` is untouched.
fn atomically(path: &Path, write: impl FnOnce(&mut fs::File) -> Result<()>) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("snapshot");
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| -> Result<()> {
        let mut f = fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(|e| StorageError::io(&tmp, e))?;
        write(&mut f)?;
        f.sync_all().map_err(|e| StorageError::io(&tmp, e))?;
        drop(f);
        fs::rename(&tmp, path).map_err(|e| StorageError::io(path, e))?;
        if let Ok(d) = fs::File::open(dir) {
            // Directory fsync makes the rename durable; not every filesystem supports it.
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Writes a snapshot of `memory` to `path` atomically (see [`write_atomic`]); returns its size.
pub fn write_snapshot_file(path: &Path, memory: &Memory) -> Result<u64> {
    write_snapshot_with(path, memory, &mut Vec::new())
}

/// [`write_snapshot_file`] encoding in `scratch`, which keeps its capacity for the next call.
fn write_snapshot_with(path: &Path, memory: &Memory, scratch: &mut Vec<u8>) -> Result<u64> {
    let mut size = 0;
    atomically(path, |f| {
        let buffer = std::mem::take(scratch);
        let sink = std::io::BufWriter::with_capacity(1 << 20, Writeback::new(f));
        let mut w = McapWriter::with_buffer(sink, SNAPSHOT_OPTIONS, buffer)?;
        w.write_memory(0, memory)?;
        let (mut out, buffer) = w.finish_with_buffer()?;
        *scratch = buffer;
        out.flush().map_err(|e| StorageError::io(path, e))?;
        size = out.stream_position().map_err(|e| StorageError::io(path, e))?;
        Ok(())
    })?;
    Ok(size)
}

/// Bytes written between two starts of writeback.
const WRITEBACK_STEP: u64 = 4 << 20;

/// A file writer that asks the kernel to start writing back every [`WRITEBACK_STEP`] bytes as soon
/// as they are written (Linux `sync_file_range`), so that the disk works while the rest is copied
/// and the final fsync waits for the tail only. Elsewhere, or where the call fails, it is a plain
/// writer; durability still comes from the fsync.
struct Writeback<'a> {
    file: &'a mut fs::File,
    /// Current position, and where the range not yet handed to writeback starts.
    position: u64,
    pending_from: u64,
}

impl<'a> Writeback<'a> {
    fn new(file: &'a mut fs::File) -> Self {
        Self { file, position: 0, pending_from: 0 }
    }

    fn start_writeback(&mut self) {
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            let (from, len) =
                (self.pending_from as libc::off64_t, (self.position - self.pending_from) as libc::off64_t);
            // SAFETY: the descriptor is open for the lifetime of `self.file`; the call reads no memory.
            unsafe { libc::sync_file_range(self.file.as_raw_fd(), from, len, libc::SYNC_FILE_RANGE_WRITE) };
        }
        self.pending_from = self.position;
    }
}

impl Write for Writeback<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // At most a step at a time, so that one piece's writeback overlaps the copy of the next.
        let n = self.file.write(&buf[..buf.len().min(WRITEBACK_STEP as usize)])?;
        self.position += n as u64;
        if self.position >= self.pending_from + WRITEBACK_STEP {
            self.start_writeback();
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for Writeback<'_> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.position = self.file.seek(to)?;
        self.pending_from = self.pending_from.min(self.position);
        Ok(self.position)
    }
}

/// A snapshot file passed over while loading, and why.
#[derive(Debug, Clone)]
pub struct RejectedSnapshot {
    /// The file.
    pub path: PathBuf,
    /// Why it was not used.
    pub reason: String,
}

/// The snapshot a store loaded.
#[derive(Debug, Clone)]
pub struct LoadedSnapshot {
    /// The memory.
    pub memory: Memory,
    /// Its file.
    pub path: PathBuf,
    /// Its sequence number.
    pub sequence: u64,
    /// Newer files that failed a check (newest first).
    pub rejected: Vec<RejectedSnapshot>,
}

/// A directory of numbered snapshot files (see the module docs). It keeps its encoding buffer
/// between saves, so periodic snapshots do not fault in a fresh buffer of the memory's size each
/// time.
#[derive(Debug)]
pub struct SnapshotStore {
    dir: PathBuf,
    keep: usize,
    scratch: std::sync::Mutex<Vec<u8>>,
}

impl SnapshotStore {
    /// Opens (and creates) the directory; at most `keep` snapshots are kept (at least 2, so that a
    /// previous good one always exists).
    pub fn open(dir: impl Into<PathBuf>, keep: usize) -> Result<Self> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(|e| StorageError::io(&dir, e))?;
        // Temporary files of writes a crash interrupted are never snapshots: remove them.
        for entry in fs::read_dir(&dir).map_err(|e| StorageError::io(&dir, e))?.flatten() {
            let name = entry.file_name();
            if name.to_str().is_some_and(|n| n.starts_with(".snapshot-") && n.ends_with(".tmp")) {
                let _ = fs::remove_file(entry.path());
            }
        }
        Ok(Self { dir, keep: keep.max(2), scratch: std::sync::Mutex::new(Vec::new()) })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Snapshot files by sequence number, oldest first.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        let mut out = Vec::new();
        for entry in fs::read_dir(&self.dir).map_err(|e| StorageError::io(&self.dir, e))? {
            let entry = entry.map_err(|e| StorageError::io(&self.dir, e))?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            if let Some(seq) = name.strip_prefix("snapshot-").and_then(|s| s.strip_suffix(".mcap"))
                && let Ok(seq) = seq.parse::<u64>()
            {
                out.push((seq, entry.path()));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Writes a new snapshot (the next sequence number) and prunes the oldest beyond `keep`.
    pub fn save(&self, memory: &Memory) -> Result<(u64, PathBuf)> {
        let existing = self.list()?;
        let seq = existing.last().map_or(1, |(s, _)| s + 1);
        let path = self.dir.join(format!("snapshot-{seq:010}.mcap"));
        {
            let mut scratch = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
            write_snapshot_with(&path, memory, &mut scratch)?;
        }
        let all = self.list()?;
        if all.len() > self.keep {
            for (_, old) in &all[..all.len() - self.keep] {
                fs::remove_file(old).map_err(|e| StorageError::io(old, e))?;
            }
        }
        Ok((seq, path))
    }

    /// Loads the newest snapshot that passes every check; `Ok(None)` when the store is empty, an
    /// error listing every file when none is usable.
    pub fn load_latest(&self) -> Result<Option<LoadedSnapshot>> {
        let files = self.list()?;
        let mut rejected = Vec::new();
        for (seq, path) in files.into_iter().rev() {
            match read_snapshot_file(&path) {
                Ok(memory) => return Ok(Some(LoadedSnapshot { memory, path, sequence: seq, rejected })),
                Err(e) => rejected.push(RejectedSnapshot { path, reason: e.to_string() }),
            }
        }
        if rejected.is_empty() {
            Ok(None)
        } else {
            let list: Vec<String> = rejected.iter().map(|r| format!("{}: {}", r.path.display(), r.reason)).collect();
            Err(StorageError::NoValidSnapshot(list.join("; ")))
        }
    }
}
