//! Fuzzing of mocomp's parsers on the stable toolchain: a deterministic,
//! corpus-driven mutation engine (no coverage instrumentation) and one
//! target per parser that a peer, a file or a user can feed.
//!
//! Each target starts from seed inputs built in code from valid encodings
//! ([`targets`]). Every input is a few stacked mutations of a corpus entry
//! ([`Mutator`]); it runs on a worker thread under
//! [`std::panic::catch_unwind`] (a panic is a crash) while the caller waits
//! at most [`FuzzOptions::hang_after`] (longer is a hang). Without coverage,
//! the feedback is the *outcome class*: `ok`, or the error's message with
//! numbers and quoted text blanked; an input whose class is new joins the
//! corpus. Given the seed and the number of executions, a run is
//! reproducible.

pub mod mutate;
pub mod targets;

pub use mutate::{Mutator, Rng};
pub use targets::{targets, Target};

use std::collections::{BTreeMap, HashSet};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long a campaign runs and what it keeps.
#[derive(Debug, Clone)]
pub struct FuzzOptions {
    pub seed: u64,
    /// Stop after this many executions (seeds included), if set.
    pub max_execs: Option<u64>,
    /// Stop after this long, if set.
    pub max_time: Option<Duration>,
    /// An input running longer than this is a hang.
    pub hang_after: Duration,
    /// After a hang, how long to wait for the worker before abandoning it.
    pub hang_grace: Duration,
    /// Where crashing and hanging inputs are written (`crashes/`, `hangs/`).
    pub out: Option<PathBuf>,
    /// Most corpus entries kept (seeds included).
    pub max_corpus: usize,
    /// Longest input generated.
    pub max_len: usize,
    /// The `mocomp-fuzz` binary: targets marked [`Target::isolate`] run in
    /// a child process of it (`--worker NAME`), so that an abort (a failed
    /// allocation) is a crash rather than the end of the campaign. Without
    /// it they run on a thread like the others.
    pub worker_exe: Option<PathBuf>,
    /// Address-space cap of a worker process (bytes).
    pub worker_memory: u64,
}

impl Default for FuzzOptions {
    fn default() -> Self {
        FuzzOptions {
            seed: 0,
            max_execs: None,
            max_time: None,
            hang_after: Duration::from_secs(1),
            hang_grace: Duration::from_secs(20),
            out: None,
            max_corpus: 4096,
            max_len: 1 << 20,
            worker_exe: None,
            worker_memory: 4 << 30,
        }
    }
}

/// One crash or hang.
#[derive(Debug, Clone)]
pub struct Finding {
    /// The panic's message and location, or `hang`.
    pub what: String,
    /// How long the input ran (for hangs: until it finished or was abandoned).
    pub elapsed: Duration,
    pub input: Vec<u8>,
    /// Where the input was written, if it was.
    pub saved: Option<PathBuf>,
}

/// What a campaign on one target did.
#[derive(Debug, Clone)]
pub struct Report {
    pub target: &'static str,
    pub execs: u64,
    pub elapsed: Duration,
    /// Unique crashes (by panic message and location), first input of each.
    pub crashes: Vec<Finding>,
    /// Total crashing executions (unique or not).
    pub crash_execs: u64,
    pub hangs: Vec<Finding>,
    pub corpus: usize,
    pub seeds: usize,
    /// Distinct outcome classes seen, with their counts.
    pub classes: BTreeMap<String, u64>,
    /// Slowest input.
    pub slowest: Duration,
}

impl Report {
    pub fn execs_per_s(&self) -> f64 {
        self.execs as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

/// Result of one input on the worker: the outcome class, or the panic.
type RunResult = Result<String, String>;

/// Runs inputs for one target: on a thread, or through a thread that
/// feeds a child process.
struct Worker {
    tx: Sender<Vec<u8>>,
    rx: Receiver<(RunResult, Duration)>,
    /// The child process, when there is one (killed when abandoned).
    child: Option<Arc<Mutex<Option<Child>>>>,
}

impl Worker {
    fn spawn(target: &Target, opts: &FuzzOptions) -> Worker {
        match (&opts.worker_exe, target.isolate) {
            (Some(exe), true) => Worker::spawn_process(target, exe.clone(), opts.worker_memory),
            _ => Worker::spawn_thread(target),
        }
    }

    fn spawn_thread(target: &Target) -> Worker {
        let (tx, in_rx) = mpsc::channel::<Vec<u8>>();
        let (out_tx, rx) = mpsc::channel();
        let run = target.run;
        std::thread::Builder::new()
            .name(format!("{WORKER_PREFIX}{}", target.name))
            .spawn(move || {
                while let Ok(input) = in_rx.recv() {
                    let t = Instant::now();
                    let r = run_caught(run, &input);
                    if out_tx.send((r, t.elapsed())).is_err() {
                        return;
                    }
                }
            })
            .expect("spawn fuzz worker");
        Worker {
            tx,
            rx,
            child: None,
        }
    }

    fn spawn_process(target: &Target, exe: PathBuf, memory: u64) -> Worker {
        let (tx, in_rx) = mpsc::channel::<Vec<u8>>();
        let (out_tx, rx) = mpsc::channel();
        let shared: Arc<Mutex<Option<Child>>> = Arc::new(Mutex::new(None));
        let child = shared.clone();
        let name = target.name;
        std::thread::Builder::new()
            .name(format!("fuzz-proxy-{name}"))
            .spawn(move || {
                let mut io: Option<ChildIo> = None;
                while let Ok(input) = in_rx.recv() {
                    let t = Instant::now();
                    let r = match io.as_mut() {
                        Some(c) => Ok(c),
                        None => ChildIo::start(&exe, name, memory, &child).map(|c| io.insert(c)),
                    }
                    .and_then(|c| c.exchange(&input).map_err(|_| ()));
                    let r = match r {
                        Ok(r) => r,
                        Err(()) => Err(died(io.take(), &child)),
                    };
                    if out_tx.send((r, t.elapsed())).is_err() {
                        break;
                    }
                }
                if let Some(mut c) = lock(&child).take() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            })
            .expect("spawn fuzz proxy");
        Worker {
            tx,
            rx,
            child: Some(shared),
        }
    }

    /// Gives up on a hung worker: its child process is killed; a thread
    /// cannot be, and is left to finish on its own.
    fn abandon(self) {
        if let Some(c) = &self.child {
            if let Some(c) = lock(c).as_mut() {
                let _ = c.kill();
            }
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A worker process's pipes.
struct ChildIo {
    stdin: ChildStdin,
    stdout: ChildStdout,
    stderr: Option<std::thread::JoinHandle<Vec<u8>>>,
}

impl ChildIo {
    fn start(
        exe: &Path,
        name: &str,
        memory: u64,
        slot: &Mutex<Option<Child>>,
    ) -> Result<ChildIo, ()> {
        let mut c = Command::new(exe)
            .args(["--worker", name, "--worker-memory", &memory.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|_| ())?;
        let (stdin, stdout, mut stderr) = (
            c.stdin.take().ok_or(())?,
            c.stdout.take().ok_or(())?,
            c.stderr.take().ok_or(())?,
        );
        // Keep the end of what it says (the reason it died).
        let stderr = std::thread::spawn(move || {
            let mut tail = Vec::new();
            let mut buf = [0u8; 4096];
            while let Ok(n) = stderr.read(&mut buf) {
                if n == 0 {
                    break;
                }
                tail.extend_from_slice(&buf[..n]);
                if tail.len() > 16 << 10 {
                    tail.drain(..tail.len() - (8 << 10));
                }
            }
            tail
        });
        *lock(slot) = Some(c);
        Ok(ChildIo {
            stdin,
            stdout,
            stderr: Some(stderr),
        })
    }

    fn exchange(&mut self, input: &[u8]) -> std::io::Result<RunResult> {
        self.stdin.write_all(&(input.len() as u32).to_le_bytes())?;
        self.stdin.write_all(input)?;
        self.stdin.flush()?;
        let mut head = [0u8; 5];
        self.stdout.read_exact(&mut head)?;
        let n = u32::from_le_bytes([head[1], head[2], head[3], head[4]]) as usize;
        let mut text = vec![0u8; n];
        self.stdout.read_exact(&mut text)?;
        let text = String::from_utf8_lossy(&text).into_owned();
        Ok(if head[0] == 0 { Ok(text) } else { Err(text) })
    }
}

/// Why a worker process went away: its exit status and the line of its
/// stderr that says why.
fn died(io: Option<ChildIo>, slot: &Mutex<Option<Child>>) -> String {
    let Some(mut io) = io else {
        return "cannot start the worker process".into();
    };
    let status = lock(slot)
        .take()
        .map(|mut c| {
            let _ = c.kill();
            c.wait()
                .map_or("unknown status".to_string(), |s| s.to_string())
        })
        .unwrap_or_else(|| "killed".into());
    let tail = io
        .stderr
        .take()
        .and_then(|h| h.join().ok())
        .unwrap_or_default();
    let tail = String::from_utf8_lossy(&tail);
    let why = tail
        .lines()
        .find(|l| l.contains("memory allocation") || l.contains("panicked"))
        .or_else(|| tail.lines().find(|l| !l.trim().is_empty()))
        .unwrap_or("")
        .trim()
        .to_string();
    format!("worker process died ({status}): {why}")
}

fn run_caught(run: fn(&[u8]) -> String, input: &[u8]) -> RunResult {
    std::panic::catch_unwind(|| run(input)).map_err(|p| {
        LAST_PANIC
            .with(|l| l.borrow_mut().take())
            .unwrap_or_else(|| panic_text(&*p))
    })
}

/// The child side of [`FuzzOptions::worker_exe`]: runs inputs read from
/// stdin (`u32` length, bytes) and answers each on stdout (`u8` 0 ok / 1
/// panic, `u32` length, text). The address space is capped at `memory`
/// bytes first, so that a runaway allocation fails here.
pub fn serve_worker(target: &Target, memory: u64) -> std::io::Result<()> {
    let lim = libc::rlimit {
        rlim_cur: memory as libc::rlim_t,
        rlim_max: memory as libc::rlim_t,
    };
    // Safety: setrlimit reads the struct we pass; no memory is shared.
    unsafe {
        libc::setrlimit(libc::RLIMIT_AS, &lim);
    }
    install_panic_hook();
    let run = target.run;
    std::thread::Builder::new()
        .name(format!("{WORKER_PREFIX}{}", target.name))
        .spawn(move || -> std::io::Result<()> {
            let (mut stdin, mut stdout) = (std::io::stdin().lock(), std::io::stdout().lock());
            loop {
                let mut len = [0u8; 4];
                if stdin.read_exact(&mut len).is_err() {
                    return Ok(());
                }
                let mut input = vec![0u8; u32::from_le_bytes(len) as usize];
                stdin.read_exact(&mut input)?;
                let (tag, text) = match run_caught(run, &input) {
                    Ok(c) => (0u8, c),
                    Err(p) => (1u8, p),
                };
                stdout.write_all(&[tag])?;
                stdout.write_all(&(text.len() as u32).to_le_bytes())?;
                stdout.write_all(text.as_bytes())?;
                stdout.flush()?;
            }
        })?
        .join()
        .unwrap_or_else(|_| Err(std::io::Error::other("worker thread died")))
}

const WORKER_PREFIX: &str = "fuzz-worker-";

thread_local! {
    static LAST_PANIC: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic with a non-string payload".into()
    }
}

/// Installs (once) a panic hook that keeps fuzz workers quiet: their panic
/// message and location are kept for the report; other threads' panics go
/// to the previous hook.
fn install_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let worker = std::thread::current()
                .name()
                .is_some_and(|n| n.starts_with(WORKER_PREFIX));
            if !worker {
                return prev(info);
            }
            let msg = panic_text(info.payload());
            let at = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            LAST_PANIC.with(|l| *l.borrow_mut() = Some(format!("{msg}{at}")));
        }));
    });
}

/// The XML-RPC element names, kept in outcome classes.
const XML_RPC_TAGS: &[&str] = &[
    "methodCall",
    "methodName",
    "methodResponse",
    "params",
    "param",
    "fault",
    "value",
    "array",
    "data",
    "struct",
    "member",
    "name",
    "i4",
    "int",
    "i8",
    "boolean",
    "double",
    "string",
    "nil",
];

/// An outcome class from an error message: numbers become `#`, text in
/// backticks, quotes or parentheses becomes `…`, so does a tag that is not
/// XML-RPC's; cut to 64 characters.
pub fn class_of(msg: &str) -> String {
    let mut out = String::new();
    let mut quoted: Option<char> = None;
    let mut tag = String::new();
    let mut last_digit = false;
    for c in msg.chars() {
        if let Some(q) = quoted {
            if c == q {
                quoted = None;
                if q == '>' {
                    // Tag names the parser asks for stay; a peer's are blanked.
                    let known = XML_RPC_TAGS.contains(&tag.trim_start_matches('/'));
                    out.push_str(if known { &tag } else { "…" });
                }
                out.push(c);
            } else if q == '>' && tag.len() < 32 {
                tag.push(c);
            }
            continue;
        }
        if c == '<' {
            quoted = Some('>');
            tag.clear();
            out.push(c);
            continue;
        }
        if c == '`' || c == '"' || c == '(' {
            quoted = Some(if c == '(' { ')' } else { c });
            out.push(c);
            out.push('…');
            last_digit = false;
            continue;
        }
        if c.is_ascii_digit() {
            if !last_digit {
                out.push('#');
            }
            last_digit = true;
            continue;
        }
        last_digit = false;
        out.push(c);
        if out.chars().count() >= 64 {
            break;
        }
    }
    out
}

/// A stable name for an input (FNV-1a, hex).
pub fn input_id(b: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &x in b {
        h ^= x as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    format!("{h:016x}")
}

fn save(out: &Option<PathBuf>, dir: &str, target: &str, f: &Finding) -> Option<PathBuf> {
    let dir = out.as_ref()?.join(dir);
    std::fs::create_dir_all(&dir).ok()?;
    let base = dir.join(format!("{target}-{}", input_id(&f.input)));
    let bin = base.with_extension("bin");
    std::fs::write(&bin, &f.input).ok()?;
    let _ = std::fs::write(
        base.with_extension("txt"),
        format!(
            "target: {target}\nwhat: {}\nelapsed: {:?}\nbytes: {}\n",
            f.what,
            f.elapsed,
            f.input.len()
        ),
    );
    Some(bin)
}

/// Runs one target's campaign.
pub fn fuzz(target: &Target, opts: &FuzzOptions) -> Report {
    install_panic_hook();
    let seeds = (target.seeds)();
    let start = Instant::now();
    let mut rng = Rng::new(opts.seed ^ Rng::hash(target.name.as_bytes()));
    let mutator = Mutator {
        text: target.text,
        dictionary: target.dictionary,
        max_len: opts.max_len,
    };
    let mut worker = Worker::spawn(target, opts);
    let mut report = Report {
        target: target.name,
        execs: 0,
        elapsed: Duration::ZERO,
        crashes: Vec::new(),
        crash_execs: 0,
        hangs: Vec::new(),
        corpus: 0,
        seeds: seeds.len(),
        classes: BTreeMap::new(),
        slowest: Duration::ZERO,
    };
    let mut crash_kinds: HashSet<String> = HashSet::new();
    let mut corpus: Vec<Vec<u8>> = Vec::new();
    let mut pending: std::collections::VecDeque<Vec<u8>> = seeds.into_iter().collect();
    loop {
        if opts.max_execs.is_some_and(|m| report.execs >= m)
            || opts.max_time.is_some_and(|t| start.elapsed() >= t)
        {
            break;
        }
        let from_seed = !pending.is_empty();
        let input = match pending.pop_front() {
            Some(s) => s,
            None if corpus.is_empty() => break,
            None => mutator.mutate(&mut rng, &corpus),
        };
        report.execs += 1;
        if worker.tx.send(input.clone()).is_err() {
            worker = Worker::spawn(target, opts);
            continue;
        }
        let (result, elapsed) = match worker.rx.recv_timeout(opts.hang_after) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => {
                // A hang: wait a while for it to end, else abandon the thread.
                let t = Instant::now();
                let done = worker.rx.recv_timeout(opts.hang_grace);
                let elapsed = opts.hang_after + t.elapsed();
                let what = match &done {
                    Ok(_) => format!("hang: took {elapsed:?}"),
                    Err(_) => format!("hang: still running after {elapsed:?} (abandoned)"),
                };
                let mut f = Finding {
                    what,
                    elapsed,
                    input,
                    saved: None,
                };
                f.saved = save(&opts.out, "hangs", target.name, &f);
                report.hangs.push(f);
                report.slowest = report.slowest.max(elapsed);
                if done.is_err() {
                    std::mem::replace(&mut worker, Worker::spawn(target, opts)).abandon();
                }
                continue;
            }
            Err(RecvTimeoutError::Disconnected) => {
                worker = Worker::spawn(target, opts);
                (Err("worker thread died".into()), Duration::ZERO)
            }
        };
        report.slowest = report.slowest.max(elapsed);
        match result {
            Ok(class) => {
                let n = report.classes.entry(class).or_insert(0);
                *n += 1;
                if (*n == 1 || from_seed) && corpus.len() < opts.max_corpus {
                    corpus.push(input);
                }
            }
            Err(what) => {
                report.crash_execs += 1;
                if crash_kinds.insert(class_of(&what)) {
                    let mut f = Finding {
                        what,
                        elapsed,
                        input,
                        saved: None,
                    };
                    f.saved = save(&opts.out, "crashes", target.name, &f);
                    report.crashes.push(f);
                }
            }
        }
    }
    report.elapsed = start.elapsed();
    report.corpus = corpus.len();
    report
}

/// Runs one input on `target` in this thread (for reproducing a saved
/// crash): its outcome class, or the panic's message.
pub fn run_one(target: &Target, input: &[u8]) -> Result<String, String> {
    install_panic_hook();
    let run = target.run;
    let input = input.to_vec();
    std::thread::Builder::new()
        .name(format!("{WORKER_PREFIX}{}", target.name))
        .spawn(move || run_caught(run, &input))
        .expect("spawn fuzz worker")
        .join()
        .unwrap_or_else(|_| Err("worker thread died".into()))
}

/// The target called `name`.
pub fn target(name: &str) -> Option<Target> {
    targets().into_iter().find(|t| t.name == name)
}

/// A temporary file path unique to this process and thread.
pub fn temp_path(stem: &str, ext: &str) -> PathBuf {
    let id = format!("{:?}", std::thread::current().id())
        .chars()
        .filter(char::is_ascii_digit)
        .collect::<String>();
    std::env::temp_dir().join(format!(
        "mocomp-fuzz-{}-{id}-{stem}.{ext}",
        std::process::id()
    ))
}

/// Writes a report line set (for the binary and the tests).
pub fn summary_line(r: &Report) -> String {
    format!(
        "{:<18} {:>10} {:>8} {:>6} {:>10.0} {:>7} {:>8} {:>9.1}",
        r.target,
        r.execs,
        r.crashes.len(),
        r.hangs.len(),
        r.execs_per_s(),
        r.corpus,
        r.classes.len(),
        r.slowest.as_secs_f64() * 1e3
    )
}

/// The header of [`summary_line`]'s columns.
pub const SUMMARY_HEADER: &str =
    "target                  execs  crashes  hangs     exec/s  corpus  classes  slowest_ms";

#[cfg(test)]
mod tests {
    #[test]
    fn classes_blank_what_a_peer_chose() {
        assert_eq!(
            super::class_of("expected <value>, found <valuf>"),
            "expected <value>, found <…>"
        );
        assert_eq!(
            super::class_of("bad int `12x` at 345 (here)"),
            "bad int `…` at # (…)"
        );
    }
}
