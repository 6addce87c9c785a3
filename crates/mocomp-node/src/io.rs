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
    /// The next pose: position (mm) and orientation.
    pub fn try_recv(&self) -> Option<Result<(Vector3, Quaternion), RosError>> {
        match self {
            PoseIn::Authors(s) => s.try_recv().map(|r| r.map(|m| (m.translation, m.rotation))),
            PoseIn::Crtk(s) => s.try_recv().map(|r| r.map(|m| (m.position, m.orientation))),
        }
    }
}

/// `v` rotated by the unit quaternion `q`.
fn rotate(q: &Quaternion, v: [f64; 3]) -> [f64; 3] {
    let u = [q.x, q.y, q.z];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let c1 = cross(u, v);
    let c2 = cross(u, c1);
    [
        v[0] + 2.0 * (q.w * c1[0] + c2[0]),
        v[1] + 2.0 * (q.w * c1[1] + c2[1]),
        v[2] + 2.0 * (q.w * c1[2] + c2[2]),
    ]
}

/// The needle's direction in the OCT frame (x along the fast axis, z
/// down), unit length, from the end effector's orientation `q` and the
/// needle's axis in the end effector's frame: `None` when `q` is not a
/// rotation or the needle lies in the B-scan's normal.
pub fn tool_axis(q: &Quaternion, needle_axis: [f64; 3], z_sign: f64) -> Option<(f64, f64)> {
    let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if !(n.is_finite() && (n - 1.0).abs() < 0.01) {
        return None;
    }
    let q = Quaternion {
        x: q.x / n,
        y: q.y / n,
        z: q.z / n,
        w: q.w / n,
    };
    let d = rotate(&q, needle_axis);
    let (ax, az) = (d[0], z_sign * d[2]);
    let len = (ax * ax + az * az).sqrt();
    (len.is_finite() && len > 1e-6).then(|| (ax / len, az / len))
}

/// The orientation whose rotation takes the end effector's +Z to the
/// needle's direction `axis` (OCT frame): what the twin's robot reports.
pub fn orientation_for(axis: (f64, f64), z_sign: f64) -> Quaternion {
    let b = [axis.0, 0.0, z_sign * axis.1];
    let (cx, cy, w) = (-b[1], b[0], 1.0 + b[2]);
    let n = (cx * cx + cy * cy + w * w).sqrt();
    if n < 1e-9 {
        // Straight down the robot's -Z: half a turn about X.
        return Quaternion {
            x: 1.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
    }
    Quaternion {
        x: cx / n,
        y: cy / n,
        z: 0.0,
        w: w / n,
    }
}

/// The pump trigger: `std_msgs/Bool` (on/off) or `std_msgs/Float64`
/// (the rate in ml/min, 0 off).
pub enum PumpOut {
    Bool(Publisher<mocomp_ros::msg::Bool>),
    Rate(Publisher<mocomp_ros::msg::Float64>, f64),
}

impl PumpOut {
    pub fn send(&mut self, on: bool) {
        match self {
            PumpOut::Bool(p) => p.publish(&mocomp_ros::msg::Bool { data: on }),
            PumpOut::Rate(p, rate) => p.publish(&mocomp_ros::msg::Float64 {
                data: if on { *rate } else { 0.0 },
            }),
        }
    }
}

/// Publishes the robot pose in either form.
pub enum PoseOut {
    Authors(Publisher<Transform>),
    Crtk(Publisher<PoseStamped>, u32),
}

impl PoseOut {
    pub fn send(&mut self, p_mm: Vector3, orientation: Quaternion, stamp_s: f64) {
        match self {
            PoseOut::Authors(p) => p.publish(&Transform {
                translation: p_mm,
                rotation: orientation,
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
                    orientation,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The twin's orientation gives back its needle axis, for both frames'
    /// signs; identity is a vertical needle; a non-rotation is none.
    #[test]
    fn the_tool_axis_comes_from_the_orientation() {
        for z_sign in [1.0, -1.0] {
            for tan in [0.0f64, 0.3, 1.2] {
                let n = (1.0 + tan * tan).sqrt();
                let axis = (tan / n, 1.0 / n);
                let q = orientation_for(axis, z_sign);
                let back = tool_axis(&q, [0.0, 0.0, 1.0], z_sign).unwrap();
                assert!(
                    (back.0 - axis.0).abs() < 1e-12 && (back.1 - axis.1).abs() < 1e-12,
                    "{z_sign} {tan}: {back:?}"
                );
            }
        }
        let down = tool_axis(&Quaternion::default(), [0.0, 0.0, -1.0], -1.0).unwrap();
        assert_eq!(down, (0.0, 1.0));
        let zero = Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
        assert!(tool_axis(&zero, [0.0, 0.0, 1.0], -1.0).is_none());
        assert!(tool_axis(&Quaternion::default(), [0.0, 1.0, 0.0], -1.0).is_none());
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
