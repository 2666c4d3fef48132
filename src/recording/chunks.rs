//! Chunk-level access to an MCAP file: messages read one chunk at a time
//! through the chunk index, a damaged chunk reported and stepped over (the
//! chunks after it are still read), and the index rebuilt by scanning the
//! records of a file whose summary is missing or unreadable (a recorder that
//! was killed, a copy cut short), up to the last whole record.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::io::{Read, Seek, SeekFrom};
use std::sync::Arc;

use mcap::read::parse_record;
use mcap::records::{AttachmentIndex, ChunkIndex, MetadataIndex, Record, Statistics, op};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Serialize;

/// Time range of a read, ns since the Unix epoch (start inclusive, end exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimeRange {
    /// First log time read.
    pub start_ns: Option<u64>,
    /// Log times from here on are not read.
    pub end_ns: Option<u64>,
}

/// What a recording is read through: a file, or bytes in memory.
pub(crate) trait ReadSeek: Read + Seek + Send {}

impl<T: Read + Seek + Send> ReadSeek for T {}

/// Where a recording's bytes are; every pass over them reads anew.
#[derive(Debug, Clone)]
pub(crate) enum Source {
    /// A file on disk.
    File(std::path::PathBuf),
    /// Bytes in memory (tests, fuzzing, a file read earlier).
    Bytes(Arc<[u8]>),
}

impl Source {
    /// A fresh reader at the start.
    pub fn open(&self) -> std::io::Result<Box<dyn ReadSeek>> {
        Ok(match self {
            Source::File(path) => Box::new(std::fs::File::open(path)?),
            Source::Bytes(bytes) => Box::new(std::io::Cursor::new(bytes.clone())),
        })
    }
}

/// Length of the whole input, bytes.
fn input_len(input: &mut dyn ReadSeek) -> std::io::Result<u64> {
    input.seek(SeekFrom::End(0))
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Opcode and length in front of every record.
const RECORD_PREFIX: u64 = 9;
/// Largest decompressed chunk accepted: far above what any recorder writes
/// (about 1 MiB), far below what a corrupt size field could make us allocate.
const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// How much of a file without a usable summary could be read.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Truncation {
    /// Bytes from the start of the file up to the end of the last whole record.
    pub intact_bytes: u64,
    /// Size of the file.
    pub file_bytes: u64,
    /// Chunks recovered.
    pub chunks: usize,
    /// Messages in them.
    pub messages: u64,
    /// Log time of the last recovered message, ns.
    pub last_log_time_ns: Option<u64>,
    /// What ended the scan.
    pub problem: String,
}

impl std::fmt::Display for Truncation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "no usable summary: {}; read {} chunks ({} messages, up to log time {}) from the first {} of {} bytes",
            self.problem,
            self.chunks,
            self.messages,
            self.last_log_time_ns
                .map_or_else(|| "-".to_string(), |t| format!("{t} ns")),
            self.intact_bytes,
            self.file_bytes
        )
    }
}

/// Rebuilds the summary of a file by reading its records from the start: the
/// schemas and channels, an index entry per intact chunk, attachments and
/// metadata. Errors only when the file is not MCAP at all.
pub(crate) fn salvage_summary(
    file: &mut dyn ReadSeek,
) -> Result<(mcap::Summary, Truncation), String> {
    let file_bytes = input_len(file).map_err(|e| e.to_string())?;
    let mut magic = [0u8; 8];
    read_at(file, 0, &mut magic).map_err(|_| "shorter than the MCAP magic".to_string())?;
    if &magic != MAGIC {
        return Err("does not start with the MCAP magic".into());
    }
    let mut scan = Scan::default();
    let mut offset = MAGIC.len() as u64;
    let mut record = Vec::new();
    let problem = loop {
        if offset == file_bytes {
            break "the file ends after its last whole record (never closed)".to_string();
        }
        let mut prefix = [0u8; RECORD_PREFIX as usize];
        if offset + RECORD_PREFIX > file_bytes || read_at(file, offset, &mut prefix).is_err() {
            break format!("the record at byte {offset} is cut off");
        }
        let opcode = prefix[0];
        let length = u64::from_le_bytes(prefix[1..].try_into().expect("8 bytes"));
        let end = offset
            .checked_add(RECORD_PREFIX)
            .and_then(|o| o.checked_add(length));
        let Some(end) = end.filter(|&end| end <= file_bytes) else {
            break format!(
                "the record at byte {offset} (opcode {opcode:#04x}, {length} bytes) runs past the end of the file"
            );
        };
        if matches!(opcode, op::DATA_END | op::FOOTER) {
            break format!("the summary after byte {offset} is unreadable");
        }
        if matches!(
            opcode,
            op::CHUNK | op::SCHEMA | op::CHANNEL | op::ATTACHMENT | op::METADATA
        ) {
            record.resize((end - offset) as usize, 0);
            if read_at(file, offset, &mut record).is_err() {
                break format!("the record at byte {offset} cannot be read");
            }
            scan.record(opcode, &record, offset);
        }
        offset = end;
    };
    let truncation = Truncation {
        intact_bytes: offset,
        file_bytes,
        chunks: scan.chunk_indexes.len(),
        messages: scan.stats.message_count,
        last_log_time_ns: (scan.stats.message_count > 0).then_some(scan.last_ns),
        problem,
    };
    Ok((scan.into_summary(), truncation))
}

struct Scan {
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    channels: HashMap<u16, Arc<mcap::Channel<'static>>>,
    chunk_indexes: Vec<ChunkIndex>,
    attachment_indexes: Vec<AttachmentIndex>,
    metadata_indexes: Vec<MetadataIndex>,
    stats: Statistics,
    first_ns: u64,
    last_ns: u64,
}

impl Default for Scan {
    fn default() -> Self {
        Scan {
            schemas: HashMap::new(),
            channels: HashMap::new(),
            chunk_indexes: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            stats: Statistics::default(),
            first_ns: u64::MAX,
            last_ns: 0,
        }
    }
}

impl Scan {
    /// Takes in one top-level record (opcode, length, body) found at
    /// `offset`; a damaged one is left out of the index.
    fn record(&mut self, opcode: u8, record_bytes: &[u8], offset: u64) {
        let length = record_bytes.len() as u64;
        let Ok(record) = parse_record(opcode, &record_bytes[RECORD_PREFIX as usize..]) else {
            return;
        };
        match record {
            Record::Chunk { header, .. } => {
                // A chunk whose CRC alone is wrong is indexed; reading reports it.
                let records = chunk_records(&header, record_bytes, true)
                    .or_else(|_| chunk_records(&header, record_bytes, false));
                let Ok(records) = records else {
                    return;
                };
                let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
                for record in records {
                    if let Record::Message { header, .. } = &record {
                        *counts.entry(header.channel_id).or_default() += 1;
                        self.first_ns = self.first_ns.min(header.log_time);
                        self.last_ns = self.last_ns.max(header.log_time);
                    } else {
                        self.definition(record);
                    }
                }
                for (channel, count) in counts {
                    *self
                        .stats
                        .channel_message_counts
                        .entry(channel)
                        .or_default() += count;
                    self.stats.message_count += count;
                }
                self.chunk_indexes.push(ChunkIndex {
                    message_start_time: header.message_start_time,
                    message_end_time: header.message_end_time,
                    chunk_start_offset: offset,
                    chunk_length: length,
                    message_index_offsets: BTreeMap::new(),
                    message_index_length: 0,
                    compression: header.compression.clone(),
                    compressed_size: header.compressed_size,
                    uncompressed_size: header.uncompressed_size,
                });
            }
            Record::Attachment { header, data, .. } => {
                self.attachment_indexes.push(AttachmentIndex {
                    offset,
                    length,
                    log_time: header.log_time,
                    create_time: header.create_time,
                    data_size: data.len() as u64,
                    name: header.name,
                    media_type: header.media_type,
                })
            }
            Record::Metadata(metadata) => self.metadata_indexes.push(MetadataIndex {
                offset,
                length,
                name: metadata.name,
            }),
            other => self.definition(other),
        }
    }

    /// A schema or channel record (others are ignored).
    fn definition(&mut self, record: Record<'_>) {
        match record {
            Record::Schema { header, data } => {
                self.schemas.insert(
                    header.id,
                    Arc::new(mcap::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: std::borrow::Cow::Owned(data.into_owned()),
                    }),
                );
            }
            Record::Channel(channel) => {
                let schema = self.schemas.get(&channel.schema_id).cloned();
                self.channels.insert(
                    channel.id,
                    Arc::new(mcap::Channel {
                        id: channel.id,
                        topic: channel.topic,
                        schema,
                        message_encoding: channel.message_encoding,
                        metadata: channel.metadata,
                    }),
                );
            }
            _ => {}
        }
    }

    fn into_summary(mut self) -> mcap::Summary {
        if self.stats.message_count > 0 {
            self.stats.message_start_time = self.first_ns;
            self.stats.message_end_time = self.last_ns;
        }
        self.stats.schema_count = self.schemas.len() as u16;
        self.stats.channel_count = self.channels.len() as u32;
        self.stats.chunk_count = self.chunk_indexes.len() as u32;
        self.stats.attachment_count = self.attachment_indexes.len() as u32;
        self.stats.metadata_count = self.metadata_indexes.len() as u32;
        mcap::Summary {
            stats: Some(self.stats),
            channels: self.channels,
            schemas: self.schemas,
            chunk_indexes: self.chunk_indexes,
            attachment_indexes: self.attachment_indexes,
            metadata_indexes: self.metadata_indexes,
        }
    }
}

/// One message of a chunk.
pub(crate) struct ChunkMessage {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// A chunk whose messages could not be read (they are skipped), or were
/// read despite a problem (a CRC that does not match data that decompresses
/// and parses).
#[derive(Debug, Clone)]
pub(crate) struct ChunkFailure {
    /// Byte offset of the chunk record.
    pub offset: u64,
    /// Log-time span the chunk index gives it, ns.
    pub start_ns: u64,
    pub end_ns: u64,
    pub problem: String,
    /// Its messages were read all the same.
    pub read_anyway: bool,
}

impl std::fmt::Display for ChunkFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = if self.read_anyway {
            "read although"
        } else {
            "skipped:"
        };
        write!(
            f,
            "chunk at byte {} (log time {}–{} ns) {what} {}",
            self.offset, self.start_ns, self.end_ns, self.problem
        )
    }
}

/// Messages of the chosen channels within a time range, in log-time order
/// across chunks: chunks are read in order of their first log time, and a
/// message waits until every chunk that may hold an earlier one has been
/// read (chunks of a live recording overlap in time).
pub(crate) struct ChunkMessages<R> {
    file: R,
    chunks: VecDeque<ChunkIndex>,
    channels: HashSet<u16>,
    range: TimeRange,
    pending: VecDeque<ChunkMessage>,
}

impl<R: ReadSeek> ChunkMessages<R> {
    pub fn new(
        file: R,
        summary: &mcap::Summary,
        channels: HashSet<u16>,
        range: TimeRange,
    ) -> ChunkMessages<R> {
        let start = range.start_ns.unwrap_or(0);
        let end = range.end_ns.unwrap_or(u64::MAX);
        let mut chunks: Vec<ChunkIndex> = summary
            .chunk_indexes
            .iter()
            .filter(|c| c.message_end_time >= start && c.message_start_time < end)
            .filter(|c| {
                c.message_index_offsets.is_empty()
                    || c.message_index_offsets
                        .keys()
                        .any(|id| channels.contains(id))
            })
            .cloned()
            .collect();
        chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
        ChunkMessages {
            file,
            chunks: chunks.into(),
            channels,
            range,
            pending: VecDeque::new(),
        }
    }

    /// Reads and decompresses one chunk into `pending`.
    /// Queues the wanted messages of `chunk`; what was wrong with it when
    /// they could be read anyway.
    fn load(&mut self, chunk: &ChunkIndex) -> Result<Option<String>, String> {
        let record = read_span(&mut self.file, chunk.chunk_start_offset, chunk.chunk_length)
            .map_err(|e| format!("cannot read it: {e}"))?;
        let (prefix, body) = record
            .split_at_checked(RECORD_PREFIX as usize)
            .ok_or("shorter than a record")?;
        if prefix[0] != op::CHUNK {
            return Err(format!(
                "opcode {:#04x} where the index puts a chunk",
                prefix[0]
            ));
        }
        let Record::Chunk { header, .. } =
            parse_record(op::CHUNK, body).map_err(|e| e.to_string())?
        else {
            return Err("not a chunk".into());
        };
        let start = self.range.start_ns.unwrap_or(0);
        let end = self.range.end_ns.unwrap_or(u64::MAX);
        let mut messages = Vec::new();
        // A CRC over data that decompresses and parses into whole records
        // is the CRC's damage, not the data's: read it, and say so.
        let (records, note) = match chunk_records(&header, &record, true) {
            Ok(records) => (records, None),
            Err(problem) => match chunk_records(&header, &record, false) {
                Ok(records) => (records, Some(problem)),
                Err(_) => return Err(problem),
            },
        };
        for inner in records {
            if let Record::Message { header, data } = inner {
                let wanted = self.channels.contains(&header.channel_id)
                    && (start..end).contains(&header.log_time);
                if wanted {
                    messages.push(ChunkMessage {
                        channel_id: header.channel_id,
                        sequence: header.sequence,
                        log_time: header.log_time,
                        data: data.into_owned(),
                    });
                }
            }
        }
        messages.sort_by_key(|m| m.log_time);
        self.merge(messages);
        Ok(note)
    }

    /// Merges a chunk's sorted messages into the pending ones (earlier
    /// chunks first among equal times).
    fn merge(&mut self, messages: Vec<ChunkMessage>) {
        if self.pending.back().is_none_or(|last| {
            messages
                .first()
                .is_none_or(|first| last.log_time <= first.log_time)
        }) {
            self.pending.extend(messages);
            return;
        }
        let mut merged = VecDeque::with_capacity(self.pending.len() + messages.len());
        let mut incoming = messages.into_iter().peekable();
        while let Some(old) = self.pending.pop_front() {
            while incoming.peek().is_some_and(|m| m.log_time < old.log_time) {
                merged.extend(incoming.next());
            }
            merged.push_back(old);
        }
        merged.extend(incoming);
        self.pending = merged;
    }
}

impl<R: ReadSeek> Iterator for ChunkMessages<R> {
    type Item = Result<ChunkMessage, ChunkFailure>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let earliest = self.pending.front().map(|m| m.log_time);
            let next_start = self.chunks.front().map(|c| c.message_start_time);
            let load_next = match (earliest, next_start) {
                (Some(earliest), Some(start)) => start <= earliest,
                (None, Some(_)) => true,
                (_, None) => false,
            };
            if !load_next {
                return self.pending.pop_front().map(Ok);
            }
            let chunk = self.chunks.pop_front()?;
            let failure = |problem, read_anyway| ChunkFailure {
                offset: chunk.chunk_start_offset,
                start_ns: chunk.message_start_time,
                end_ns: chunk.message_end_time,
                problem,
                read_anyway,
            };
            match self.load(&chunk) {
                Ok(None) => {}
                // Reported first; its messages follow.
                Ok(Some(note)) => return Some(Err(failure(note, true))),
                Err(problem) => return Some(Err(failure(problem, false))),
            }
        }
    }
}

/// The records inside one chunk record (opcode, length, body), decompressed
/// with the chunk's CRC checked (when `check_crc`) and no record longer than
/// the chunk claims to hold: corrupt length fields give an error, not an
/// allocation of their size.
fn chunk_records(
    header: &mcap::records::ChunkHeader,
    record: &[u8],
    check_crc: bool,
) -> Result<Vec<Record<'static>>, String> {
    if header.uncompressed_size > MAX_CHUNK_BYTES {
        return Err(format!(
            "claims {} bytes decompressed",
            header.uncompressed_size
        ));
    }
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(check_crc)
        .with_record_length_limit(header.uncompressed_size as usize);
    let mut reader = LinearReader::new_with_options(options);
    let mut rest = record;
    let mut records = Vec::new();
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(wanted) => {
                // Never more than is there: the hint comes from the file.
                let n = wanted.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { data, opcode } => {
                let record = parse_record(opcode, data).map_err(|e| e.to_string())?;
                records.push(record.into_owned());
            }
        }
    }
    Ok(records)
}

/// `length` bytes from `offset`, refused when the span (from an index the
/// file itself gives) reaches past the end of the file.
pub(crate) fn read_span(
    file: &mut dyn ReadSeek,
    offset: u64,
    length: u64,
) -> std::io::Result<Vec<u8>> {
    let file_bytes = input_len(file)?;
    if offset
        .checked_add(length)
        .is_none_or(|end| end > file_bytes)
    {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!(
                "{length} bytes at byte {offset} reach past the end of the file ({file_bytes} bytes)"
            ),
        ));
    }
    let mut bytes = vec![0; length as usize];
    read_at(file, offset, &mut bytes)?;
    Ok(bytes)
}

pub(crate) fn read_at(
    file: &mut dyn ReadSeek,
    offset: u64,
    into: &mut [u8],
) -> std::io::Result<()> {
    file.seek(SeekFrom::Start(offset))?;
    file.read_exact(into)
}
