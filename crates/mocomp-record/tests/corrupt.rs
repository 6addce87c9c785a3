//! Recordings the fuzzer made the `mcap` reader abort on (a record inside
//! a chunk declaring ~7 EB, a header string and a metadata map declaring
//! ~4 GB): each is now a clear error or a cut file, never an abort, a
//! panic or a huge allocation (the first aborted any process: no address
//! space holds 7 EB).

use mocomp_record::open;
use std::path::Path;

#[test]
fn corrupt_recordings_are_errors_not_aborts() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corrupt");
    for name in [
        "inner-record-length.mcap",
        "string-length.mcap",
        "metadata-map-length.mcap",
    ] {
        let path = dir.join(name);
        let what = match open(&path) {
            Err(e) => e.to_string(),
            Ok(r) => {
                let info = r
                    .info()
                    .map(|_| "info ok".to_string())
                    .unwrap_or_else(|e| e.to_string());
                let read = match r.read(&mut |_| Ok(())) {
                    Ok(end) => format!("read: complete {}, cut {:?}", end.complete, end.cut),
                    Err(e) => e.to_string(),
                };
                format!("{info}; {read}")
            }
        };
        eprintln!("{name}: {what}");
        // Said to be bad, or read up to where it breaks: never whole.
        assert!(
            !what.contains("complete true")
                && (what.contains("cannot read") || what.contains("cut Some")),
            "{name}: {what}"
        );
    }
}
