//! What storing B-scans costs: re-records the B5-scans of a recording with
//! each chunk compression and B-scan policy and prints the size, the ratio
//! to raw and the time of one `record_scan` (writing, compressing and
//! flushing one B5-scan's chunk). The recording must hold every B-scan
//! (`--record-bscans all`, the default).
//!
//! ```sh
//! mocomp run physio-seated --controller predictive --duration 10 --record /tmp/r.mcap
//! cargo run --release -p mocomp-record --example record_bench -- /tmp/r.mcap [SCANS]
//! ```

use mocomp_record::{BscanPolicy, Compression, Item, RecordOptions, Recorder, RunInfo};
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(file) = args.next() else {
        eprintln!("usage: record_bench FILE.mcap [SCANS (default 60)]");
        std::process::exit(2);
    };
    let limit: usize = args
        .next()
        .map_or(60, |s| s.parse().expect("SCANS: a number"));
    let rec = mocomp_record::open(file.as_ref()).expect("a recording");
    let info = rec.info().expect("its metadata");
    let mut scans = Vec::new();
    rec.read(&mut |item| {
        if let Item::Scan(trial, s) = item {
            assert!(
                s.is_whole(),
                "record_bench needs a recording of every B-scan"
            );
            if scans.len() < limit {
                scans.push((trial, s.scan));
            }
        }
        Ok(())
    })
    .expect("readable");
    let bscans: usize = scans.iter().map(|(_, s)| s.bscans.len()).sum();
    println!(
        "{} B5-scans ({bscans} B-scans) of {file} ({} source)",
        scans.len(),
        info.source
    );
    let out = std::env::temp_dir().join(format!("record_bench_{}.mcap", std::process::id()));
    let info = RunInfo {
        source: info.source,
        config_toml: String::new(),
    };
    let mut raw_bytes = 0u64;
    let zstd1 = Compression::Zstd { level: 1 };
    for (name, compression, threads, bscans) in [
        ("raw", Compression::None, 0, BscanPolicy::All),
        ("zstd 1", zstd1, 0, BscanPolicy::All),
        (
            "zstd 3",
            Compression::Zstd { level: 3 },
            0,
            BscanPolicy::All,
        ),
        ("zstd 1, 2 threads", zstd1, 2, BscanPolicy::All),
        ("zstd 1, one-per-scan", zstd1, 0, BscanPolicy::OnePerScan),
        ("zstd 1, none", zstd1, 0, BscanPolicy::None),
    ] {
        let opts = RecordOptions {
            compression,
            threads,
            bscans,
            ..RecordOptions::default()
        };
        let mut r = Recorder::create_with(&out, &info, &opts).expect("writable");
        let mut ms: Vec<f64> = Vec::new();
        for (trial, s) in &scans {
            let t0 = Instant::now();
            r.record_scan(*trial, s).expect("written");
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        r.finish().expect("finished");
        let bytes = std::fs::metadata(&out).expect("written").len();
        if raw_bytes == 0 {
            raw_bytes = bytes;
        }
        ms.sort_by(f64::total_cmp);
        let mean = ms.iter().sum::<f64>() / ms.len().max(1) as f64;
        let p95 = ms[(ms.len() * 95 / 100).min(ms.len() - 1)];
        println!(
            "{name:21} {:8.1} MB  ratio {:.3}  {:.2} MB per B5-scan  write {mean:6.2} ms per B5-scan (p95 {p95:.2} ms)",
            bytes as f64 / 1e6,
            raw_bytes as f64 / bytes as f64,
            bytes as f64 / 1e6 / scans.len().max(1) as f64,
        );
    }
    let _ = std::fs::remove_file(&out);
}
