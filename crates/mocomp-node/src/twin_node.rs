//! `mocomp twin-node`: the twin as an OCT and a robot over a real ROS
//! master. It publishes each B5-scan's B-scans at their acquisition stamps
//! and the robot pose, takes velocity commands, and measures the true
//! tip-to-retina error from the node's announced engagement instant, so a
//! run over ROS compares with an in-process run of the same seed.

use crate::config::RosLink;
use crate::io::{self, PoseOut, Problems, VelocityIn};
use crate::NodeError;
use mocomp_core::{B5Scan, ScanSource, TipRobot, TipVelocity};
use mocomp_experiment::{ExperimentConfig, Phase, Sample};
use mocomp_loop::TrialStart;
use mocomp_record::{Recorder, RunInfo};
use mocomp_ros::msg::{Float64, Image, Vector3};
use mocomp_ros::{Publisher, Subscriber};
use mocomp_twin::{Motion, Twin};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

/// What the twin-node runs with.
#[derive(Debug, Clone, PartialEq)]
pub struct TwinNodeSettings {
    pub ros: RosLink,
    /// Robot z = z_sign x OCT depth, as the node expects it.
    pub z_sign: f64,
    /// Node name.
    pub name: String,
    /// Stop after this much twin time (s; infinite: until SIGINT/SIGTERM).
    /// Up to the config's duration the eye moves exactly as in an
    /// in-process run of the same seed.
    pub duration_s: f64,
    /// The robot publishes its pose at this rate (Hz).
    pub pose_rate_hz: f64,
    /// Fault injection: stop publishing the pose after this long (s).
    pub pose_stop_after_s: Option<f64>,
    /// The robot stops if no command arrives for this long (s); 0: never.
    pub command_timeout_s: f64,
    /// Record the published scans, the commands received and the truth.
    pub record: Option<PathBuf>,
    /// Which published B-scans the recording stores.
    pub record_bscans: mocomp_record::BscanPolicy,
    /// Write the twin's ground-truth figures as JSON here on exit.
    pub stats: Option<PathBuf>,
    /// Where the node announces its engagement instant (ROS time, s): the
    /// reference of the ground-truth errors. Not heard (another node): the
    /// arrival of the first non-zero command.
    pub engaged_topic: String,
    /// The pump trigger the twin's syringe pump obeys (`std_msgs/Bool`).
    pub pump_topic: String,
    /// Real-time scheduling of the simulated hardware (SCHED_FIFO 45).
    pub realtime: crate::realtime::Realtime,
}

impl TwinNodeSettings {
    /// Checks every value; the message names it.
    pub fn validate(&self) -> Result<(), NodeError> {
        self.ros.validate()?;
        let bad = |m: &str| Err(NodeError::Config(m.into()));
        if self.z_sign != 1.0 && self.z_sign != -1.0 {
            return Err(NodeError::Config(format!(
                "--z-sign must be 1 or -1, got {}",
                self.z_sign
            )));
        }
        if !(self.pose_rate_hz.is_finite()
            && self.pose_rate_hz > 0.0
            && self.pose_rate_hz <= 1000.0)
        {
            return bad("--pose-rate must be in (0, 1000] Hz");
        }
        if !(self.command_timeout_s.is_finite() && self.command_timeout_s >= 0.0) {
            return bad("--command-timeout must be a non-negative number of seconds");
        }
        if self.duration_s.is_nan() || self.duration_s <= 0.0 {
            return bad("--duration must be a positive number of seconds");
        }
        Ok(())
    }
}

/// The distance at `t` from the (time-ordered) recent samples, linearly
/// interpolated; the nearest end outside them.
fn distance_at(recent: &VecDeque<(f64, f64)>, t: f64) -> f64 {
    let mut prev: Option<(f64, f64)> = None;
    for &(ti, di) in recent {
        if ti >= t {
            return match prev {
                Some((tp, dp)) if ti > tp => dp + (di - dp) * (t - tp) / (ti - tp),
                _ => di,
            };
        }
        prev = Some((ti, di));
    }
    prev.map_or(f64::NAN, |p| p.1)
}

/// The twin's side of the run: what it heard, and the truth it saw.
struct TwinRun<'a> {
    s: &'a TwinNodeSettings,
    /// The config's injection length (s; 0 for a hold task).
    inject_len_s: f64,
    who: String,
    twin: Twin,
    recorder: Option<Recorder>,
    problems: Problems,
    last_cmd_s: f64,
    last_cmd: TipVelocity,
    stopped_by_watchdog: bool,
    received: u64,
    scans: u64,
    /// (twin time, reference distance): the node's announced engagement
    /// instant, else the first non-zero command's arrival.
    engaged_at: Option<(f64, f64)>,
    announced: bool,
    /// (t, true distance) of the last second, to look up the distance at
    /// an announced instant that arrives a transport latency later.
    recent: VecDeque<(f64, f64)>,
    /// (t, true distance) from the reference instant on.
    distances: Vec<(f64, f64)>,
    last_nonzero_s: f64,
    next_pose_s: f64,
    next_sample_s: f64,
    pump: Pump,
}

/// The twin's syringe pump and what the injection did.
#[derive(Debug, Default)]
struct Pump {
    on: bool,
    /// Pumped time counted up to here (twin time, s).
    since_s: f64,
    /// Time pumped so far (s).
    pumped_s: f64,
    /// The tip's relative depth while pumping: least and most.
    min_depth: f64,
    max_depth: f64,
    vitreous: bool,
    rpe: bool,
    started_at_s: Option<f64>,
}

/// The twin-node's topics.
struct TwinTopics {
    images: Publisher<Image>,
    pose: PoseOut,
    vel: VelocityIn,
    engaged_in: Subscriber<Float64>,
    pump_in: Subscriber<mocomp_ros::msg::Bool>,
}

/// Runs the twin of `cfg` (its eye, motion and twin settings) as an OCT
/// and a robot until SIGINT/SIGTERM or `s.duration_s`.
pub fn run_twin_node(cfg: &ExperimentConfig, s: &TwinNodeSettings) -> Result<(), NodeError> {
    s.validate()?;
    cfg.validate()?;
    io::install_signal_handlers();
    let seed = cfg.seed;
    // The motion table of an in-process run of this config and seed (a
    // physiological motion's draws depend on its length); longer runs get
    // a longer, different table.
    let (_, run_len_s) = mocomp_experiment::runner::trials_and_length(cfg);
    let horizon = if s.duration_s <= run_len_s {
        run_len_s
    } else if s.duration_s.is_finite() {
        s.duration_s
    } else {
        3600.0
    };
    let motion = Motion::new(&cfg.motion, seed, horizon + 1.0)
        .map_err(|e| NodeError::Config(e.to_string()))?;
    let mut twin =
        Twin::new(&cfg.twin, motion, seed, true).map_err(|e| NodeError::Config(e.to_string()))?;
    // The same start as an in-process run of this seed.
    mocomp_experiment::runner::place_tip(cfg, &mut twin, seed);
    // The simulated hardware, like real hardware on its own machine, does
    // not wait behind the node (45: above the node's default 40).
    let sched = crate::realtime::apply(s.realtime, 45, &[]);
    let rn = io::connect(&s.ros, &s.name)?;
    let who = rn.name().to_string();
    log::info!("{who}: scheduling: {sched}");
    let mut topics = TwinTopics {
        images: rn.advertise(&s.ros.image_topic, false)?,
        pose: if s.ros.crtk {
            PoseOut::Crtk(rn.advertise(&s.ros.pose_topic(), false)?, 0)
        } else {
            PoseOut::Authors(rn.advertise(&s.ros.pose_topic(), false)?)
        },
        vel: if s.ros.crtk {
            VelocityIn::Crtk(rn.subscribe(&s.ros.velocity_topic(), 256)?)
        } else {
            VelocityIn::Authors(rn.subscribe(&s.ros.velocity_topic(), 256)?)
        },
        engaged_in: rn.subscribe(&s.engaged_topic, 4)?,
        pump_in: rn.subscribe(&s.pump_topic, 16)?,
    };
    let mut recorder = match &s.record {
        Some(path) => Some(Recorder::create_with(
            path,
            &RunInfo {
                source: "twin-node".into(),
                config_toml: cfg.to_toml(),
            },
            &mocomp_record::RecordOptions {
                bscans: s.record_bscans,
                ..mocomp_record::RecordOptions::default()
            },
        )?),
        None => None,
    };
    if let Some(r) = recorder.as_mut() {
        let ax = twin.tool_axis();
        r.record_trial(&TrialStart {
            trial: 0,
            seed,
            tool_axis: [ax.0, ax.1],
        })?;
    }
    log::info!(
        "{who}: OCT on {}, robot pose on {}, commands from {} (seed {seed})",
        topics.images.topic(),
        s.ros.pose_topic(),
        s.ros.velocity_topic()
    );
    let inject_len_s = match &cfg.task {
        mocomp_experiment::TaskConfig::Injection {
            volume_ml,
            rate_ml_per_min,
            ..
        } => 60.0 * volume_ml / rate_ml_per_min,
        mocomp_experiment::TaskConfig::HoldDistance { .. } => 0.0,
    };
    let mut run = TwinRun {
        s,
        inject_len_s,
        who,
        twin,
        recorder,
        problems: Problems::default(),
        last_cmd_s: f64::NEG_INFINITY,
        last_cmd: TipVelocity::ZERO,
        stopped_by_watchdog: false,
        received: 0,
        scans: 0,
        engaged_at: None,
        announced: false,
        recent: VecDeque::new(),
        distances: Vec::new(),
        last_nonzero_s: f64::NEG_INFINITY,
        next_pose_s: 0.0,
        next_sample_s: 0.0,
        pump: Pump {
            min_depth: f64::INFINITY,
            max_depth: f64::NEG_INFINITY,
            ..Pump::default()
        },
    };
    let result = run.run(&mut topics, &rn);
    let finished = run.recorder.take().map(|r| r.finish());
    run.report()?;
    rn.shutdown();
    if let Some(f) = finished {
        f?;
    }
    result
}

impl TwinRun<'_> {
    fn run(&mut self, topics: &mut TwinTopics, rn: &mocomp_ros::Node) -> Result<(), NodeError> {
        let t0 = io::wall_s();
        let g = *self.twin.geometry();
        let mut scan = B5Scan::allocate(&g, true);
        let mut row_major = Vec::new();
        loop {
            let t = io::wall_s() - t0;
            if io::shutdown_requested() || t >= self.s.duration_s {
                return Ok(());
            }
            if let Some(why) = rn.shutdown_requested() {
                log::info!("{}: shut down over ROS ({why})", self.who);
                return Ok(());
            }
            self.twin.advance_to(t);
            // Only needed until the node's engagement instant is heard.
            if !self.announced {
                self.recent.push_back((t, self.twin.truth().distance_um()));
                while self.recent.front().is_some_and(|r| t - r.0 > 1.0) {
                    self.recent.pop_front();
                }
            }
            self.read_engagement(&topics.engaged_in, t0);
            self.run_pump(&topics.pump_in, t);
            self.read_commands(&topics.vel, t)?;
            self.watchdog(t)?;
            if self.twin.poll_scan(t, &mut scan)? {
                self.scans += 1;
                publish_scan(&mut topics.images, &scan, t0, &mut row_major);
                if let Some(r) = self.recorder.as_mut() {
                    r.record_scan(0, &scan)?;
                }
            }
            self.publish_pose(&mut topics.pose, t, t0)?;
            self.sample_truth(t)?;
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// The pump: on and off as triggered; while on, where the tip is.
    fn run_pump(&mut self, pump_in: &Subscriber<mocomp_ros::msg::Bool>, t: f64) {
        while let Some(m) = pump_in.try_recv() {
            match m {
                Ok(b) if b.data != self.pump.on => {
                    let p = &mut self.pump;
                    if b.data {
                        p.since_s = t;
                        p.started_at_s.get_or_insert(t);
                    }
                    p.on = b.data;
                    log::info!(
                        "{}: pump {} at {t:.2} s",
                        self.who,
                        if b.data { "on" } else { "off" }
                    );
                }
                Ok(_) => {}
                Err(e) => {
                    self.problems
                        .report(&self.who, "undecodable pump trigger", &e.to_string())
                }
            }
        }
        if self.pump.on {
            let d = self.twin.truth().relative_depth();
            let p = &mut self.pump;
            p.pumped_s += t - p.since_s;
            p.since_s = t;
            p.min_depth = p.min_depth.min(d);
            p.max_depth = p.max_depth.max(d);
            p.vitreous |= d < 0.0;
            p.rpe |= d > 1.0;
        }
    }

    /// The injection's outcome as the in-process runner judges it: a bleb
    /// when the whole volume went in between the ILM and the RPE.
    fn injection(&self) -> serde_json::Value {
        let p = &self.pump;
        let Some(start) = p.started_at_s else {
            return serde_json::Value::Null;
        };
        let pumped_s = p.pumped_s;
        let outcome = if p.rpe {
            "rpe_violation"
        } else if p.vitreous {
            "vitreous"
        } else if pumped_s + 1e-6 >= self.inject_len_s - 0.05 {
            "bleb"
        } else {
            "incomplete"
        };
        serde_json::json!({
            "outcome": outcome,
            "started_at_s": start,
            "pumped_s": pumped_s,
            "expected_s": self.inject_len_s,
            "min_relative_depth": p.min_depth,
            "max_relative_depth": p.max_depth,
        })
    }

    fn read_engagement(&mut self, engaged_in: &Subscriber<Float64>, t0: f64) {
        while let Some(m) = engaged_in.try_recv() {
            match m {
                Ok(v) if v.data.is_finite() && !self.announced => {
                    let te = v.data - t0;
                    self.engaged_at = Some((te, distance_at(&self.recent, te)));
                    self.announced = true;
                }
                Ok(_) => {}
                Err(e) => self
                    .problems
                    .report(&self.who, "undecodable engagement", &e.to_string()),
            }
        }
    }

    fn read_commands(&mut self, vel: &VelocityIn, t: f64) -> Result<(), NodeError> {
        while let Some(m) = vel.try_recv() {
            match m {
                Ok(v) if v.x.is_finite() && v.z.is_finite() => {
                    let cmd = TipVelocity {
                        vx_mm_per_s: v.x,
                        vz_mm_per_s: self.s.z_sign * v.z,
                    };
                    self.twin.command(t, cmd)?;
                    if let Some(r) = self.recorder.as_mut() {
                        r.record_command(t, cmd)?;
                    }
                    self.received += 1;
                    self.last_cmd_s = t;
                    self.last_cmd = cmd;
                    self.stopped_by_watchdog = false;
                    if cmd != TipVelocity::ZERO {
                        self.last_nonzero_s = t;
                        if self.engaged_at.is_none() {
                            self.engaged_at = Some((t, self.twin.truth().distance_um()));
                        }
                    }
                }
                Ok(_) => self
                    .problems
                    .report(&self.who, "non-finite command", "robot stopped"),
                Err(e) => self
                    .problems
                    .report(&self.who, "undecodable command", &e.to_string()),
            }
        }
        Ok(())
    }

    /// The robot stops when commands stop coming.
    fn watchdog(&mut self, t: f64) -> Result<(), NodeError> {
        let timeout_s = self.s.command_timeout_s;
        if timeout_s > 0.0
            && !self.stopped_by_watchdog
            && self.last_cmd != TipVelocity::ZERO
            && t - self.last_cmd_s > timeout_s
        {
            self.problems.report(
                &self.who,
                "command timeout",
                "no command for too long; robot stopped",
            );
            self.twin.command(t, TipVelocity::ZERO)?;
            self.stopped_by_watchdog = true;
            self.last_cmd = TipVelocity::ZERO;
        }
        Ok(())
    }

    fn publish_pose(&mut self, pose: &mut PoseOut, t: f64, t0: f64) -> Result<(), NodeError> {
        let pose_on = self.s.pose_stop_after_s.is_none_or(|s| t < s);
        if pose_on && t >= self.next_pose_s {
            self.next_pose_s = t + 1.0 / self.s.pose_rate_hz;
            if let Some(p) = self.twin.measured(t) {
                if let Some(r) = self.recorder.as_mut() {
                    r.record_robot(p)?;
                }
                pose.send(
                    Vector3 {
                        x: p.x_um / 1000.0,
                        y: 0.0,
                        z: self.s.z_sign * p.z_um / 1000.0,
                    },
                    io::orientation_for(self.twin.tool_axis(), self.s.z_sign),
                    t0 + p.t_s,
                );
            }
        }
        Ok(())
    }

    /// The true distance every 10 ms (and its error from the reference).
    fn sample_truth(&mut self, t: f64) -> Result<(), NodeError> {
        if t < self.next_sample_s {
            return Ok(());
        }
        self.next_sample_s = t + 0.01;
        let truth = self.twin.truth();
        let d0 = self.engaged_at.map(|e| e.1);
        if d0.is_some() {
            self.distances.push((t, truth.distance_um()));
        }
        if let Some(r) = self.recorder.as_mut() {
            r.record_truth(&Sample {
                trial: 0,
                t_s: t,
                phase: if d0.is_some() {
                    Phase::Hold
                } else {
                    Phase::Warmup
                },
                stage_z_um: truth.stage_z_um,
                retina_z_um: truth.ilm_under_tip_um,
                needle_tip_z_um: truth.tip_z_um,
                distance_um: truth.distance_um(),
                distance_error_um: d0.map_or(0.0, |d0| truth.distance_um() - d0),
                relative_depth: truth.relative_depth(),
                command_mm_per_s: self.last_cmd.vz_mm_per_s,
                scan_seq: None,
                ilm_measured_um: None,
            })?;
        }
        Ok(())
    }

    /// Errors while the robot was being driven: from the first to the last
    /// non-zero command (after that the node has stopped the robot, and
    /// the retina moving away from a still needle is not a tracking error).
    fn report(&self) -> Result<(), NodeError> {
        let d0 = self.engaged_at.map_or(f64::NAN, |e| e.1);
        let errors: Vec<(f64, f64)> = self
            .distances
            .iter()
            .map(|&(t, d)| (t, d - d0))
            .filter(|(t, _)| *t <= self.last_nonzero_s)
            .collect();
        let (mut max_abs, mut sum_sq) = (0.0f64, 0.0f64);
        for &(_, e) in &errors {
            max_abs = max_abs.max(e.abs());
            sum_sq += e * e;
        }
        let rms = if errors.is_empty() {
            f64::NAN
        } else {
            (sum_sq / errors.len() as f64).sqrt()
        };
        log::info!(
            "{}: {} B5-scans published, {} commands received, last {:+.4} mm/s; distance error while driven: max {max_abs:.1} um, RMS {rms:.1} um; problems {:?}",
            self.who, self.scans, self.received, self.last_cmd.vz_mm_per_s, self.problems.counts
        );
        let Some(path) = &self.s.stats else {
            return Ok(());
        };
        let stats = serde_json::json!({
            "scans": self.scans,
            "commands_received": self.received,
            "last_command_mm_per_s": [self.last_cmd.vx_mm_per_s, self.last_cmd.vz_mm_per_s],
            "engaged_at_s": self.engaged_at.map(|e| e.0),
            "reference": if self.announced { "announced engagement" } else { "first non-zero command" },
            "driven_s": self.engaged_at.map(|e| self.last_nonzero_s - e.0),
            // (twin time s, distance error um) every 50 ms while driven.
            "error_series": errors
                .iter()
                .step_by(5)
                .map(|(t, e)| [(t * 1000.0).round() / 1000.0, (e * 100.0).round() / 100.0])
                .collect::<Vec<_>>(),
            "max_abs_error_um": max_abs,
            "rms_error_um": rms,
            "stopped_by_watchdog": self.stopped_by_watchdog,
            "injection": self.injection(),
            "problems": self.problems.counts,
        });
        let text = serde_json::to_string_pretty(&stats).unwrap_or_default() + "\n";
        std::fs::write(path, text).map_err(|source| NodeError::Write {
            path: path.clone(),
            source,
        })
    }
}

/// A B5-scan's B-scans on the image topic, stamped at acquisition.
fn publish_scan(images: &mut Publisher<Image>, scan: &B5Scan, t0: f64, row_major: &mut Vec<u8>) {
    let n = scan.bscans.len();
    for (b, img) in scan.bscans.iter().enumerate() {
        img.to_row_major(row_major);
        images.publish(&Image::mono8(
            (scan.seq * n as u64 + b as u64) as u32,
            t0 + scan.t_bscan_s[b],
            "oct",
            img.a_scans(),
            img.rows(),
            std::mem::take(row_major),
        ));
    }
}
