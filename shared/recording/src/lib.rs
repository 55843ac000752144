//! MCAP recordings of wire messages.
//!
//! Every message is stored exactly as it travels: the `#[repr(C)]` header bytes followed by the payload
//! (channel message encoding [`WIRE_ENCODING`], schema named after the header's wire type), so a replay
//! is bit-exact by construction. Writes go to `<name>.partial` and are renamed into place only after the
//! summary is written and synced: a killed recording never leaves a corrupt file under its final name.
//! The reader walks the records itself so that a truncated or corrupt file is reported with the byte
//! offset of the bad record.

pub mod foxglove;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// Message encoding of raw wire messages (header bytes, then payload).
pub const WIRE_ENCODING: &str = "r3dp-wire";
/// Schema encoding of wire-message schemas: the data is a human-readable layout description.
pub const WIRE_SCHEMA_ENCODING: &str = "r3dp-c-struct";

/// Recording errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: MCAP write failed: {source}")]
    Write {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: corrupt MCAP at byte offset {offset}: {what}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        what: String,
    },
    #[error("{path}: truncated MCAP (file is {len} bytes): {what}; was the recording interrupted?")]
    Truncated {
        path: PathBuf,
        len: u64,
        what: String,
    },
    #[error("{path}: unknown channel id {channel}")]
    UnknownChannel { path: PathBuf, channel: u16 },
    #[error("cannot encode {what}")]
    Encode { what: String },
}

type Result<T> = std::result::Result<T, Error>;

/// A channel of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
    pub metadata: BTreeMap<String, String>,
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    pub channel: u16,
    pub sequence: u32,
    /// Nanoseconds (the recorder's clock: simulated time for episodes, CLOCK_MONOTONIC for sessions).
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// The schema of a channel.
#[derive(Debug, Clone, Copy)]
pub struct Schema<'a> {
    pub name: &'a str,
    pub encoding: &'a str,
    pub data: &'a [u8],
}

impl<'a> Schema<'a> {
    /// A wire-message schema: `name` is the header's wire type name (e.g. `r3dp.FrameHeader.v1`).
    pub fn wire(name: &'a str, description: &'a str) -> Self {
        Self {
            name,
            encoding: WIRE_SCHEMA_ENCODING,
            data: description.as_bytes(),
        }
    }
}

/// Writes an MCAP file atomically.
pub struct Writer {
    inner: Option<mcap::Writer<BufWriter<File>>>,
    partial: PathBuf,
    dest: PathBuf,
    channels: HashMap<String, u16>,
    sequence: u32,
}

impl Writer {
    /// Starts `dest` (written as `dest.partial` until [`Writer::finish`]).
    pub fn create(dest: &Path) -> Result<Self> {
        let mut partial = dest.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        let io = |source| Error::Io {
            path: partial.clone(),
            source,
        };
        if let Some(dir) = dest.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let file = File::create(&partial).map_err(io)?;
        let inner = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(3)
            .profile("r3dp")
            .create(BufWriter::new(file))
            .map_err(|source| Error::Write {
                path: partial.clone(),
                source,
            })?;
        Ok(Self {
            inner: Some(inner),
            partial,
            dest: dest.to_owned(),
            channels: HashMap::new(),
            sequence: 0,
        })
    }

    fn w(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.inner.as_mut().expect("writer used after finish")
    }

    fn err(&self, source: mcap::McapError) -> Error {
        Error::Write {
            path: self.partial.clone(),
            source,
        }
    }

    /// The id of `topic`, adding the channel (and its schema) on first use.
    pub fn channel(
        &mut self,
        topic: &str,
        schema: Schema<'_>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let r = (|| {
            let schema_id = self
                .w()
                .add_schema(schema.name, schema.encoding, schema.data)?;
            self.w()
                .add_channel(schema_id, topic, message_encoding, metadata)
        })();
        let id = r.map_err(|e| self.err(e))?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    /// Appends a message.
    pub fn write(&mut self, channel: u16, log_time: u64, data: &[u8]) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.sequence += 1;
        let r = self.w().write_to_known_channel(&header, data);
        r.map_err(|e| self.err(e))
    }

    /// Writes a metadata record (a named string map).
    pub fn metadata(&mut self, name: &str, values: BTreeMap<String, String>) -> Result<()> {
        let r = self.w().write_metadata(&mcap::records::Metadata {
            name: name.to_owned(),
            metadata: values,
        });
        r.map_err(|e| self.err(e))
    }

    /// Writes the summary, syncs and renames the file into place.
    /// On any failure (a full disk while the summary is written, say) the partial file is removed.
    pub fn finish(mut self) -> Result<PathBuf> {
        let mut inner = self.inner.take().expect("finish called once");
        let result = (|| {
            inner.finish().map_err(|e| self.err(e))?;
            let io = |source| Error::Io {
                path: self.partial.clone(),
                source,
            };
            let mut buf = inner.into_inner();
            buf.flush().map_err(io)?;
            let file = buf.into_inner().map_err(|e| io(e.into_error()))?;
            file.sync_all().map_err(io)?;
            drop(file);
            std::fs::rename(&self.partial, &self.dest).map_err(io)?;
            Ok(self.dest.clone())
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&self.partial);
        }
        result
    }
}

impl Drop for Writer {
    /// An unfinished recording is removed, never left behind under any name.
    fn drop(&mut self) {
        if self.inner.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

/// Everything in one MCAP file.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub path: PathBuf,
    pub channels: BTreeMap<u16, Channel>,
    /// In file order (log order for files this crate writes).
    pub messages: Vec<Message>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Recording {
    /// Reads and checks `path`: magic, every record, every chunk (CRC and decompression), the footer.
    pub fn read(path: &Path) -> Result<Self> {
        let (mut src, len) = open(path)?;
        Ok(walk(path, &mut src, len, |_, _| false)?.0)
    }

    /// Parses an in-memory MCAP file; `path` is for messages.
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self> {
        Ok(walk(path, &mut &bytes[..], bytes.len() as u64, |_, _| false)?.0)
    }

    /// The channel named `topic`.
    pub fn channel(&self, topic: &str) -> Option<&Channel> {
        self.channels.values().find(|c| c.topic == topic)
    }

    /// Messages on `topic`, in file order.
    pub fn on<'a>(&'a self, topic: &str) -> impl Iterator<Item = &'a Message> + 'a {
        let id = self.channel(topic).map(|c| c.id);
        self.messages.iter().filter(move |m| Some(m.channel) == id)
    }
}

/// The first message on `topic` of the MCAP file at `path`, without reading the rest of the file:
/// records are read and checked (chunk CRC and decompression included) only up to that message.
/// `Ok(None)`: the whole file was read and checked and has no message on `topic`. The message is
/// returned as recorded (no decoding of its data).
pub fn first_message(path: &Path, topic: &str) -> Result<Option<Message>> {
    let (mut src, len) = open(path)?;
    let (mut rec, stopped) = walk(path, &mut src, len, |channels, rec| {
        rec.messages.last().is_some_and(|m| {
            channels
                .iter()
                .any(|c| c.id == m.channel && c.topic == topic)
        })
    })?;
    Ok(if stopped {
        rec.messages.pop()
    } else {
        rec.on(topic).next().cloned()
    })
}

/// A buffered reader of `path` and the file's length.
fn open(path: &Path) -> Result<(std::io::BufReader<File>, u64)> {
    let io = |source| Error::Io {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    Ok((std::io::BufReader::with_capacity(1 << 16, file), len))
}

/// Reads the `len` bytes of an MCAP file from `src`, front to back, checking every record, and
/// collects what it holds. After each record `stop(channels seen so far, recording so far)` may end
/// the walk early: then the result is what was read until there (`true`), not checked further.
fn walk<R: Read>(
    path: &Path,
    src: &mut R,
    len: u64,
    mut stop: impl FnMut(&[mcap::records::Channel], &Recording) -> bool,
) -> Result<(Recording, bool)> {
    let magic = mcap::MAGIC;
    let corrupt = |offset: u64, what: String| Error::Corrupt {
        path: path.to_owned(),
        offset,
        what,
    };
    let truncated = |what: String| Error::Truncated {
        path: path.to_owned(),
        len,
        what,
    };
    let io = |source| Error::Io {
        path: path.to_owned(),
        source,
    };
    // Reads exactly `n` bytes (`n` is at most what the file has left) into `buf`.
    let read = |src: &mut R, n: u64, buf: &mut Vec<u8>| -> Result<()> {
        buf.clear();
        let got = src.by_ref().take(n).read_to_end(buf).map_err(io)?;
        if got as u64 == n {
            Ok(())
        } else {
            Err(io(std::io::ErrorKind::UnexpectedEof.into()))
        }
    };
    let mut buf = Vec::new();
    if len < magic.len() as u64 {
        return Err(truncated("shorter than the MCAP magic".into()));
    }
    read(src, magic.len() as u64, &mut buf)?;
    if buf != magic {
        return Err(corrupt(0, "not an MCAP file (bad magic)".into()));
    }
    let mut rec = Recording {
        path: path.to_owned(),
        ..Default::default()
    };
    let mut schemas = Schemas::new();
    let mut pending: Vec<mcap::records::Channel> = Vec::new();
    let mut stopped = false;
    let mut at = magic.len() as u64;
    'records: loop {
        if len - at < 9 {
            return Err(truncated(format!(
                "record header at byte offset {at} is cut off (no footer)"
            )));
        }
        read(src, 9, &mut buf)?;
        let op = buf[0];
        let n = u64::from_le_bytes(buf[1..9].try_into().expect("8 bytes"));
        let remain = len - at - 9;
        if n > remain {
            return Err(truncated(format!(
                "record at byte offset {at} (opcode {op:#04x}) claims {n} bytes, {remain} remain"
            )));
        }
        read(src, n, &mut buf)?;
        let end = at + 9 + n;
        let record = mcap::read::parse_record(op, &buf)
            .map_err(|e| corrupt(at, format!("record opcode {op:#04x}: {e}")))?;
        use mcap::records::Record as R;
        match record {
            R::Footer(_) => {
                let closing = len - end >= magic.len() as u64 && {
                    let mut tail = Vec::new();
                    read(src, magic.len() as u64, &mut tail)?;
                    tail == magic
                };
                if !closing {
                    return Err(truncated(format!(
                        "no closing magic after the footer at byte offset {at}"
                    )));
                }
                break;
            }
            R::Chunk { header, data } => {
                let inner = decompress_chunk(&header, &data)
                    .map_err(|what| corrupt(at, format!("chunk: {what}")))?;
                let mut k = 0;
                while k < inner.len() {
                    let (op, body, next) = next_record(&inner, k).map_err(|what| {
                        corrupt(at, format!("inside the chunk at {k} of its data: {what}"))
                    })?;
                    let r = mcap::read::parse_record(op, body).map_err(|e| {
                        corrupt(
                            at,
                            format!("record {op:#04x} at {k} of the chunk's data: {e}"),
                        )
                    })?;
                    collect(r, &mut schemas, &mut pending, &mut rec);
                    if stop(&pending, &rec) {
                        stopped = true;
                        break 'records;
                    }
                    k = next;
                }
            }
            r => {
                collect(r, &mut schemas, &mut pending, &mut rec);
                if stop(&pending, &rec) {
                    stopped = true;
                    break 'records;
                }
            }
        }
        at = end;
    }
    for c in pending {
        let (schema_name, schema_encoding, schema_data) =
            schemas.get(&c.schema_id).cloned().unwrap_or_default();
        rec.channels.insert(
            c.id,
            Channel {
                id: c.id,
                topic: c.topic,
                message_encoding: c.message_encoding,
                schema_name,
                schema_encoding,
                schema_data,
                metadata: c.metadata,
            },
        );
    }
    if !stopped
        && let Some(m) = rec
            .messages
            .iter()
            .find(|m| !rec.channels.contains_key(&m.channel))
    {
        return Err(Error::UnknownChannel {
            path: path.to_owned(),
            channel: m.channel,
        });
    }
    Ok((rec, stopped))
}

type Schemas = HashMap<u16, (String, String, Vec<u8>)>;

/// The record at `at` of `buf` (a chunk's data): opcode, body and the offset after it, or why it does not fit.
fn next_record(buf: &[u8], at: usize) -> std::result::Result<(u8, &[u8], usize), String> {
    if at + 9 > buf.len() {
        return Err(format!(
            "record header at byte offset {at} is cut off (no footer)"
        ));
    }
    let op = buf[at];
    let len = u64::from_le_bytes(buf[at + 1..at + 9].try_into().expect("8 bytes"));
    let start = at + 9;
    usize::try_from(len)
        .ok()
        .and_then(|l| start.checked_add(l))
        .filter(|&e| e <= buf.len())
        .map(|end| (op, &buf[start..end], end))
        .ok_or_else(|| {
            format!(
                "record at byte offset {at} (opcode {op:#04x}) claims {len} bytes, {} remain",
                buf.len() - start
            )
        })
}

/// Largest chunk this reader inflates (the writer's chunks are a few MiB).
const MAX_CHUNK: u64 = 1 << 30;

/// Inflates a chunk and checks its size and CRC before any record in it is trusted (the mcap crate's
/// own chunk reader allocates whatever a corrupt length asks for).
fn decompress_chunk(
    h: &mcap::records::ChunkHeader,
    data: &[u8],
) -> std::result::Result<Vec<u8>, String> {
    if h.uncompressed_size > MAX_CHUNK {
        return Err(format!(
            "uncompressed size {} is implausible",
            h.uncompressed_size
        ));
    }
    let out = match h.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => {
            // Streamed, not `bulk::decompress(data, uncompressed_size)`: that allocates what the
            // (untrusted) header claims up front; this grows with what the data really inflates
            // to, and stops one byte past the claim.
            let mut out = Vec::new();
            zstd::stream::read::Decoder::with_buffer(data)
                .map_err(|e| format!("zstd: {e}"))?
                .take(h.uncompressed_size + 1)
                .read_to_end(&mut out)
                .map_err(|e| format!("zstd: {e}"))?;
            out
        }
        other => return Err(format!("unsupported compression {other:?}")),
    };
    if out.len() as u64 != h.uncompressed_size {
        return Err(format!(
            "inflated to {} bytes, header says {}",
            out.len(),
            h.uncompressed_size
        ));
    }
    if h.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&out);
        if crc != h.uncompressed_crc {
            return Err(format!(
                "CRC {crc:08x} does not match the recorded {:08x}",
                h.uncompressed_crc
            ));
        }
    }
    Ok(out)
}

fn collect(
    r: mcap::records::Record<'_>,
    schemas: &mut Schemas,
    pending: &mut Vec<mcap::records::Channel>,
    rec: &mut Recording,
) {
    use mcap::records::Record as R;
    match r {
        R::Schema { header, data } => {
            schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
        }
        R::Channel(c) => pending.push(c),
        R::Message { header, data } => rec.messages.push(Message {
            channel: header.channel_id,
            sequence: header.sequence,
            log_time: header.log_time,
            data: data.into_owned(),
        }),
        R::Metadata(m) => {
            rec.metadata.insert(m.name, m.metadata);
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(dir: &Path) -> PathBuf {
        let path = dir.join("a.mcap");
        let mut w = Writer::create(&path).unwrap();
        let ch = w
            .channel(
                "/frames",
                Schema::wire("r3dp.Test.v1", "u32 id"),
                WIRE_ENCODING,
                &BTreeMap::new(),
            )
            .unwrap();
        for i in 0..50u32 {
            let data: Vec<u8> = (0..4000)
                .map(|k| ((k as u32 * 7 + i) % 251) as u8)
                .collect();
            w.write(ch, u64::from(i) * 100, &data).unwrap();
        }
        w.metadata("episode", BTreeMap::from([("seed".into(), "3".into())]))
            .unwrap();
        assert!(!path.exists(), "final name appears only after finish");
        w.finish().unwrap();
        path
    }

    #[test]
    fn round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = sample(dir.path());
        let r = Recording::read(&path).unwrap();
        let msgs: Vec<_> = r.on("/frames").collect();
        assert_eq!(msgs.len(), 50);
        assert_eq!(msgs[7].log_time, 700);
        assert_eq!(msgs[7].data[3], 28);
        assert_eq!(r.channel("/frames").unwrap().schema_name, "r3dp.Test.v1");
        assert_eq!(r.metadata["episode"]["seed"], "3");
    }

    #[test]
    fn an_abandoned_writer_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.mcap");
        let w = Writer::create(&path).unwrap();
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn truncation_and_corruption_name_the_file_and_offset() {
        let dir = tempfile::tempdir().unwrap();
        let path = sample(dir.path());
        let bytes = std::fs::read(&path).unwrap();
        for cut in [3, 20, bytes.len() / 2, bytes.len() - 3] {
            let e = Recording::parse(&path, &bytes[..cut])
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("a.mcap") && e.contains("truncated"),
                "{cut}: {e}"
            );
        }
        let mut bad = bytes.clone();
        bad[0] = b'X';
        let e = Recording::parse(&path, &bad).unwrap_err().to_string();
        assert!(
            e.contains("byte offset 0") && e.contains("bad magic"),
            "{e}"
        );
        // Flip bytes inside the first chunk's compressed data: the chunk CRC or zstd must catch it.
        let mut bad = bytes.clone();
        let header_len = u64::from_le_bytes(bad[9..17].try_into().unwrap()) as usize;
        let first_chunk = 8 + 9 + header_len;
        assert_eq!(
            bad[first_chunk], 0x06,
            "the first record after the header is a chunk"
        );
        let mid = first_chunk + 200;
        for b in &mut bad[mid..mid + 16] {
            *b ^= 0x5a;
        }
        let e = Recording::parse(&path, &bad).unwrap_err().to_string();
        assert!(e.contains("corrupt MCAP at byte offset"), "{e}");
    }

    /// The byte offset a reader error reports (`… byte offset N …`), if any.
    fn reported_offset(e: &str) -> Option<u64> {
        let (_, rest) = e.split_once("byte offset ")?;
        let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
        digits.parse().ok()
    }

    #[test]
    fn every_single_byte_corruption_reads_cleanly_or_names_the_file_and_offset() {
        let dir = tempfile::tempdir().unwrap();
        let path = sample(dir.path());
        let bytes = std::fs::read(&path).unwrap();
        let name = path.display().to_string();
        let (mut ok, mut errors) = (0, 0);
        for i in (0..bytes.len()).step_by(7) {
            for flip in [0x01u8, 0x80, 0xff] {
                let mut bad = bytes.clone();
                bad[i] ^= flip;
                // Either still readable or a clean error: never a panic or an abort, and an error
                // says which file and where.
                match Recording::parse(&path, &bad) {
                    Ok(_) => ok += 1,
                    Err(e) => {
                        errors += 1;
                        let e = e.to_string();
                        assert!(
                            e.contains(&name),
                            "byte {i} ^ {flip:#04x}: no file name: {e}"
                        );
                        let at = reported_offset(&e).unwrap_or_else(|| {
                            panic!("byte {i} ^ {flip:#04x}: no byte offset: {e}")
                        });
                        assert!(
                            at < bytes.len() as u64,
                            "byte {i} ^ {flip:#04x}: offset {at} is past the end: {e}"
                        );
                    }
                }
            }
        }
        // The check has teeth: most flips are caught (the chunk CRC covers the messages).
        assert!(errors > ok, "{errors} errors, {ok} clean reads");
        assert!(reported_offset("x: corrupt MCAP at byte offset 17: y") == Some(17));
        assert!(reported_offset("x: unknown channel id 3").is_none());
    }

    #[test]
    fn first_message_stops_at_the_topic_and_agrees_with_a_full_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("two.mcap");
        let mut w = Writer::create(&path).unwrap();
        let schema = Schema::wire("r3dp.Test.v1", "u32 id");
        let a = w
            .channel("/a", schema, WIRE_ENCODING, &BTreeMap::new())
            .unwrap();
        let b = w
            .channel("/b", schema, WIRE_ENCODING, &BTreeMap::new())
            .unwrap();
        w.channel("/empty", schema, WIRE_ENCODING, &BTreeMap::new())
            .unwrap();
        for i in 0..20u64 {
            w.write(a, i, &[1, i as u8]).unwrap();
            if i >= 5 {
                w.write(b, i, &[2, i as u8]).unwrap();
            }
        }
        w.finish().unwrap();
        let full = Recording::read(&path).unwrap();
        for topic in ["/a", "/b"] {
            let m = first_message(&path, topic).unwrap().unwrap();
            assert_eq!(Some(&m), full.on(topic).next(), "{topic}");
        }
        assert_eq!(first_message(&path, "/b").unwrap().unwrap().data, [2, 5]);
        assert_eq!(first_message(&path, "/empty").unwrap(), None);
        assert_eq!(first_message(&path, "/nowhere").unwrap(), None);
        // It reads only as far as it needs: a file cut after the first chunk still gives `/a`'s
        // first message, while a full read reports the truncation.
        let sample = sample(dir.path());
        let bytes = std::fs::read(&sample).unwrap();
        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() - 40]).unwrap();
        let m = first_message(&cut, "/frames").unwrap().unwrap();
        assert_eq!((m.log_time, m.data.len()), (0, 4000));
        let e = first_message(&cut, "/nowhere").unwrap_err().to_string();
        assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
        let e = first_message(&dir.path().join("missing.mcap"), "/a")
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.mcap"), "{e}");
    }
}
