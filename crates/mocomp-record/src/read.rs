//! Reading recordings back: [`open`], [`Recording::read`] and the run's
//! metadata. Every length a file declares is capped and checked before
//! the `mcap` crate's parser allocates it, and a panic of the reader is a
//! "corrupt recording" error: a hostile or damaged file is a bad file,
//! never an abort.

use crate::{topics, B5Record, BscanPolicy, RecordError, RunInfo};
use mcap::records::Record;
use mocomp_core::{B5Scan, BScan};
use mocomp_loop::{LoopEvent, TrialStart};
use mocomp_ros::msg::Image;
use mocomp_ros::RosMessage;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// One thing read back from a recording, in file order.
#[derive(Debug, Clone)]
pub enum Item {
    TrialStart(TrialStart),
    /// A B5-scan (`trial`, scan) with the images recorded of it.
    Scan(usize, Box<RecordedScan>),
    Event(LoopEvent),
}

/// A B5-scan as recorded: its times and the B-scans the recording's
/// [`BscanPolicy`] kept.
#[derive(Debug, Clone)]
pub struct RecordedScan {
    /// The B5-scan; its `bscans` are the recorded ones only (all of them
    /// under [`BscanPolicy::All`]), in the order of `images`. `t_bscan_s`
    /// has every B-scan's time.
    pub scan: B5Scan,
    /// Which B-scans `scan.bscans` are (indices into `scan.t_bscan_s`).
    pub images: Vec<usize>,
}

impl RecordedScan {
    /// Every B-scan was recorded: the scan can be measured again.
    pub fn is_whole(&self) -> bool {
        self.images.len() == self.scan.t_bscan_s.len()
            && self.images.iter().enumerate().all(|(i, &b)| i == b)
    }

    /// The whole B5-scan, if every B-scan was recorded.
    pub fn whole(&self) -> Option<&B5Scan> {
        self.is_whole().then_some(&self.scan)
    }
}

/// A recording opened for reading.
pub struct Recording {
    path: PathBuf,
    map: memmap2::Mmap,
}

/// How reading a recording ended.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadEnd {
    /// The file has its summary and footer (a clean stop).
    pub complete: bool,
    /// Why reading stopped early (a cut file), if it did.
    pub cut: Option<String>,
    pub messages: u64,
}

/// Opens a recording.
pub fn open(path: &Path) -> Result<Recording, RecordError> {
    let err = |what: String| RecordError::Read {
        path: path.to_path_buf(),
        what,
    };
    let f = File::open(path).map_err(|e| err(e.to_string()))?;
    // Safety: the file is only read; a concurrent writer could change it
    // under us, which at worst yields a parse error.
    let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| err(e.to_string()))?;
    if map.len() < 8 || &map[..8] != b"\x89MCAP0\r\n" {
        return Err(err("not an MCAP file (bad magic)".into()));
    }
    check_chunks(&map).map_err(err)?;
    Ok(Recording {
        path: path.to_path_buf(),
        map,
    })
}

/// Largest uncompressed chunk a recording may declare (ours hold one
/// B5-scan, ~5 MB): the `mcap` reader allocates a chunk's declared size
/// before decompressing it, so a corrupt size would abort the process.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Every complete chunk's declared uncompressed size within
/// [`MAX_CHUNK_BYTES`] (a scan of the records without decompressing; a cut
/// file's partial end is left to the reader, which reports the cut).
fn check_chunks(map: &[u8]) -> Result<(), String> {
    caught(|| {
        let mut raw = RawRecords::new(
            map,
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_emit_chunks(true)
                .with_record_length_limit(map.len()),
        );
        // A chunk: start and end times, then the uncompressed size (u64 LE
        // at bytes 16..24). Nothing is parsed.
        let chunk_size = |opcode: u8, data: &[u8]| -> Result<(), String> {
            if opcode != mcap::records::op::CHUNK {
                return Ok(());
            }
            let Some(b) = data.get(16..24) else {
                return Err("a chunk record cut short (a corrupt recording)".to_string());
            };
            let mut a = [0u8; 8];
            a.copy_from_slice(b);
            let size = u64::from_le_bytes(a);
            if size > MAX_CHUNK_BYTES {
                return Err(format!(
                    "a chunk declares {size} bytes uncompressed, over the {MAX_CHUNK_BYTES}-byte cap (a corrupt recording)"
                ));
            }
            Ok(())
        };
        while let Some(Ok(checked)) = raw.next_with(chunk_size) {
            checked?;
        }
        Ok(())
    })
    .and_then(|r| r)
}

/// Whether a record of `data` whose fields are, from `skip` bytes on,
/// `strings` length-prefixed strings then a string-to-string map (a u32
/// byte length, then key/value strings) has every length within the record.
fn fields_fit(data: &[u8], skip: usize, strings: usize) -> bool {
    let u32_at = |p: usize| -> Option<usize> {
        let b = data.get(p..p.checked_add(4)?)?;
        Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    // A length-prefixed field at `p` ending by `end`: where the next starts.
    let field = |p: usize, end: usize| -> Option<usize> {
        let n = u32_at(p)?;
        let next = p.checked_add(4)?.checked_add(n)?;
        (next <= end).then_some(next)
    };
    let mut p = skip;
    for _ in 0..strings {
        match field(p, data.len()) {
            Some(next) => p = next,
            None => return false,
        }
    }
    let Some(map_end) = field(p, data.len()) else {
        return false;
    };
    let mut q = p + 4;
    while q < map_end {
        match field(q, map_end).and_then(|v| field(v, map_end)) {
            Some(next) => q = next,
            None => return false,
        }
    }
    true
}

/// The raw records of a mapped MCAP file through the `mcap` crate's
/// sans-io reader: each record's opcode and bytes, nothing parsed.
struct RawRecords<'a> {
    buf: &'a [u8],
    reader: mcap::sans_io::LinearReader,
}

impl<'a> RawRecords<'a> {
    fn new(buf: &'a [u8], options: mcap::sans_io::LinearReaderOptions) -> Self {
        RawRecords {
            buf,
            reader: mcap::sans_io::LinearReader::new_with_options(options),
        }
    }

    /// `f` of the next record's opcode and bytes (`None` at the end).
    fn next_with<R>(&mut self, f: impl FnOnce(u8, &[u8]) -> R) -> Option<mcap::McapResult<R>> {
        loop {
            match self.reader.next_event()? {
                Ok(mcap::sans_io::LinearReadEvent::ReadRequest(need)) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                }
                Ok(mcap::sans_io::LinearReadEvent::Record { data, opcode }) => {
                    return Some(Ok(f(opcode, data)))
                }
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// The records of a mapped MCAP file, chunks unpacked, as the `mcap`
/// crate's `ChunkFlattener` yields them but with every record's length
/// capped at [`MAX_CHUNK_BYTES`] (the flattener reserves whatever length a
/// record inside a chunk declares, so a corrupt one aborts the process),
/// and only the records the reader uses parsed, each once its length
/// prefixes fit the record (the parser allocates what a prefix declares).
struct Records<'a>(RawRecords<'a>);

impl<'a> Records<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Records(RawRecords::new(
            buf,
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_record_length_limit(MAX_CHUNK_BYTES as usize),
        ))
    }
}

impl Iterator for Records<'_> {
    type Item = mcap::McapResult<Record<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let parsed = self.0.next_with(|opcode, data| {
                let fits = match opcode {
                    mcap::records::op::FOOTER | mcap::records::op::MESSAGE => true,
                    mcap::records::op::CHANNEL => fields_fit(data, 4, 2),
                    mcap::records::op::METADATA => fields_fit(data, 0, 1),
                    _ => return None,
                };
                Some(if fits {
                    mcap::parse_record(opcode, data).map(|r| r.into_owned())
                } else {
                    Err(mcap::McapError::UnexpectedEof)
                })
            });
            match parsed? {
                Ok(Some(r)) => return Some(r),
                Ok(None) => continue,
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// `f`, with a panic of the reader (its length arithmetic on a corrupt
/// record) as an error: a bad file, not a crash.
fn caught<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        format!(
            "corrupt recording (reading it panicked: {})",
            panic_text(&p)
        )
    })
}

/// What a caught panic said.
fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic".into())
}

#[derive(Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum TrialRecord {
    TrialStart(TrialStart),
}

impl Recording {
    fn err(&self, what: String) -> RecordError {
        RecordError::Read {
            path: self.path.clone(),
            what,
        }
    }

    /// The `mocomp` metadata record.
    fn metadata(&self) -> Result<BTreeMap<String, String>, RecordError> {
        caught(|| self.metadata_inner()).unwrap_or_else(|e| Err(self.err(e)))
    }

    fn metadata_inner(&self) -> Result<BTreeMap<String, String>, RecordError> {
        for r in Records::new(&self.map) {
            match r {
                Ok(Record::Metadata(m)) if m.name == "mocomp" => return Ok(m.metadata),
                Ok(_) => {}
                Err(e) => return Err(self.err(format!("no `mocomp` metadata before {e}"))),
            }
        }
        Err(self.err("no `mocomp` metadata record (not a mocomp recording?)".into()))
    }

    /// The run's metadata.
    pub fn info(&self) -> Result<RunInfo, RecordError> {
        let m = self.metadata()?;
        let get = |k: &str| m.get(k).cloned().unwrap_or_default();
        Ok(RunInfo {
            source: get("source"),
            config_toml: get("config_toml"),
        })
    }

    /// Which B-scans the recording stores (metadata `bscans`; recordings
    /// without it stored all).
    pub fn bscan_policy(&self) -> Result<BscanPolicy, RecordError> {
        match self.metadata()?.get("bscans") {
            None => Ok(BscanPolicy::All),
            Some(s) => BscanPolicy::from_name(s)
                .ok_or_else(|| self.err(format!("unknown B-scan policy `{s}` in the metadata"))),
        }
    }

    /// Reads everything in file order, handing each item to `f`. A cut file
    /// is read up to its last complete chunk; the return value says so.
    pub fn read(
        &self,
        f: &mut dyn FnMut(Item) -> Result<(), RecordError>,
    ) -> Result<ReadEnd, RecordError> {
        // A panic of `f` is reported the same way as the reader's.
        caught(|| self.read_inner(f)).unwrap_or_else(|e| Err(self.err(e)))
    }

    fn read_inner(
        &self,
        f: &mut dyn FnMut(Item) -> Result<(), RecordError>,
    ) -> Result<ReadEnd, RecordError> {
        let it = Records::new(&self.map);
        let mut topics: BTreeMap<u16, String> = BTreeMap::new();
        let mut images: Vec<BScan> = Vec::new();
        let mut end = ReadEnd {
            complete: false,
            cut: None,
            messages: 0,
        };
        for r in it {
            let r = match r {
                Ok(r) => r,
                Err(e) => {
                    end.cut = Some(e.to_string());
                    break;
                }
            };
            match r {
                Record::Channel(c) => {
                    topics.insert(c.id, c.topic.clone());
                }
                Record::Footer(_) => end.complete = true,
                Record::Message { header, data } => {
                    end.messages += 1;
                    let topic = topics.get(&header.channel_id).map(String::as_str);
                    match topic {
                        Some(topics::IMAGE) => {
                            let img =
                                Image::from_bytes(&data).map_err(|e| self.err(e.to_string()))?;
                            images.push(image_to_bscan(&img).map_err(|e| self.err(e))?);
                        }
                        Some(topics::B5SCAN) => {
                            let b: B5Record = serde_json::from_slice(&data)
                                .map_err(|e| self.err(format!("bad {}: {e}", topics::B5SCAN)))?;
                            let n = b.t_bscan_s.len();
                            let kept = b.images.unwrap_or_else(|| (0..n).collect());
                            if kept.iter().any(|&i| i >= n) || kept.windows(2).any(|w| w[0] >= w[1])
                            {
                                return Err(self.err(format!(
                                    "B5-scan {}: images {kept:?} are not increasing indices of its {n} B-scans",
                                    b.seq
                                )));
                            }
                            if images.len() != kept.len() {
                                return Err(self.err(format!(
                                    "B5-scan {} has {} images, expected {}",
                                    b.seq,
                                    images.len(),
                                    kept.len()
                                )));
                            }
                            let scan = B5Scan {
                                seq: b.seq,
                                t_start_s: b.t_start_s,
                                t_end_s: b.t_end_s,
                                t_bscan_s: b.t_bscan_s,
                                bscans: std::mem::take(&mut images),
                                truth: None,
                            };
                            f(Item::Scan(
                                b.trial,
                                Box::new(RecordedScan { scan, images: kept }),
                            ))?;
                        }
                        Some(topics::LOOP) => {
                            if let Ok(e) = serde_json::from_slice::<LoopEvent>(&data) {
                                f(Item::Event(e))?;
                            } else {
                                let TrialRecord::TrialStart(t) = serde_json::from_slice(&data)
                                    .map_err(|e| self.err(format!("bad {}: {e}", topics::LOOP)))?;
                                f(Item::TrialStart(t))?;
                            }
                        }
                        _ => {}
                    }
                }
                _ => {}
            }
        }
        Ok(end)
    }
}

/// A mono8 (or mono16 / 32FC1, scaled to 8 bits) image as a B-scan; mono16
/// keeps its top 8 bits.
pub fn image_to_bscan(img: &Image) -> Result<BScan, String> {
    let (w, h, px) = (
        img.width as usize,
        img.height as usize,
        img.to_gray8(8).map_err(|e| e.to_string())?,
    );
    BScan::from_row_major(w, h, &px).map_err(|e| e.to_string())
}
