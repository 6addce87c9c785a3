//! A short twin run recorded: every JSON message fits its channel's schema,
//! times are the run's clock plus the origin, chunks are zstd-compressed, a
//! cut file reads its complete chunks back bit-identical, and the Python
//! `mcap` reader decodes the JSON channels by field name; each B-scan policy
//! stores the images it says, and a recording without them replays to the
//! recorded commands bit for bit.

use mcap::records::Record;
use mocomp_experiment::{BuiltinSegmenters, ExperimentConfig, LoopEvent, LoopObserver};
use mocomp_experiment::{ReplayReport, Replayer, SegmenterConfig};
use mocomp_record::{
    schema, topics, BscanPolicy, Compression, Item, RecordOptions, Recorder, RunInfo,
};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const CONFIG: &str = r#"
name = "record-schema"
seed = 5
duration_s = 1.5
[motion]
kind = "sinusoid"
amplitude_um = 100.0
period_s = 5.0
phase_rad = 0.0
random_phase = true
[task]
kind = "hold_distance"
start_height_um = [100.0, 400.0]
warmup_s = 0.5
engage = "immediately"
[controller]
kind = "predictive"
[segmenter]
kind = "classical"
[pipeline]
stream_bscans = true
"#;

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("mocomp-record");
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Records the short run (plus one supervisor event) to `path`.
fn record(path: &Path, opts: &RecordOptions) {
    let cfg = ExperimentConfig::from_toml(CONFIG).unwrap();
    let info = RunInfo {
        source: "twin".into(),
        config_toml: cfg.to_toml(),
    };
    let mut r = Recorder::create_with(path, &info, opts).unwrap();
    mocomp_experiment::run_observed(&cfg, &BuiltinSegmenters, &mut r, &mut |_| {}).unwrap();
    r.event(&LoopEvent::Supervisor {
        trial: 0,
        t_s: 1.5,
        reason: "stale_data".into(),
    })
    .unwrap();
    r.finish().unwrap();
}

/// Every message: (topic, schema encoding, schema, log time, publish time,
/// data), and the chunks' compressions.
#[allow(clippy::type_complexity)]
fn messages(
    path: &Path,
) -> (
    Vec<(String, String, Vec<u8>, u64, u64, Vec<u8>)>,
    Vec<String>,
) {
    let bytes = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let s = m.channel.schema.as_ref().unwrap();
        out.push((
            m.channel.topic.clone(),
            s.encoding.clone(),
            s.data.to_vec(),
            m.log_time,
            m.publish_time,
            m.data.to_vec(),
        ));
    }
    let mut chunks = Vec::new();
    for r in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let Record::Chunk { header, .. } = r.unwrap() {
            chunks.push(header.compression.clone());
        }
    }
    (out, chunks)
}

fn json_type(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "boolean",
        Value::Number(n) if n.is_i64() || n.is_u64() => "integer",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

/// `v` fits `schema` structurally: its type is declared (an integer is also
/// a number), every key of an object is a declared property, recursively.
fn check(v: &Value, schema: &Value, at: &str) -> Result<(), String> {
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => return Err(format!("{at}: bad `type` in the schema")),
        };
        let vt = json_type(v);
        if !(types.contains(&vt) || (vt == "integer" && types.contains(&"number"))) {
            return Err(format!("{at}: {vt} {v}, the schema says {t}"));
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            return Err(format!("{at}: {v} is not one of {e:?}"));
        }
    }
    if let (Value::Object(o), Some(props)) = (v, schema.get("properties")) {
        for (k, x) in o {
            let Some(s) = props.get(k) else {
                return Err(format!("{at}: `{k}` is not a declared property"));
            };
            check(x, s, &format!("{at}.{k}"))?;
        }
    }
    if let (Value::Array(a), Some(items)) = (v, schema.get("items")) {
        for (i, x) in a.iter().enumerate() {
            check(x, items, &format!("{at}[{i}]"))?;
        }
    }
    Ok(())
}

#[test]
fn every_json_message_fits_its_schema_and_times_are_the_runs() {
    let path = tmp("schema.mcap");
    let origin = 1_700_000_000_000_000_000;
    record(
        &path,
        &RecordOptions {
            time_origin_ns: origin,
            ..RecordOptions::default()
        },
    );
    let (msgs, chunks) = messages(&path);
    assert!(
        !chunks.is_empty() && chunks.iter().all(|c| c == "zstd"),
        "{chunks:?}"
    );
    let mut per_topic: BTreeMap<String, usize> = BTreeMap::new();
    let mut events: BTreeMap<String, usize> = BTreeMap::new();
    for (topic, enc, schema_bytes, log, publish, data) in &msgs {
        *per_topic.entry(topic.clone()).or_default() += 1;
        assert_eq!(log, publish);
        // The run lasted a few seconds of simulated time from the origin.
        assert!(
            (origin..origin + 10_000_000_000).contains(log),
            "{topic}: log time {log}"
        );
        if enc != "jsonschema" {
            continue;
        }
        let s: Value = serde_json::from_slice(schema_bytes).unwrap();
        assert_eq!(
            s,
            serde_json::from_str::<Value>(schema::for_topic(topic).unwrap()).unwrap()
        );
        let v: Value = serde_json::from_slice(data).unwrap();
        if let Some(e) = v.get("event").and_then(Value::as_str) {
            *events.entry(e.to_string()).or_default() += 1;
        }
        if let Err(e) = check(&v, &s, topic) {
            panic!("{e}\nmessage: {v}");
        }
        // JSON times are the run's clock (no origin): what replay reads.
        if let Some(t) = v.get("t_s").and_then(Value::as_f64) {
            assert!((0.0..10.0).contains(&t), "{topic}: t_s {t}");
        }
    }
    for (_, topic, _) in schema::JSON_CHANNELS {
        assert!(
            per_topic.get(topic).is_some_and(|&n| n > 0),
            "{topic}: {per_topic:?}"
        );
    }
    for e in [
        "trial_start",
        "engage",
        "scan",
        "bscan",
        "tick",
        "supervisor",
    ] {
        assert!(events.contains_key(e), "no {e}: {events:?}");
    }
    let _ = std::fs::remove_file(&path);
}

/// A B5-scan read back: its seq and the row-major pixels of each image.
type ScanPixels = (u64, Vec<Vec<u8>>);

/// The B5-scans of a recording and how reading ended.
fn scans(path: &Path) -> (Vec<ScanPixels>, mocomp_record::ReadEnd) {
    let rec = mocomp_record::open(path).unwrap();
    let mut out = Vec::new();
    let end = rec
        .read(&mut |item| {
            if let Item::Scan(_, s) = item {
                let s = s.whole().expect("every B-scan recorded");
                let px = s
                    .bscans
                    .iter()
                    .map(|b| {
                        let mut v = Vec::new();
                        b.to_row_major(&mut v);
                        v
                    })
                    .collect();
                out.push((s.seq, px));
            }
            Ok(())
        })
        .unwrap();
    (out, end)
}

#[test]
fn compressed_and_raw_recordings_hold_the_same_scans_and_a_cut_one_its_complete_chunks() {
    let (raw, zst) = (tmp("raw.mcap"), tmp("zstd.mcap"));
    record(
        &raw,
        &RecordOptions {
            compression: Compression::None,
            ..RecordOptions::default()
        },
    );
    record(&zst, &RecordOptions::default());
    let (a, end_a) = scans(&raw);
    let (b, end_b) = scans(&zst);
    assert!(end_a.complete && end_b.complete);
    assert!(a.len() >= 10, "{} scans", a.len());
    assert!(a == b, "the compressed recording holds other pixels");
    let (ra, rb) = (
        std::fs::metadata(&raw).unwrap().len(),
        std::fs::metadata(&zst).unwrap().len(),
    );
    assert!(rb < ra, "zstd {rb} bytes, raw {ra}");
    // Cut short (a killed process): the complete chunks read back exactly.
    let bytes = std::fs::read(&zst).unwrap();
    let cut = tmp("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let (c, end_c) = scans(&cut);
    assert!(!end_c.complete);
    assert!(
        !c.is_empty() && c.len() < b.len(),
        "{} of {}",
        c.len(),
        b.len()
    );
    assert!(c[..] == b[..c.len()]);
    for f in [raw, zst, cut] {
        let _ = std::fs::remove_file(f);
    }
}

#[test]
fn python_mcap_reads_the_json_channels_by_field_name() {
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let have = std::process::Command::new(&py)
        .args(["-c", "import mcap"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have {
        if std::env::var("MOCOMP_SKIP_PY").as_deref() == Ok("1") {
            eprintln!("skipped: `{py}` has no `mcap` module (MOCOMP_SKIP_PY=1)");
            return;
        }
        panic!(
            "`{py} -c 'import mcap'` fails: install the reader (`{py} -m pip install mcap`, \
             as .ci/run does) or set MOCOMP_SKIP_PY=1 to skip this test"
        );
    }
    let path = tmp("python.mcap");
    record(&path, &RecordOptions::default());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/mcap_json_fields.py");
    let o = std::process::Command::new(&py)
        .arg(&script)
        .arg(&path)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // One line per JSON topic: the topic, its message count, the union of
    // the field names its messages carry, all declared in its schema.
    for line in out.lines() {
        let mut f = line.split_whitespace();
        let (topic, n) = (f.next().unwrap(), f.next().unwrap());
        let s: Value = serde_json::from_str(schema::for_topic(topic).unwrap()).unwrap();
        assert!(n.parse::<usize>().unwrap() > 0, "{line}");
        for k in f {
            assert!(s["properties"].get(k).is_some(), "{topic}: {k}");
        }
    }
    for (needle, what) in [
        ("/mocomp/measurement ", "ilm_median_um"),
        ("/mocomp/loop ", "event"),
        ("/mocomp/truth ", "distance_um"),
        ("/mocomp/b5scan ", "t_bscan_s"),
        ("/mocomp/supervisor ", "reason"),
    ] {
        let l = out
            .lines()
            .find(|l| l.starts_with(needle))
            .unwrap_or_else(|| panic!("no {needle}in:\n{out}"));
        assert!(l.split_whitespace().any(|k| k == what), "{l}");
    }
    let _ = std::fs::remove_file(&path);
}

/// Per B5-scan: its seq, the indices of the images recorded and their
/// row-major pixels.
type Kept = Vec<(u64, Vec<usize>, Vec<Vec<u8>>)>;

fn kept(path: &Path) -> Kept {
    let mut out = Vec::new();
    mocomp_record::open(path)
        .unwrap()
        .read(&mut |item| {
            if let Item::Scan(_, s) = item {
                let px = s
                    .scan
                    .bscans
                    .iter()
                    .map(|b| {
                        let mut v = Vec::new();
                        b.to_row_major(&mut v);
                        v
                    })
                    .collect();
                out.push((s.scan.seq, s.images.clone(), px));
            }
            Ok(())
        })
        .unwrap();
    out
}

/// Replays a recording in process, with the recorded segmenter or `seg`.
fn replay(path: &Path, seg: Option<SegmenterConfig>) -> ReplayReport {
    let rec = mocomp_record::open(path).unwrap();
    let mut cfg = ExperimentConfig::from_toml(&rec.info().unwrap().config_toml).unwrap();
    if let Some(s) = seg {
        cfg.segmenter = s;
    }
    let mut rp = Replayer::new(&cfg, &BuiltinSegmenters).unwrap();
    let end = rec
        .read(&mut |item| {
            let r = match item {
                Item::TrialStart(t) => rp.trial_start(&t),
                Item::Scan(trial, s) => match s.whole() {
                    Some(scan) => rp.scan(trial, scan),
                    None => rp.scan_without_images(trial),
                },
                Item::Event(e) => rp.event(&e),
            };
            r.map_err(|e| mocomp_record::RecordError::Read {
                path: path.to_path_buf(),
                what: e.to_string(),
            })
        })
        .unwrap();
    assert!(end.complete && end.cut.is_none());
    rp.report
}

#[test]
fn each_bscan_policy_stores_its_images_and_replays_to_the_recorded_commands() {
    let mut stored: BTreeMap<&str, (Kept, u64)> = BTreeMap::new();
    for policy in BscanPolicy::ALL {
        let path = tmp(&format!("policy-{policy}.mcap"));
        record(
            &path,
            &RecordOptions {
                bscans: policy,
                ..RecordOptions::default()
            },
        );
        let rec = mocomp_record::open(&path).unwrap();
        assert_eq!(rec.bscan_policy().unwrap(), policy);
        let images = messages(&path)
            .0
            .iter()
            .filter(|m| m.0 == topics::IMAGE)
            .count();
        let k = kept(&path);
        assert!(k.len() >= 10, "{policy}: {} scans", k.len());
        let per_scan = match policy {
            BscanPolicy::All => vec![0, 1, 2, 3, 4],
            BscanPolicy::OnePerScan => vec![2],
            BscanPolicy::None => vec![],
        };
        for (seq, idx, px) in &k {
            assert_eq!(idx, &per_scan, "{policy}: scan {seq}");
            assert_eq!(px.len(), idx.len(), "{policy}: scan {seq}");
        }
        assert_eq!(images, k.len() * per_scan.len(), "{policy}: /oct_b_scan");

        // Replay with the recorded settings: the commands bit for bit; the
        // scans without images reuse their recorded measurement.
        let r = replay(&path, None);
        assert!(r.commands > 20, "{policy}: {r:?}");
        assert_eq!(r.identical, r.commands, "{policy}: {r:?}");
        assert_eq!(r.scans, k.len(), "{policy}");
        let reused = if policy == BscanPolicy::All {
            0
        } else {
            k.len()
        };
        assert_eq!(r.measurements_reused, reused, "{policy}: {r:?}");
        if policy != BscanPolicy::All {
            // Another segmenter cannot re-segment what was not recorded: the
            // scans are counted, and the commands stay the recorded ones.
            let o = replay(&path, Some(SegmenterConfig::Oracle { error_rate: 0.0 }));
            assert_eq!(o.measurements_reused, k.len(), "{policy}: {o:?}");
            assert_eq!(o.identical, o.commands, "{policy}: {o:?}");
        }
        let bytes = std::fs::metadata(&path).unwrap().len();
        stored.insert(policy.name(), (k, bytes));
        let _ = std::fs::remove_file(&path);
    }
    // The same run each time: one-per-scan keeps the middle B-scan of the
    // full recording's B5-scans, and the files shrink with what they keep.
    let (all, one, none) = (&stored["all"], &stored["one-per-scan"], &stored["none"]);
    assert_eq!(all.0.len(), one.0.len());
    for ((sa, _, pa), (so, _, po)) in all.0.iter().zip(&one.0) {
        assert_eq!(sa, so);
        assert!(pa[2] == po[0], "scan {sa}: the middle B-scan differs");
    }
    assert!(
        none.1 < one.1 && one.1 * 3 < all.1,
        "sizes: all {} one {} none {}",
        all.1,
        one.1,
        none.1
    );
}
