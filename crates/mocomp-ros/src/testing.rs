//! A throw-away ROS master for tests: Debian's `rosmaster --core` on a free
//! loopback port, killed on drop. Shared by this crate's and the CLI's
//! integration tests.

use crate::{Node, NodeOptions};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A running master; dropping it stops it.
pub struct Master {
    child: Child,
    /// Its URI, for `ROS_MASTER_URI`.
    pub uri: String,
}

impl Drop for Master {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A free loopback TCP port.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// Starts a master, or returns `None` when `MOCOMP_SKIP_ROS=1` (the caller
/// skips, and says so). Panics, naming the fix, when `rosmaster` is missing
/// or does not come up: a test must not pass silently without ROS.
pub fn master() -> Option<Master> {
    if std::env::var("MOCOMP_SKIP_ROS").is_ok_and(|v| v == "1") {
        eprintln!("MOCOMP_SKIP_ROS=1: skipping a ROS test");
        return None;
    }
    let port = free_port();
    let child = Command::new("rosmaster")
        .args(["--core", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect(
            "rosmaster not found: install Debian's ros-core (see .ci/run) or set MOCOMP_SKIP_ROS=1",
        );
    let m = Master {
        child,
        uri: format!("http://127.0.0.1:{port}/"),
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        if Node::new(NodeOptions::new(&m.uri, "/probe")).is_ok() {
            return Some(m);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("rosmaster did not come up on {}", m.uri);
}
