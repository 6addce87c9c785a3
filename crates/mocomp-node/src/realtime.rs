//! Real-time scheduling for the nodes. A lab PC runs the OCT's software, a
//! GUI, rosbag or a segmentation beside the node at whatever priorities
//! their launchers chose; the loop must not wait behind them. Where the OS
//! allows it the node runs its threads under `SCHED_FIFO`: the command
//! thread and the ROS I/O threads it starts at `rt_priority`, the
//! perception thread 10 below (a command preempts a segmentation), the
//! recorder and the `/rosout` mirror at normal priority; memory is locked
//! when that cannot fail later (root, or no lock limit). Where it does not
//! (an unprivileged user, a container without the capability) the node
//! says so at start and runs as it was started.

use serde::{Deserialize, Serialize};

/// Whether the node asks for real-time scheduling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Realtime {
    /// `SCHED_FIFO` where permitted, else normal scheduling with a warning.
    #[default]
    Auto,
    /// Normal scheduling.
    Off,
}

/// What the calling thread got.
#[derive(Debug, Clone, PartialEq)]
pub struct Scheduling {
    /// The `SCHED_FIFO` priority, if granted.
    pub fifo_priority: Option<i32>,
    /// Whether the process's memory is locked.
    pub memory_locked: bool,
    /// CPUs the process is pinned to (empty: all).
    pub cpus: Vec<usize>,
    /// Why not, where something was refused.
    pub refused: Vec<String>,
}

impl std::fmt::Display for Scheduling {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.fifo_priority {
            Some(p) => write!(
                f,
                "SCHED_FIFO priority {p} (command and ROS I/O), {} (perception)",
                perception_priority(p)
            )?,
            None => write!(f, "normal scheduling (nice {})", nice())?,
        }
        write!(
            f,
            "; memory {}; CPUs {}",
            if self.memory_locked {
                "locked"
            } else {
                "not locked"
            },
            if self.cpus.is_empty() {
                "all".to_string()
            } else {
                format!("{:?}", self.cpus)
            }
        )?;
        for r in &self.refused {
            write!(f, "; {r}")?;
        }
        Ok(())
    }
}

/// The perception thread's priority under a command thread at `p`.
pub fn perception_priority(p: i32) -> i32 {
    (p - 10).max(1)
}

/// The process's nice value.
pub fn nice() -> i32 {
    // SAFETY: getpriority has no memory effects; errno is not needed since
    // every value is a valid nice value here.
    unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }
}

fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Puts the calling thread under `SCHED_FIFO` at `priority`.
pub fn set_fifo(priority: i32) -> Result<(), String> {
    let p = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: plain syscall wrapper on the calling thread with a valid param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &p) };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!(
            "SCHED_FIFO {priority} refused: {} (needs root, CAP_SYS_NICE or an rtprio limit in limits.conf)",
            std::io::Error::from_raw_os_error(rc)
        ))
    }
}

/// Puts the calling thread back under normal scheduling (threads inherit
/// their creator's policy: the recorder and the log mirror must not run at
/// the command thread's priority).
pub fn set_normal() {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: as in `set_fifo`; failing leaves the thread as it was.
    unsafe {
        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &p);
    }
}

/// Whether the calling thread runs under `SCHED_FIFO`.
pub fn is_fifo() -> bool {
    let mut policy = 0;
    let mut p = libc::sched_param { sched_priority: 0 };
    // SAFETY: out-parameters of the right types.
    let rc = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut p) };
    rc == 0 && policy == libc::SCHED_FIFO
}

/// Locks the process's memory, where that cannot make a later allocation
/// fail: as root, or with no lock limit.
fn lock_memory() -> Result<(), String> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: an out-parameter of the right type.
    let unlimited = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } == 0
        && lim.rlim_cur == libc::RLIM_INFINITY;
    // SAFETY: no arguments.
    let root = unsafe { libc::geteuid() } == 0;
    if !(root || unlimited) {
        return Err(format!(
            "memory not locked: the lock limit is {} kB (a locked process would fail to allocate past it)",
            lim.rlim_cur / 1024
        ));
    }
    // SAFETY: flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        Err(format!("memory not locked: {}", errno_text()))
    }
}

/// Pins the process (the calling thread and those it starts) to `cpus`.
fn set_affinity(cpus: &[usize]) -> Result<(), String> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET indexes within it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            if c >= libc::CPU_SETSIZE as usize {
                return Err(format!("CPU {c} out of range"));
            }
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
            Ok(())
        } else {
            Err(format!("CPUs {cpus:?} refused: {}", errno_text()))
        }
    }
}

/// Applies the node's scheduling to the calling (command) thread, before
/// it starts any other: what it got, never an error (the node runs either
/// way and says how).
pub fn apply(mode: Realtime, priority: i32, cpus: &[usize]) -> Scheduling {
    let mut s = Scheduling {
        fifo_priority: None,
        memory_locked: false,
        cpus: Vec::new(),
        refused: Vec::new(),
    };
    if !cpus.is_empty() {
        match set_affinity(cpus) {
            Ok(()) => s.cpus = cpus.to_vec(),
            Err(e) => s.refused.push(e),
        }
    }
    if mode == Realtime::Off {
        return s;
    }
    match set_fifo(priority) {
        Ok(()) => s.fifo_priority = Some(priority),
        Err(e) => s.refused.push(e),
    }
    match lock_memory() {
        Ok(()) => s.memory_locked = true,
        Err(e) => s.refused.push(e),
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Off asks for nothing; the description names what was got.
    #[test]
    fn scheduling_is_described() {
        let s = apply(Realtime::Off, 40, &[]);
        assert_eq!(s.fifo_priority, None);
        assert!(s.to_string().starts_with("normal scheduling (nice "), "{s}");
        let granted = Scheduling {
            fifo_priority: Some(40),
            memory_locked: true,
            cpus: vec![1],
            refused: vec![],
        };
        assert_eq!(
            granted.to_string(),
            "SCHED_FIFO priority 40 (command and ROS I/O), 30 (perception); memory locked; CPUs [1]"
        );
        assert_eq!(perception_priority(5), 1);
    }

    /// A thread that asks for FIFO gets it or a reason; back to normal
    /// afterwards either way.
    #[test]
    fn fifo_is_granted_or_refused_with_a_reason() {
        std::thread::spawn(|| {
            match set_fifo(10) {
                Ok(()) => assert!(is_fifo()),
                Err(e) => assert!(e.contains("refused"), "{e}"),
            }
            set_normal();
            assert!(!is_fifo());
        })
        .join()
        .unwrap();
    }
}
