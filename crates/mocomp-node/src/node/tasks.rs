//! The node's tasks: the operator's requests (`crate::task`) turned into
//! the loop a task runs, the pump, the retraction, and the end-of-step
//! rules of an insertion and an injection.

use super::{Counts, NodeLoop, RosPlant};
use crate::config::{NodeConfig, PumpType};
use crate::io::{self, PumpOut};
use crate::task::{self, TaskRequest};
use crate::NodeError;
use mocomp_core::TipVelocity;
use mocomp_experiment::runner::{make_insertion, trial_controller};
use mocomp_experiment::{ExperimentConfig, TaskConfig};
use mocomp_loop::{CommandLoop, Driver, LoopObserver, Phase, Plant, TrialStart};
use mocomp_ros::msg::RosString;
use mocomp_ros::{Node, Publisher, Subscriber};

/// The task topics: requests in, state and pump out.
pub(super) struct TaskPubs {
    pub(super) requests: Subscriber<RosString>,
    pub(super) state: Publisher<RosString>,
    pub(super) pump: Option<PumpOut>,
}

impl TaskPubs {
    pub(super) fn new(
        rn: &Node,
        hw: &NodeConfig,
        cfg: &ExperimentConfig,
    ) -> Result<Self, NodeError> {
        let rate = match &cfg.task {
            TaskConfig::Injection {
                rate_ml_per_min, ..
            } => *rate_ml_per_min,
            TaskConfig::HoldDistance { .. } => 1.0,
        };
        let topic = &hw.node.pump_topic;
        let pump = match (topic.is_empty(), hw.node.pump_type) {
            (true, _) => None,
            (false, PumpType::Bool) => Some(PumpOut::Bool(rn.advertise(topic, true)?)),
            (false, PumpType::Rate) => Some(PumpOut::Rate(rn.advertise(topic, true)?, rate)),
        };
        Ok(TaskPubs {
            requests: rn.subscribe(&hw.node.task_topic, 16)?,
            state: rn.advertise(&hw.node.task_state_topic, true)?,
            pump,
        })
    }
}

/// What the node is to start once it can (an injection needs the tool
/// axis from a pose first).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Pending {
    /// The experiment config's own task.
    Config,
    Request(TaskRequest),
}

/// A task under way.
pub(super) struct Active {
    pub(super) driver: Driver,
    pub(super) kind: TaskKind,
    pub(super) pump_on: bool,
    /// "At depth" said (an `insert` holding its depth).
    pub(super) at_depth_said: bool,
    /// A measured scan has reached this task's loop.
    pub(super) fed: bool,
}

/// What a task does. The pump runs in the injection phase of an `Inject`
/// only: an `Insert` holds its depth with the pump off until `inject
/// SECONDS` makes it an `Inject`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum TaskKind {
    Hold,
    Insert,
    Inject,
}

impl std::fmt::Display for TaskKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TaskKind::Hold => "hold",
            TaskKind::Insert => "insert",
            TaskKind::Inject => "inject",
        })
    }
}

/// What the node is doing.
pub(super) enum Mode {
    /// Zero velocity at 10 Hz.
    Idle,
    Task(Box<Active>),
    /// Withdrawing along Z from `from_z_um` (OCT depth) until `until_s`.
    Retract {
        from_z_um: Option<f64>,
        until_s: f64,
        next_s: f64,
    },
}

impl NodeLoop<'_> {
    /// Ends the task under way (its supervisor's counts kept).
    pub(super) fn close_task(&mut self) {
        if let Mode::Task(a) = std::mem::replace(&mut self.mode, Mode::Idle) {
            if let Some(s) = a.driver.command_loop().supervisor() {
                for (r, n) in s.counts() {
                    *self
                        .supervisor_counts
                        .entry(r.name().to_string())
                        .or_insert(0) += n;
                }
            }
        }
    }

    pub(super) fn say_state(&self, tasks: &mut TaskPubs, what: &str, counts: &mut Counts) {
        log::info!("{}: task: {what}", self.who);
        counts.tasks.push(what.to_string());
        tasks.state.publish(&RosString {
            data: what.to_string(),
        });
    }

    fn set_pump(&self, tasks: &mut TaskPubs, a: &mut Active, on: bool) {
        if a.pump_on != on {
            a.pump_on = on;
            log::info!("{}: pump {}", self.who, if on { "on" } else { "off" });
            if let Some(p) = tasks.pump.as_mut() {
                p.send(on);
            }
        }
    }

    /// Starts the pending task if it can start now.
    pub(super) fn start_pending(
        &mut self,
        t: f64,
        tasks: &mut TaskPubs,
        obs: &mut dyn LoopObserver,
        counts: &mut Counts,
    ) -> Result<(), NodeError> {
        let Some(p) = self.pending else { return Ok(()) };
        let (cfg, kind) = match p {
            Pending::Config => (
                self.base.clone(),
                if matches!(self.base.task, TaskConfig::Injection { .. }) {
                    TaskKind::Inject
                } else {
                    TaskKind::Hold
                },
            ),
            Pending::Request(r) => {
                let Some(c) = task::config_for(self.base, r) else {
                    return Ok(());
                };
                let kind = match r {
                    TaskRequest::Hold => TaskKind::Hold,
                    TaskRequest::Insert { .. } => TaskKind::Insert,
                    _ => TaskKind::Inject,
                };
                (c, kind)
            }
        };
        let injection = matches!(cfg.task, TaskConfig::Injection { .. });
        if injection && self.tool_axis.is_none() {
            if !self.waiting_said {
                log::info!(
                    "{}: {kind}: waiting for the robot's pose (the needle's axis)",
                    self.who
                );
                self.waiting_said = true;
            }
            return Ok(());
        }
        self.pending = None;
        self.waiting_said = false;
        self.close_task();
        let axis = self.tool_axis.unwrap_or((0.0, 1.0));
        let controller = trial_controller(&cfg, cfg.seed)?;
        let insertion = make_insertion(&cfg, axis)?;
        // The config's task starts at the node's origin (its recording
        // replays to the same commands); a request starts when it came.
        let start_s = if p == Pending::Config { 0.0 } else { t };
        let lp = CommandLoop::starting_at(&cfg.loop_config(), controller, insertion, start_s)?;
        let trial = self.tasks_started;
        self.tasks_started += 1;
        obs.trial_start(&TrialStart {
            trial,
            seed: cfg.seed,
            tool_axis: [axis.0, axis.1],
        })?;
        self.mode = Mode::Task(Box::new(Active {
            driver: Driver::new(trial, lp).with_predictions(),
            kind,
            pump_on: false,
            at_depth_said: false,
            fed: false,
        }));
        let what = match &cfg.task {
            TaskConfig::Injection {
                target_depth,
                volume_ml,
                rate_ml_per_min,
                ..
            } => format!(
                "{kind}: inserting to relative depth {target_depth} along ({:.3}, {:.3}){}",
                axis.0,
                axis.1,
                if kind == TaskKind::Inject {
                    format!(
                        ", then {:.1} s of injection",
                        60.0 * volume_ml / rate_ml_per_min
                    )
                } else {
                    String::new()
                }
            ),
            TaskConfig::HoldDistance { .. } => "hold: holding the distance".to_string(),
        };
        self.say_state(tasks, &what, counts);
        Ok(())
    }

    /// One operator request.
    pub(super) fn on_request(
        &mut self,
        text: &str,
        t: f64,
        plant: &mut RosPlant,
        tasks: &mut TaskPubs,
        counts: &mut Counts,
    ) {
        let r = match task::parse(text) {
            Ok(r) => r,
            Err(e) => {
                counts.problems.report(self.who, "bad task request", &e);
                tasks.state.publish(&RosString {
                    data: format!("rejected: {e}"),
                });
                return;
            }
        };
        log::info!("{}: request `{}`", self.who, text.trim());
        match r {
            TaskRequest::Stop | TaskRequest::Retract => {
                if let Mode::Task(mut a) = std::mem::replace(&mut self.mode, Mode::Idle) {
                    self.set_pump(tasks, &mut a, false);
                    self.mode = Mode::Task(a);
                }
                self.close_task();
                self.pending = None;
                plant
                    .vel
                    .send(TipVelocity::ZERO, plant.z_sign, io::wall_s());
                if r == TaskRequest::Retract {
                    let speed = task::retract_mm_per_s(self.base);
                    let dur_s = self.hw.robot.retract_um / 1000.0 / speed;
                    self.mode = Mode::Retract {
                        from_z_um: plant.robot(t).map(|p| p.z_um),
                        until_s: t + dur_s * 1.5 + 0.5,
                        next_s: t,
                    };
                    self.say_state(
                        tasks,
                        &format!(
                            "retract: {:.0} um at {speed} mm/s",
                            self.hw.robot.retract_um
                        ),
                        counts,
                    );
                } else {
                    self.say_state(tasks, "stopped", counts);
                }
            }
            TaskRequest::Inject {
                depth: None,
                seconds,
            } => {
                let ok = match &mut self.mode {
                    Mode::Task(a) if a.kind == TaskKind::Insert => {
                        let took = a.driver.restart_injection(t, seconds);
                        if took {
                            a.kind = TaskKind::Inject;
                        }
                        took
                    }
                    _ => false,
                };
                if ok {
                    self.say_state(
                        tasks,
                        &format!("inject: {seconds:.1} s at the depth reached"),
                        counts,
                    );
                } else {
                    let e =
                        "`inject SECONDS` needs an insertion at its depth (`insert DEPTH` first)";
                    counts.problems.report(self.who, "bad task request", e);
                    tasks.state.publish(&RosString {
                        data: format!("rejected: {e}"),
                    });
                }
            }
            r => self.pending = Some(Pending::Request(r)),
        }
    }

    /// The retraction under way: up along Z until far enough or too long.
    pub(super) fn retract(
        &mut self,
        t: f64,
        plant: &mut RosPlant,
        tasks: &mut TaskPubs,
        counts: &mut Counts,
    ) {
        let Mode::Retract {
            from_z_um,
            until_s,
            next_s,
        } = &mut self.mode
        else {
            return;
        };
        if from_z_um.is_none() {
            *from_z_um = plant.robot(t).map(|p| p.z_um);
        }
        let far = match (*from_z_um, plant.robot(t)) {
            (Some(z0), Some(p)) => z0 - p.z_um >= self.hw.robot.retract_um,
            _ => false,
        };
        if far || t >= *until_s {
            plant
                .vel
                .send(TipVelocity::ZERO, plant.z_sign, io::wall_s());
            self.mode = Mode::Idle;
            self.say_state(
                tasks,
                if far {
                    "retracted"
                } else {
                    "retract: timed out (no pose)"
                },
                counts,
            );
            return;
        }
        if t >= *next_s {
            *next_s = t + 0.01;
            let v = TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: -task::retract_mm_per_s(self.base),
            };
            plant.vel.send(v, plant.z_sign, io::wall_s());
            plant.commands += 1;
        }
    }

    /// The task's end-of-step rules: the insertion's time-out, a
    /// supervisor abort, the pump, the injection's end.
    pub(super) fn end_of_step(
        &mut self,
        t: f64,
        plant: &mut RosPlant,
        tasks: &mut TaskPubs,
        obs: &mut dyn LoopObserver,
        counts: &mut Counts,
    ) -> Result<(), NodeError> {
        let Mode::Task(mut a) = std::mem::replace(&mut self.mode, Mode::Idle) else {
            return Ok(());
        };
        let end = a.driver.end_step(t, obs)?;
        let mut over: Option<String> = None;
        if end.stop {
            over = Some(format!("{}: insertion timed out; stopped", a.kind));
        }
        if end.aborted {
            over = Some(format!(
                "{}: aborted by the supervisor (pump stopped)",
                a.kind
            ));
        }
        let phase = a.driver.command_loop().phase();
        if over.is_none() && phase == Phase::Inject {
            if a.kind == TaskKind::Inject {
                self.set_pump(tasks, &mut a, true);
                if a.driver.end_injection(t, obs)? {
                    over = Some("inject: done (volume delivered); stopped".into());
                }
            } else if !a.at_depth_said {
                a.at_depth_said = true;
                self.say_state(tasks, "insert: at depth, holding it (pump off)", counts);
            }
        }
        if over.is_none() && phase == Phase::Done {
            over = Some(format!("{}: done; stopped", a.kind));
        }
        match over {
            Some(what) => {
                self.set_pump(tasks, &mut a, false);
                plant
                    .vel
                    .send(TipVelocity::ZERO, plant.z_sign, io::wall_s());
                self.mode = Mode::Task(a);
                self.close_task();
                self.say_state(tasks, &what, counts);
            }
            None => self.mode = Mode::Task(a),
        }
        Ok(())
    }
}
