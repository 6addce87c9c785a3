//! The nodes' log: the `log` facade's records with UTC timestamps and
//! levels on stderr, filtered by `RUST_LOG` (`info` by default; `debug`,
//! `mocomp_ros=warn,info`, ...), appended to the file roslaunch names
//! (`__log:=`), and mirrored to `/rosout` (`rosgraph_msgs/Log`) once the
//! node is up. The mirror is a bounded queue drained by its own thread: a
//! log line never waits on the network (a full queue drops and counts).

use mocomp_ros::msg::{Header, Log, Time};
use mocomp_ros::{Node, Publisher};
use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Mutex, OnceLock};

/// One filter rule: records whose target starts with `target` (all, when
/// empty) at `level` or more severe.
#[derive(Debug, Clone, PartialEq)]
struct Rule {
    target: String,
    level: log::LevelFilter,
}

/// `RUST_LOG` as rules: `level` or `target=level`, comma-separated; the
/// longest matching target wins. Unknown levels are ignored.
#[derive(Debug, Clone, PartialEq)]
pub struct Filter {
    rules: Vec<Rule>,
}

impl Filter {
    pub fn parse(spec: &str) -> Filter {
        let mut rules = vec![Rule {
            target: String::new(),
            level: log::LevelFilter::Info,
        }];
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (target, level) = match part.split_once('=') {
                Some((t, l)) => (t.trim().to_string(), l.trim()),
                None => match part.parse::<log::LevelFilter>() {
                    Ok(_) => (String::new(), part),
                    Err(_) => (part.to_string(), "trace"),
                },
            };
            let Ok(level) = level.parse::<log::LevelFilter>() else {
                continue;
            };
            rules.retain(|r| r.target != target);
            rules.push(Rule { target, level });
        }
        rules.sort_by_key(|r| std::cmp::Reverse(r.target.len()));
        Filter { rules }
    }

    /// The level in force for `target`.
    pub fn level(&self, target: &str) -> log::LevelFilter {
        self.rules
            .iter()
            .find(|r| target.starts_with(&r.target))
            .map_or(log::LevelFilter::Info, |r| r.level)
    }

    fn max(&self) -> log::LevelFilter {
        self.rules
            .iter()
            .map(|r| r.level)
            .max()
            .unwrap_or(log::LevelFilter::Info)
    }
}

/// A record on its way to `/rosout`.
struct Line {
    stamp_s: f64,
    level: u8,
    msg: String,
    file: String,
    function: String,
    line: u32,
}

struct NodeLogger {
    filter: Filter,
    file: Mutex<Option<std::fs::File>>,
    rosout: Mutex<Option<SyncSender<Line>>>,
    dropped: AtomicU64,
}

static LOGGER: OnceLock<NodeLogger> = OnceLock::new();

/// UTC `YYYY-MM-DDTHH:MM:SS.mmmZ` of seconds since the epoch.
pub fn utc(t_s: f64) -> String {
    let ms = (t_s.max(0.0) * 1000.0) as i64;
    let (secs, ms) = (ms.div_euclid(1000), ms.rem_euclid(1000));
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (Howard Hinnant's algorithm).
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
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

impl log::Log for NodeLogger {
    fn enabled(&self, m: &log::Metadata<'_>) -> bool {
        m.level() <= self.filter.level(m.target())
    }

    fn log(&self, r: &log::Record<'_>) {
        if !self.enabled(r.metadata()) {
            return;
        }
        let now_s = crate::io::wall_s();
        let text = format!(
            "{} {:5} {}: {}\n",
            utc(now_s),
            r.level(),
            r.target(),
            r.args()
        );
        let _ = std::io::stderr().write_all(text.as_bytes());
        if let Some(f) = self.file.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            let _ = f.write_all(text.as_bytes());
        }
        if let Some(tx) = self
            .rosout
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
        {
            let line = Line {
                stamp_s: now_s,
                level: match r.level() {
                    log::Level::Error => Log::ERROR,
                    log::Level::Warn => Log::WARN,
                    log::Level::Info => Log::INFO,
                    _ => Log::DEBUG,
                },
                msg: r.args().to_string(),
                file: r.file().unwrap_or("").to_string(),
                function: r.target().to_string(),
                line: r.line().unwrap_or(0),
            };
            if let Err(TrySendError::Full(_)) = tx.try_send(line) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    fn flush(&self) {
        if let Some(f) = self.file.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            let _ = f.flush();
        }
    }
}

/// Installs the log (once per process; later calls only add the file).
/// `log_file`: roslaunch's `__log:=` path, appended to.
pub fn init(log_file: Option<&std::path::Path>) {
    let logger = LOGGER.get_or_init(|| NodeLogger {
        filter: Filter::parse(&std::env::var("RUST_LOG").unwrap_or_default()),
        file: Mutex::new(None),
        rosout: Mutex::new(None),
        dropped: AtomicU64::new(0),
    });
    if log::set_logger(logger).is_ok() {
        log::set_max_level(logger.filter.max());
    }
    if let Some(p) = log_file {
        if let Some(dir) = p.parent() {
            let _ = std::fs::create_dir_all(dir);
        }
        match std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
        {
            Ok(f) => *logger.file.lock().unwrap_or_else(|e| e.into_inner()) = Some(f),
            Err(e) => log::warn!("cannot append the log to {}: {e}", p.display()),
        }
    }
}

/// Mirrors the log to `/rosout` while the returned guard lives.
pub struct Rosout {
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Rosout {
    /// Starts mirroring the log to `/rosout` of `node` (its publications
    /// named in each record).
    pub fn start(node: &Node, topics: Vec<String>) -> Result<Rosout, mocomp_ros::RosError> {
        let publ: Publisher<Log> = node.advertise_queued("/rosout", false, 256)?;
        let (tx, rx) = sync_channel::<Line>(1024);
        let name = node.name().to_string();
        let thread = std::thread::Builder::new()
            .name("rosout".into())
            .spawn(move || drain(rx, publ, name, topics))
            .map_err(|e| mocomp_ros::RosError::Io {
                peer: "the /rosout thread".into(),
                source: e,
            })?;
        if let Some(l) = LOGGER.get() {
            *l.rosout.lock().unwrap_or_else(|p| p.into_inner()) = Some(tx);
        }
        Ok(Rosout {
            thread: Some(thread),
        })
    }
}

impl Drop for Rosout {
    fn drop(&mut self) {
        if let Some(l) = LOGGER.get() {
            *l.rosout.lock().unwrap_or_else(|p| p.into_inner()) = None;
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn drain(rx: Receiver<Line>, mut publ: Publisher<Log>, name: String, topics: Vec<String>) {
    // Never at the command thread's priority.
    crate::realtime::set_normal();
    let mut seq = 0u32;
    for l in rx {
        seq = seq.wrapping_add(1);
        publ.publish(&Log {
            header: Header {
                seq,
                stamp: Time::from_s(l.stamp_s),
                frame_id: String::new(),
            },
            level: l.level,
            name: name.clone(),
            msg: l.msg,
            file: l.file,
            function: l.function,
            line: l.line,
            topics: topics.clone(),
        });
    }
    // Let the last lines reach /rosout's subscribers.
    std::thread::sleep(std::time::Duration::from_millis(50));
}

/// Log lines not mirrored to `/rosout` because its queue was full.
pub fn rosout_dropped() -> u64 {
    LOGGER
        .get()
        .map_or(0, |l| l.dropped.load(Ordering::Relaxed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rust_log_rules() {
        let f = Filter::parse("");
        assert_eq!(f.level("mocomp_node::node"), log::LevelFilter::Info);
        let f = Filter::parse("warn,mocomp_node=debug,mocomp_ros::stats=off,bogus=loud");
        assert_eq!(f.level("mocomp_node::node"), log::LevelFilter::Debug);
        assert_eq!(f.level("mocomp_ros::node"), log::LevelFilter::Warn);
        assert_eq!(f.level("mocomp_ros::stats"), log::LevelFilter::Off);
        assert_eq!(f.level("bogus"), log::LevelFilter::Warn);
        assert_eq!(f.max(), log::LevelFilter::Debug);
    }

    #[test]
    fn utc_stamps() {
        assert_eq!(utc(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc(1_798_243_200.25), "2026-12-26T00:00:00.250Z");
        assert_eq!(utc(951_782_400.0), "2000-02-29T00:00:00.000Z");
    }
}
