//! The node's ROS plumbing: signals, the wall clock, connecting, and the
//! velocity and pose topics in the authors' or the CRTK form.

use crate::config::RosLink;
use crate::NodeError;
use mocomp_core::TipVelocity;
use mocomp_ros::msg::{Header, PoseStamped, Quaternion, Time, Transform, TwistStamped, Vector3};
use mocomp_ros::{Node, NodeOptions, Publisher, RosError, Subscriber};

/// The panic hook: zero velocity on every velocity publisher installed,
/// then the default hook. Installed once per process.
pub fn install_panic_stop(stop: mocomp_ros::EmergencyMessage) {
    static STOPS: std::sync::Mutex<Vec<mocomp_ros::EmergencyMessage>> =
        std::sync::Mutex::new(Vec::new());
    static HOOK: std::sync::Once = std::sync::Once::new();
    STOPS.lock().unwrap_or_else(|p| p.into_inner()).push(stop);
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if let Ok(stops) = STOPS.try_lock() {
                for s in stops.iter() {
                    s.send(Duration::from_millis(100));
                }
            }
            default(info);
        }));
    });
}
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

static SHUTDOWN: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SHUTDOWN.store(true, Ordering::SeqCst);
}

/// SIGINT and SIGTERM ask the loop to stop (it then stops the robot).
pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// Wall-clock seconds since the epoch (ROS time). The adapter's clock; the
/// pipeline only sees differences from the node's start.
pub fn wall_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Whether SIGINT or SIGTERM asked the node to stop.
pub fn shutdown_requested() -> bool {
    SHUTDOWN.load(Ordering::SeqCst)
}

/// Connects, retrying while the master is not up. `name` is resolved
/// under the command line's ROS arguments and `$ROS_NAMESPACE`.
pub fn connect(link: &RosLink, name: &str) -> Result<Node, NodeError> {
    let mut o = NodeOptions::new(&link.master(), name);
    o.names = link.names(name)?;
    o.host = link.host();
    let t0 = Instant::now();
    let mut said = false;
    loop {
        match Node::new(o.clone()) {
            Ok(n) => return Ok(n),
            Err(e @ RosError::MasterUnreachable { .. })
                if t0.elapsed().as_secs_f64() < link.connect_timeout_s && !shutdown_requested() =>
            {
                if !said {
                    log::warn!(
                        "{}: {e}; retrying for up to {:.0} s",
                        o.names.node(),
                        link.connect_timeout_s
                    );
                    said = true;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Publishes tip velocities in the authors' or the CRTK form.
pub enum VelocityOut {
    Authors(Publisher<Vector3>),
    Crtk(Publisher<TwistStamped>, u32),
}

impl VelocityOut {
    pub fn new(node: &Node, o: &RosLink) -> Result<Self, NodeError> {
        let topic = o.velocity_topic();
        Ok(if o.crtk {
            VelocityOut::Crtk(node.advertise(&topic, false)?, 0)
        } else {
            VelocityOut::Authors(node.advertise(&topic, false)?)
        })
    }
    /// Sends `v` (OCT frame) in the robot frame.
    pub fn send(&mut self, v: TipVelocity, z_sign: f64, stamp_s: f64) {
        let v = if v.is_finite() { v } else { TipVelocity::ZERO };
        let lin = Vector3 {
            x: v.vx_mm_per_s,
            y: 0.0,
            z: z_sign * v.vz_mm_per_s,
        };
        match self {
            VelocityOut::Authors(p) => p.publish(&lin),
            VelocityOut::Crtk(p, seq) => {
                *seq = seq.wrapping_add(1);
                p.publish(&TwistStamped {
                    header: Header {
                        seq: *seq,
                        stamp: Time::from_s(stamp_s),
                        frame_id: String::new(),
                    },
                    linear: lin,
                    angular: Vector3::default(),
                })
            }
        }
    }
    /// Zero velocity, pre-encoded for the panic path.
    pub fn emergency(&self) -> mocomp_ros::EmergencyMessage {
        match self {
            VelocityOut::Authors(p) => p.emergency(&Vector3::default()),
            VelocityOut::Crtk(p, _) => p.emergency(&TwistStamped::default()),
        }
    }
    /// Zero velocity, several times: a single stop can be lost (authors).
    pub fn stop(&mut self, stamp_s: f64) {
        for _ in 0..5 {
            self.send(TipVelocity::ZERO, 1.0, stamp_s);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Receives tip velocities in either form (the twin's robot side).
pub enum VelocityIn {
    Authors(Subscriber<Vector3>),
    Crtk(Subscriber<TwistStamped>),
}

impl VelocityIn {
    pub fn try_recv(&self) -> Option<Result<Vector3, RosError>> {
        match self {
            VelocityIn::Authors(s) => s.try_recv(),
            VelocityIn::Crtk(s) => s.try_recv().map(|r| r.map(|m| m.linear)),
        }
    }
}

/// Receives the robot pose in either form: (x, y, z) in mm.
pub enum PoseIn {
    Authors(Subscriber<Transform>),
    Crtk(Subscriber<PoseStamped>),
}

impl PoseIn {
    pub fn try_recv(&self) -> Option<Result<Vector3, RosError>> {
        match self {
            PoseIn::Authors(s) => s.try_recv().map(|r| r.map(|m| m.translation)),
            PoseIn::Crtk(s) => s.try_recv().map(|r| r.map(|m| m.position)),
        }
    }
}

/// Publishes the robot pose in either form.
pub enum PoseOut {
    Authors(Publisher<Transform>),
    Crtk(Publisher<PoseStamped>, u32),
}

impl PoseOut {
    pub fn send(&mut self, p_mm: Vector3, stamp_s: f64) {
        match self {
            PoseOut::Authors(p) => p.publish(&Transform {
                translation: p_mm,
                rotation: Quaternion::default(),
            }),
            PoseOut::Crtk(p, seq) => {
                *seq = seq.wrapping_add(1);
                p.publish(&PoseStamped {
                    header: Header {
                        seq: *seq,
                        stamp: Time::from_s(stamp_s),
                        frame_id: String::new(),
                    },
                    position: p_mm,
                    orientation: Quaternion::default(),
                })
            }
        }
    }
}

/// Counts problems by reason and prints each reason the first few times.
#[derive(Default)]
pub struct Problems {
    pub counts: BTreeMap<String, u64>,
}

impl Problems {
    pub fn report(&mut self, who: &str, reason: &str, detail: &str) {
        let n = self.counts.entry(reason.to_string()).or_insert(0);
        *n += 1;
        if *n <= 3 {
            log::warn!("{who}: {reason}: {detail}");
        } else if *n == 4 {
            log::warn!("{who}: {reason}: (further ones counted, not logged)");
        }
    }
}

/// The node's private parameters: the parameter server's `~` tree
/// (flattened to `a/b` names), then the command line's `_name:=value`.
pub fn private_params(
    link: &RosLink,
    name: &str,
) -> Result<Vec<(String, mocomp_ros::xmlrpc::Value)>, NodeError> {
    let node = connect(link, name)?;
    let mut out = Vec::new();
    if let Some(tree) = node.get_param("~")? {
        crate::params::flatten("", &tree, &mut out);
    }
    out.extend(link.args.params.iter().cloned());
    Ok(out)
}
