//! Writing recordings: MCAP files in a directory, rotated by size and duration, flushed
//! chunk by chunk (see the crate's contract).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use mcap::records::MessageHeader;
use mcap::{WriteOptions, Writer};

use crate::views::View;
use crate::{channel_topic, codec, Captured, Payload};

/// How chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    Zstd,
    None,
}

/// What a [`RecordingWriter`] does.
#[derive(Debug, Clone)]
pub struct RecordingOptions {
    /// Where the files go (made if missing).
    pub dir: PathBuf,
    /// Start of every file's name (`<prefix>-<UTC start>-<index>.mcap`).
    pub file_prefix: String,
    /// A file is closed and the next opened past this size, bytes.
    pub rotate_bytes: u64,
    /// … or this long after it was opened, ns.
    pub rotate_ns: u64,
    /// A chunk is written at least this often, ns: what a SIGKILL can lose.
    pub flush_ns: u64,
    pub compression: Compression,
    /// Also write the standard ROS 2 views of `imu`, `mocap` and `estimate`.
    pub ros_views: bool,
    /// Metadata records written at the start of every file (name, key–value pairs).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Write this one file instead (no rotation; `dir` and `file_prefix` unused).
    pub single_file: Option<PathBuf>,
}

impl RecordingOptions {
    /// One file at `path`, never rotated, flushed every second (an offline run's log).
    pub fn single_file(path: &Path, metadata: Vec<(String, BTreeMap<String, String>)>) -> Self {
        Self {
            dir: path.parent().map_or_else(PathBuf::new, Path::to_path_buf),
            file_prefix: String::new(),
            rotate_bytes: u64::MAX,
            rotate_ns: u64::MAX,
            flush_ns: 1_000_000_000,
            compression: Compression::Zstd,
            ros_views: true,
            metadata,
            single_file: Some(path.to_path_buf()),
        }
    }
}

/// The losses of one topic, since the recorder started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TopicLosses {
    /// Samples taken from the subscriber.
    pub received: u64,
    /// Samples the publisher sent that the subscriber never delivered (sequence gaps).
    pub lost_in_gaps: u64,
    /// Received, then dropped because the writer was behind.
    pub queue_drops: u64,
    /// Received, then not written because the file could not be.
    pub unwritten: u64,
}

/// Losses by topic.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Losses(pub BTreeMap<&'static str, TopicLosses>);

impl Losses {
    pub fn topic(&mut self, name: &'static str) -> &mut TopicLosses {
        self.0.entry(name).or_default()
    }

    /// The sums over every topic.
    pub fn total(&self) -> TopicLosses {
        self.0
            .values()
            .fold(TopicLosses::default(), |a, t| TopicLosses {
                received: a.received + t.received,
                lost_in_gaps: a.lost_in_gaps + t.lost_in_gaps,
                queue_drops: a.queue_drops + t.queue_drops,
                unwritten: a.unwritten + t.unwritten,
            })
    }

    /// As an MCAP metadata map: `<topic>.<counter>` and `total.<counter>`.
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |name: &str, t: &TopicLosses| {
            m.insert(format!("{name}.received"), t.received.to_string());
            m.insert(format!("{name}.lost_in_gaps"), t.lost_in_gaps.to_string());
            m.insert(format!("{name}.queue_drops"), t.queue_drops.to_string());
            m.insert(format!("{name}.unwritten"), t.unwritten.to_string());
        };
        for (name, t) in &self.0 {
            put(name, t);
        }
        put("total", &self.total());
        m
    }
}

/// The name of the losses' metadata record.
pub const LOSSES_METADATA: &str = "quadstate.losses";

#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot create {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("writing {path} failed: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
}

/// A file that counts what is written to it.
struct CountingFile {
    file: File,
    written: Arc<AtomicU64>,
}

impl Write for CountingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.written.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for CountingFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

struct OpenFile {
    path: PathBuf,
    mcap: Writer<BufWriter<CountingFile>>,
    written: Arc<AtomicU64>,
    opened_ns: u64,
    flushed_ns: u64,
    channels: HashMap<&'static str, u16>,
    views: [Option<u16>; 3],
}

/// Writes [`Captured`] samples to rotating MCAP files. The caller's clock drives flushing
/// and rotation ([`RecordingWriter::tick`]); nothing here reads a clock.
pub struct RecordingWriter {
    opts: RecordingOptions,
    open: Option<OpenFile>,
    files: u64,
    /// Samples in the chunk being built (not on disk yet).
    pending: u64,
    /// Samples whose chunk reached the file.
    committed: u64,
    /// Samples lost with a file given up (their chunk never reached it).
    lost: u64,
    closed: Vec<PathBuf>,
    buf: Vec<u8>,
    /// UTC seconds of the first file (the name's stamp; later files add their index).
    start_unix_s: u64,
}

impl RecordingWriter {
    /// `start_unix_s`: the wall-clock second the recording starts (in every file's name).
    pub fn new(opts: RecordingOptions, start_unix_s: u64) -> Self {
        Self {
            opts,
            open: None,
            files: 0,
            pending: 0,
            committed: 0,
            lost: 0,
            closed: Vec::new(),
            buf: Vec::with_capacity(1024),
            start_unix_s,
        }
    }

    /// Files opened so far.
    pub fn files(&self) -> u64 {
        self.files
    }

    /// Samples on disk: their chunk was written to the file (flushed to the OS).
    pub fn committed(&self) -> u64 {
        self.committed
    }

    /// Samples lost after [`RecordingWriter::write`] took them: their file failed before
    /// their chunk was on disk.
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// The file being written.
    pub fn current_path(&self) -> Option<&Path> {
        self.open.as_ref().map(|o| o.path.as_path())
    }

    /// Files closed so far, in order.
    pub fn closed(&self) -> &[PathBuf] {
        &self.closed
    }

    fn open_next(&mut self, now_ns: u64) -> Result<&mut OpenFile, WriteError> {
        let path = match &self.opts.single_file {
            Some(p) => p.clone(),
            None => self.opts.dir.join(format!(
                "{}-{}-{:04}.mcap",
                self.opts.file_prefix,
                civil_utc(self.start_unix_s),
                self.files
            )),
        };
        let create = |e| WriteError::Create {
            path: path.clone(),
            source: e,
        };
        if !self.opts.dir.as_os_str().is_empty() {
            std::fs::create_dir_all(&self.opts.dir).map_err(create)?;
        }
        // Never over an existing recording (a recorder restarted within the same second):
        // the next index instead.
        let mut path = path;
        let file = loop {
            let opened = if self.opts.single_file.is_some() {
                File::create(&path)
            } else {
                std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(&path)
            };
            match opened {
                Ok(f) => break f,
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    self.files += 1;
                    path = self.opts.dir.join(format!(
                        "{}-{}-{:04}.mcap",
                        self.opts.file_prefix,
                        civil_utc(self.start_unix_s),
                        self.files
                    ));
                }
                Err(e) => {
                    return Err(WriteError::Create {
                        path: path.clone(),
                        source: e,
                    })
                }
            }
        };
        self.files += 1;
        let written = Arc::new(AtomicU64::new(0));
        let sink = BufWriter::with_capacity(
            1 << 16,
            CountingFile {
                file,
                written: Arc::clone(&written),
            },
        );
        let mcap_err = |source| WriteError::Mcap {
            path: path.clone(),
            source,
        };
        let options = WriteOptions::new()
            .profile("ros2")
            .library(concat!("quadstate ", env!("CARGO_PKG_VERSION")))
            .compression(match self.opts.compression {
                Compression::Zstd => Some(mcap::Compression::Zstd),
                Compression::None => None,
            })
            .use_chunks(true)
            // Chunks built in memory and written whole: a killed recorder leaves the file at
            // a record boundary.
            .disable_seeking(true)
            .chunk_size(Some(8 << 20));
        let mut mcap = Writer::with_options(sink, options).map_err(mcap_err)?;
        for (name, map) in &self.opts.metadata {
            mcap.write_metadata(&mcap::records::Metadata {
                name: name.clone(),
                metadata: map.clone(),
            })
            .map_err(mcap_err)?;
        }
        self.open = Some(OpenFile {
            path,
            mcap,
            written,
            opened_ns: now_ns,
            flushed_ns: now_ns,
            channels: HashMap::new(),
            views: [None; 3],
        });
        self.open.as_mut().ok_or_else(|| unreachable_open())
    }

    /// Writes one sample (opening a file if none is open). On an error the file is given
    /// up (the next write opens a new one).
    pub fn write(&mut self, c: &Captured, now_ns: u64) -> Result<(), WriteError> {
        let result = self.write_inner(c, now_ns);
        match result {
            Ok(()) => self.pending += 1,
            Err(_) => {
                // This sample too: it never reached a chunk that can be written.
                self.lost += 1;
                self.abandon();
            }
        }
        result
    }

    fn write_inner(&mut self, c: &Captured, now_ns: u64) -> Result<(), WriteError> {
        if self.open.is_none() {
            self.open_next(now_ns)?;
        }
        let ros_views = self.opts.ros_views;
        let buf = std::mem::take(&mut self.buf);
        let Some(open) = self.open.as_mut() else {
            return Err(unreachable_open());
        };
        let mcap_err = |path: &Path, source| WriteError::Mcap {
            path: path.to_path_buf(),
            source,
        };
        let topic = c.payload.topic();
        let schema = c.payload.schema();
        let id = match open.channels.get(topic) {
            Some(id) => *id,
            None => {
                let s = open
                    .mcap
                    .add_schema(
                        &codec::message_name(schema),
                        "ros2msg",
                        codec::definition(schema).as_bytes(),
                    )
                    .map_err(|e| mcap_err(&open.path, e))?;
                let id = open
                    .mcap
                    .add_channel(s, &channel_topic(topic), "cdr", &BTreeMap::new())
                    .map_err(|e| mcap_err(&open.path, e))?;
                open.channels.insert(topic, id);
                id
            }
        };
        let h = c.payload.header();
        let header = MessageHeader {
            channel_id: id,
            sequence: h.seq as u32,
            log_time: c.rx_ns,
            publish_time: h.sent_ns,
        };
        let data = c.payload.encode_into(buf);
        open.mcap
            .write_to_known_channel(&header, &data)
            .map_err(|e| mcap_err(&open.path, e))?;
        let view = match c.payload {
            Payload::Imu(_) if ros_views => Some(View::Imu),
            Payload::Mocap(_) if ros_views => Some(View::Pose),
            Payload::Estimate(_) if ros_views => Some(View::Odometry),
            _ => None,
        };
        let Some(view) = view else {
            self.buf = data;
            return Ok(());
        };
        let data = match c.payload {
            Payload::Imu(s) => crate::views::imu(&s, data),
            Payload::Mocap(m) => crate::views::pose(&m, data),
            Payload::Estimate(e) => crate::views::odometry(&e, data),
            _ => data,
        };
        let slot = view as usize;
        let vid = match open.views[slot] {
            Some(id) => id,
            None => {
                let s = open
                    .mcap
                    .add_schema(view.type_name(), "ros2msg", view.definition().as_bytes())
                    .map_err(|e| mcap_err(&open.path, e))?;
                let id = open
                    .mcap
                    .add_channel(s, view.channel_topic(), "cdr", &BTreeMap::new())
                    .map_err(|e| mcap_err(&open.path, e))?;
                open.views[slot] = Some(id);
                id
            }
        };
        open.mcap
            .write_to_known_channel(
                &MessageHeader {
                    channel_id: vid,
                    ..header
                },
                &data,
            )
            .map_err(|e| mcap_err(&open.path, e))?;
        self.buf = data;
        let _ = now_ns;
        Ok(())
    }

    /// Flushes a chunk when one is due and rotates the file when it is big or old enough
    /// (closing it with `losses`).
    pub fn tick(&mut self, now_ns: u64, losses: &dyn Fn() -> Losses) -> Result<(), WriteError> {
        let Some(open) = self.open.as_mut() else {
            return Ok(());
        };
        let rotate = open.written.load(Ordering::Relaxed) >= self.opts.rotate_bytes
            || now_ns.saturating_sub(open.opened_ns) >= self.opts.rotate_ns;
        if rotate {
            return self.close(&losses()).map(|_| ());
        }
        if now_ns.saturating_sub(open.flushed_ns) >= self.opts.flush_ns {
            open.flushed_ns = now_ns;
            let path = open.path.clone();
            if let Err(source) = open.mcap.flush() {
                self.abandon();
                return Err(WriteError::Mcap { path, source });
            }
            self.committed += std::mem::take(&mut self.pending);
        }
        Ok(())
    }

    /// Whether the open file has samples not on disk yet.
    pub fn has_pending(&self) -> bool {
        self.pending > 0
    }

    /// Closes the open file (losses, summary, end magic); the next write opens a new one.
    pub fn close(&mut self, losses: &Losses) -> Result<Option<PathBuf>, WriteError> {
        let result = self.close_inner(losses);
        if result.is_err() {
            self.lost += std::mem::take(&mut self.pending);
        }
        result
    }

    fn close_inner(&mut self, losses: &Losses) -> Result<Option<PathBuf>, WriteError> {
        let Some(mut open) = self.open.take() else {
            return Ok(None);
        };
        let path = open.path.clone();
        let mcap_err = |source| WriteError::Mcap {
            path: path.clone(),
            source,
        };
        open.mcap
            .write_metadata(&mcap::records::Metadata {
                name: LOSSES_METADATA.into(),
                metadata: losses.to_metadata(),
            })
            .map_err(mcap_err)?;
        open.mcap.finish().map_err(mcap_err)?;
        let mut sink = open.mcap.into_inner();
        sink.flush().map_err(|e| mcap_err(mcap::McapError::Io(e)))?;
        self.committed += std::mem::take(&mut self.pending);
        self.closed.push(path.clone());
        Ok(Some(path))
    }

    /// Gives up the open file after an error (what was flushed stays readable).
    fn abandon(&mut self) {
        self.lost += std::mem::take(&mut self.pending);
        // Dropping the writer tries the summary once more; on a failed file that fails
        // at once, and the error is the one already reported.
        drop(self.open.take());
    }
}

fn unreachable_open() -> WriteError {
    WriteError::Create {
        path: PathBuf::new(),
        source: std::io::Error::other("no file open"),
    }
}

/// `YYYYMMDDTHHMMSSZ` of a Unix time (UTC, proleptic Gregorian).
pub fn civil_utc(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    // Days since 1970-01-01 to a civil date (the era algorithm of H. Hinnant's date notes).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Payload;

    #[test]
    fn unix_times_name_their_utc_date() {
        assert_eq!(civil_utc(0), "19700101T000000Z");
        assert_eq!(civil_utc(951_782_400), "20000229T000000Z");
        assert_eq!(civil_utc(1_797_590_096), "20261218T103456Z");
    }

    fn sample(seq: u64) -> Captured {
        Captured {
            rx_ns: seq * 1_000_000,
            payload: Payload::Imu(quadstate_messages::ImuSample {
                header: quadstate_messages::Header {
                    seq,
                    stamp_ns: seq * 1_000_000,
                    sent_ns: seq * 1_000_000,
                },
                ..Default::default()
            }),
        }
    }

    fn options(dir: &Path, rotate_bytes: u64, rotate_ns: u64) -> RecordingOptions {
        RecordingOptions {
            dir: dir.to_path_buf(),
            file_prefix: "t".into(),
            rotate_bytes,
            rotate_ns,
            flush_ns: 0,
            compression: Compression::Zstd,
            ros_views: false,
            metadata: Vec::new(),
            single_file: None,
        }
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qs-writer-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn files_rotate_by_size_and_by_age_each_complete_and_readable() {
        let dir = scratch("rotate");
        // Past 1 byte: every flushed chunk ends its file.
        let mut w = RecordingWriter::new(options(&dir, 1, u64::MAX), 0);
        for seq in 1..=3 {
            w.write(&sample(seq), seq).expect("write");
            w.tick(seq, &Losses::default).expect("tick");
        }
        assert_eq!(w.closed().len(), 3);
        for (k, path) in w.closed().iter().enumerate() {
            let r = crate::read(path).expect("reads");
            assert!(r.damage.is_none(), "{path:?}: {:?}", r.damage);
            assert_eq!(r.samples.len(), 1);
            assert_eq!(r.samples[0].payload.header().seq, k as u64 + 1);
            assert!(r.metadata.contains_key(LOSSES_METADATA));
        }
        assert_eq!(w.committed(), 3);
        // By age: a file older than rotate_ns is closed at the next tick.
        let dir2 = scratch("age");
        let mut w = RecordingWriter::new(options(&dir2, u64::MAX, 1_000), 0);
        w.write(&sample(1), 0).expect("write");
        w.tick(500, &Losses::default).expect("tick");
        assert!(w.closed().is_empty());
        w.tick(1_000, &Losses::default).expect("tick");
        assert_eq!(w.closed().len(), 1);
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_dir_all(&dir2);
    }

    #[test]
    fn a_new_file_never_replaces_an_existing_one() {
        let dir = scratch("exists");
        std::fs::create_dir_all(&dir).expect("dir");
        let taken = dir.join(format!("t-{}-0000.mcap", civil_utc(0)));
        std::fs::write(&taken, b"an earlier recording").expect("write");
        let mut w = RecordingWriter::new(options(&dir, u64::MAX, u64::MAX), 0);
        w.write(&sample(1), 0).expect("write");
        let path = w.close(&Losses::default()).expect("close").expect("a file");
        assert_ne!(path, taken);
        assert_eq!(
            std::fs::read(&taken).expect("kept"),
            b"an earlier recording"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn losses_sum_over_topics_in_the_metadata() {
        let mut l = Losses::default();
        l.topic("imu").received = 10;
        l.topic("imu").lost_in_gaps = 2;
        l.topic("mocap").queue_drops = 1;
        let m = l.to_metadata();
        assert_eq!(m.get("imu.lost_in_gaps").map(String::as_str), Some("2"));
        assert_eq!(m.get("total.received").map(String::as_str), Some("10"));
        assert_eq!(m.get("total.queue_drops").map(String::as_str), Some("1"));
    }
}
