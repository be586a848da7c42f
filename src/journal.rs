//! Journals: each run's accepted changes since its last snapshot, one
//! checksummed record per request, appended before the request is answered.
//!
//! Layout: the header `LTJRNL` and a little-endian `u16` version, then
//! records, each a little-endian `u32` payload length, the payload's CRC-32
//! and the payload: the record's index in the run (`u64`; a snapshot names
//! the last index it holds), the client's `seq` (`u64`), the client id
//! (`u16` length, bytes), the request (`u32` length, bytes) and the reply
//! (the rest). A record is written with one `write` call; a crash can tear
//! only the last one, which reading detects by its length or checksum and
//! drops.

use std::fs;
use std::io::{self, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// The extension of journal files.
pub const EXTENSION: &str = "journal";

/// The journal format this build writes and reads.
pub const JOURNAL_VERSION: u16 = 1;

const MAGIC: &[u8; 6] = b"LTJRNL";
const HEADER_LEN: u64 = 8;
/// A record's length and checksum.
const RECORD_HEAD: usize = 8;
/// The fixed part of a payload: index, seq and the two lengths.
const PAYLOAD_FIXED: usize = 8 + 8 + 2 + 4;

/// When appended records are forced to the disk (`--fsync`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Fsync {
    /// After every record, before its reply.
    Always,
    /// At most a second after a record (the server's tick).
    #[default]
    EverySec,
    /// When the operating system writes it back.
    No,
}

/// One accepted request and its reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Its place in the run's history: one more than the record before.
    pub index: u64,
    /// The client's id.
    pub client: String,
    /// The client's sequence number.
    pub seq: u64,
    /// The request as it came.
    pub request: Vec<u8>,
    /// The reply it was given.
    pub reply: Vec<u8>,
}

impl Record {
    fn encode(&self) -> Vec<u8> {
        let client = self.client.as_bytes();
        let payload_len = PAYLOAD_FIXED + client.len() + self.request.len() + self.reply.len();
        let mut bytes = Vec::with_capacity(RECORD_HEAD + payload_len);
        bytes.extend_from_slice(&(payload_len as u32).to_le_bytes());
        bytes.extend_from_slice(&[0; 4]);
        bytes.extend_from_slice(&self.index.to_le_bytes());
        bytes.extend_from_slice(&self.seq.to_le_bytes());
        bytes.extend_from_slice(&(client.len() as u16).to_le_bytes());
        bytes.extend_from_slice(client);
        bytes.extend_from_slice(&(self.request.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&self.request);
        bytes.extend_from_slice(&self.reply);
        let crc = crc32fast::hash(&bytes[RECORD_HEAD..]);
        bytes[4..8].copy_from_slice(&crc.to_le_bytes());
        bytes
    }

    fn decode(payload: &[u8]) -> Option<Record> {
        let u64_at = |at: usize| {
            Some(u64::from_le_bytes(
                payload.get(at..at + 8)?.try_into().ok()?,
            ))
        };
        let index = u64_at(0)?;
        let seq = u64_at(8)?;
        let client_len = usize::from(u16::from_le_bytes(payload.get(16..18)?.try_into().ok()?));
        let client = std::str::from_utf8(payload.get(18..18 + client_len)?).ok()?;
        let at = 18 + client_len;
        let request_len = u32::from_le_bytes(payload.get(at..at + 4)?.try_into().ok()?) as usize;
        let request = payload.get(at + 4..(at + 4).checked_add(request_len)?)?;
        let reply = &payload[at + 4 + request_len..];
        Some(Record {
            index,
            client: client.to_string(),
            seq,
            request: request.to_vec(),
            reply: reply.to_vec(),
        })
    }
}

/// The path of run `name`'s journal in `dir`.
pub fn path_of(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.{EXTENSION}"))
}

/// An open journal, appended to.
#[derive(Debug)]
pub struct Journal {
    file: fs::File,
    /// Records written since the last sync.
    unsynced: bool,
}

impl Journal {
    /// Opens the journal at `path` for appending, creating it (0600, never
    /// through a symlink) with its header if missing or empty. The caller
    /// has read it first: what is there is kept.
    pub fn open(path: &Path) -> io::Result<Journal> {
        let mut file = fs::OpenOptions::new()
            .append(true)
            .create(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(path)?;
        if file.metadata()?.len() == 0 {
            file.write_all(&header())?;
            file.sync_all()?;
        }
        Ok(Journal {
            file,
            unsynced: false,
        })
    }

    /// Appends `record` in one write; with [`Fsync::Always`], it is on the
    /// disk when this returns.
    pub fn append(&mut self, record: &Record, fsync: Fsync) -> io::Result<()> {
        self.file.write_all(&record.encode())?;
        if fsync == Fsync::Always {
            self.file.sync_data()
        } else {
            self.unsynced = true;
            Ok(())
        }
    }

    /// Whether records were written since the last sync.
    pub fn unsynced(&self) -> bool {
        self.unsynced
    }

    /// A second handle on the file, to sync it from another thread, when
    /// records were written since the last sync (they count as synced from
    /// now on).
    pub fn take_unsynced(&mut self) -> io::Result<Option<fs::File>> {
        if !self.unsynced {
            return Ok(None);
        }
        let file = self.file.try_clone()?;
        self.unsynced = false;
        Ok(Some(file))
    }

    /// Forces the records written so far to the disk.
    pub fn sync(&mut self) -> io::Result<()> {
        if self.unsynced {
            self.file.sync_data()?;
            self.unsynced = false;
        }
        Ok(())
    }

    /// Drops every record (a snapshot now holds them), keeping the header.
    pub fn clear(&mut self) -> io::Result<()> {
        self.file.set_len(HEADER_LEN)?;
        self.file.sync_all()?;
        self.unsynced = false;
        Ok(())
    }
}

fn header() -> [u8; HEADER_LEN as usize] {
    let mut header = [0; HEADER_LEN as usize];
    header[..6].copy_from_slice(MAGIC);
    header[6..].copy_from_slice(&JOURNAL_VERSION.to_le_bytes());
    header
}

/// What [`read`] found in a journal.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Contents {
    /// The whole records, in order.
    pub records: Vec<Record>,
    /// Where each record starts in the file.
    pub starts: Vec<u64>,
    /// Where the whole records end and why reading stopped there, when
    /// bytes follow them.
    pub damaged: Option<(u64, String)>,
}

/// Reads the journal at `path`: every whole record up to the first torn or
/// corrupt one. A missing file holds no records.
pub fn read(path: &Path) -> io::Result<Contents> {
    let bytes = match fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Contents::default()),
        Err(e) => return Err(e),
    };
    let mut contents = Contents::default();
    if bytes.is_empty() {
        return Ok(contents);
    }
    if bytes.len() < HEADER_LEN as usize || bytes[..6] != *MAGIC {
        contents.damaged = Some((0, "not a litee journal (bad header)".into()));
        return Ok(contents);
    }
    let version = u16::from_le_bytes([bytes[6], bytes[7]]);
    if version != JOURNAL_VERSION {
        let reason =
            format!("journal format version {version}, this build reads {JOURNAL_VERSION}");
        contents.damaged = Some((0, reason));
        return Ok(contents);
    }
    let mut at = HEADER_LEN as usize;
    while at < bytes.len() {
        match record_at(&bytes, at) {
            Ok((record, next)) => {
                contents.records.push(record);
                contents.starts.push(at as u64);
                at = next;
            }
            Err(reason) => {
                let reason = format!("{} bytes dropped from {at}: {reason}", bytes.len() - at);
                contents.damaged = Some((at as u64, reason));
                break;
            }
        }
    }
    Ok(contents)
}

fn record_at(bytes: &[u8], at: usize) -> Result<(Record, usize), &'static str> {
    let head = bytes
        .get(at..at + RECORD_HEAD)
        .ok_or("torn record header")?;
    let len = u32::from_le_bytes(head[..4].try_into().expect("4 bytes")) as usize;
    let crc = u32::from_le_bytes(head[4..].try_into().expect("4 bytes"));
    let start = at + RECORD_HEAD;
    let payload = bytes.get(start..start + len).ok_or("torn record")?;
    if crc32fast::hash(payload) != crc {
        return Err("checksum mismatch");
    }
    let record = Record::decode(payload).ok_or("malformed record")?;
    Ok((record, start + len))
}

/// Cuts the journal at `path` to its first `len` bytes (its whole records),
/// copying what is cut to `<path>.damaged` (or `.damaged.N`) first.
pub fn cut(path: &Path, len: u64) -> io::Result<PathBuf> {
    let bytes = fs::read(path)?;
    let kept = crate::snapshot::free_name(path, "damaged")?;
    fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&kept)?
        .write_all(&bytes[len as usize..])?;
    let file = fs::OpenOptions::new().write(true).open(path)?;
    // Cut to nothing (a damaged header), it gets a fresh header when opened.
    file.set_len(len)?;
    file.sync_all()?;
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("litee-journal-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn record(index: u64) -> Record {
        Record {
            index,
            client: format!("client-{index}"),
            seq: 10 + index,
            request: vec![index as u8; 5 + index as usize],
            reply: vec![0xAB; index as usize],
        }
    }

    #[test]
    fn appended_records_read_back_in_order() {
        let dir = scratch("order");
        let path = path_of(&dir, "run");
        assert_eq!(read(&path).unwrap(), Contents::default());
        let mut journal = Journal::open(&path).unwrap();
        for (index, fsync) in [(1, Fsync::Always), (2, Fsync::EverySec), (3, Fsync::No)] {
            journal.append(&record(index), fsync).unwrap();
        }
        assert!(journal.unsynced());
        journal.sync().unwrap();
        assert!(!journal.unsynced());
        let contents = read(&path).unwrap();
        assert_eq!(contents.records, vec![record(1), record(2), record(3)]);
        assert_eq!(contents.damaged, None);
        // Reopened, it appends after what is there.
        Journal::open(&path)
            .unwrap()
            .append(&record(4), Fsync::No)
            .unwrap();
        assert_eq!(read(&path).unwrap().records.len(), 4);
        journal.clear().unwrap();
        assert_eq!(read(&path).unwrap(), Contents::default());
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_torn_or_corrupt_tail_is_dropped_and_cut() {
        let dir = scratch("torn");
        let path = path_of(&dir, "run");
        let mut journal = Journal::open(&path).unwrap();
        for index in 1..=3 {
            journal.append(&record(index), Fsync::No).unwrap();
        }
        let whole = fs::read(&path).unwrap();
        let two = HEADER_LEN as usize + record(1).encode().len() + record(2).encode().len();
        for cut_at in two + 1..whole.len() {
            fs::write(&path, &whole[..cut_at]).unwrap();
            let contents = read(&path).unwrap();
            assert_eq!(
                contents.records,
                vec![record(1), record(2)],
                "cut at {cut_at}"
            );
            let (at, reason) = contents.damaged.unwrap();
            assert_eq!(at, two as u64);
            assert!(reason.contains("torn"), "{reason}");
        }
        let mut flipped = whole.clone();
        flipped[two + RECORD_HEAD + 3] ^= 1;
        fs::write(&path, &flipped).unwrap();
        let contents = read(&path).unwrap();
        assert_eq!(contents.records.len(), 2);
        assert!(contents.damaged.unwrap().1.contains("checksum mismatch"));

        let kept = cut(&path, two as u64).unwrap();
        assert_eq!(fs::read(&kept).unwrap(), &flipped[two..]);
        assert_eq!(read(&path).unwrap().damaged, None);
        Journal::open(&path)
            .unwrap()
            .append(&record(3), Fsync::No)
            .unwrap();
        assert_eq!(
            read(&path).unwrap().records,
            vec![record(1), record(2), record(3)]
        );
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_file_that_is_not_a_journal_is_damaged_from_the_start() {
        let dir = scratch("header");
        let path = path_of(&dir, "run");
        fs::write(&path, b"something else entirely").unwrap();
        let contents = read(&path).unwrap();
        assert!(contents.records.is_empty());
        assert_eq!(contents.damaged.as_ref().unwrap().0, 0);
        cut(&path, 0).unwrap();
        Journal::open(&path)
            .unwrap()
            .append(&record(1), Fsync::No)
            .unwrap();
        assert_eq!(read(&path).unwrap().records, vec![record(1)]);
        fs::remove_dir_all(dir).unwrap();
    }
}
