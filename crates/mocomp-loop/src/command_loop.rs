//! The command side of the loop: task phases, controller, insertion,
//! supervisor. Pure: time and robot readings come in as arguments.
//!
//! It is driven by a few calls, which are also what a recording logs:
//! [`CommandLoop::engage`] (when [`CommandLoop::engage_due`]),
//! [`CommandLoop::on_scan`] (a processed scan reaches the controller),
//! [`CommandLoop::on_bscan`] (a streamed B-scan's sample),
//! [`CommandLoop::on_tick`] (the command rate between scans),
//! [`CommandLoop::end_step`] and [`CommandLoop::end_injection`]
//! (time-outs, aborts, the end of an injection). [`crate::Driver`] makes
//! these calls in the one order every adapter shares.

use crate::config::{ControllerConfig, LoopConfig, TaskConfig};
use crate::engage::EngageRule;
use crate::events::{Fired, Phase};
use crate::LoopError;
use mocomp_control::{
    Controller, InsertionController, InsertionState, Reason, ReasonSet, Supervisor, TipPlace,
};
use mocomp_core::{TipPosition, TipVelocity};
use mocomp_perception::ScanMeasurement;

/// What a processed scan did to the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanStep {
    /// The command to send (already through the supervisor).
    pub command: TipVelocity,
    /// The insertion reached its target with this scan (the injection starts).
    pub inserted: bool,
}

/// What [`CommandLoop::end_step`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepEnd {
    /// The task ended now: the robot must be stopped (zero, not supervised).
    pub stop: bool,
    /// A supervisor retraction aborted the injection.
    pub aborted: bool,
}

/// The command side of the loop: task phases, controller, insertion,
/// supervisor. Pure: time and robot readings come in as arguments.
pub struct CommandLoop {
    phase: Phase,
    controller: Box<dyn Controller>,
    insertion: Option<InsertionController>,
    supervisor: Option<Supervisor>,
    prev_fired: ReasonSet,
    engage: EngageRule,
    timeout_s: f64,
    inject_len_s: f64,
    t_inject_start: f64,
    insertion_ff: bool,
    tick_period_s: Option<f64>,
    next_tick_s: f64,
    requested: TipVelocity,
    insertion_cmd: TipVelocity,
    last_scan: Option<ScanMeasurement>,
}

/// The insertion command plus, if enabled, the predicted retinal velocity.
fn with_feedforward(v: TipVelocity, enabled: bool, c: &dyn Controller, t: f64) -> TipVelocity {
    match c.retina_velocity_um_per_s(t).filter(|_| enabled) {
        Some(ff) if ff.is_finite() => TipVelocity {
            vx_mm_per_s: v.vx_mm_per_s,
            vz_mm_per_s: v.vz_mm_per_s + ff / 1000.0,
        },
        _ => v,
    }
}

impl CommandLoop {
    /// The loop of `cfg`'s task around `controller`; `insertion` is required
    /// for an injection task.
    pub fn new(
        cfg: &LoopConfig,
        controller: Box<dyn Controller>,
        insertion: Option<InsertionController>,
    ) -> Result<Self, LoopError> {
        Self::starting_at(cfg, controller, insertion, 0.0)
    }

    /// [`Self::new`] for a task that starts at `start_s` (a node given a
    /// new task while it runs): the warm-up, the insertion's time-out and
    /// the supervisor's data age count from then.
    pub fn starting_at(
        cfg: &LoopConfig,
        controller: Box<dyn Controller>,
        insertion: Option<InsertionController>,
        start_s: f64,
    ) -> Result<Self, LoopError> {
        let engage = EngageRule::new(&cfg.task, cfg.scan_period_s).starting_at(start_s);
        let warmup_s = engage.warmup_s();
        let (timeout_s, inject_len_s) = match &cfg.task {
            TaskConfig::Injection {
                insertion_timeout_s,
                volume_ml,
                rate_ml_per_min,
                ..
            } => (*insertion_timeout_s, 60.0 * volume_ml / rate_ml_per_min),
            TaskConfig::HoldDistance { .. } => (f64::INFINITY, 0.0),
        };
        let is_injection = matches!(cfg.task, TaskConfig::Injection { .. });
        if is_injection != insertion.is_some() {
            return Err(LoopError::Config(
                "an injection task needs an insertion controller (and a hold task none)".into(),
            ));
        }
        let is_paper = matches!(cfg.controller, ControllerConfig::Paper { .. });
        let supervised = cfg.supervisor.enabled && (!is_paper || cfg.supervisor.supervise_paper);
        let supervisor = if supervised {
            Some(
                Supervisor::new(cfg.supervisor.rules, start_s)
                    .map_err(|e| LoopError::Config(e.to_string()))?,
            )
        } else {
            None
        };
        // Commands between scans: the predictive controller's rate; a
        // supervised paper controller is re-checked at 100 Hz.
        let (tick_period_s, insertion_ff) = match &cfg.controller {
            ControllerConfig::Predictive(p) => (Some(p.command_period_s), p.insertion_feedforward),
            ControllerConfig::Paper { .. } => (supervised.then_some(0.01), false),
        };
        let phase = if is_injection {
            Phase::Insert
        } else if warmup_s > 0.0 {
            Phase::Warmup
        } else {
            Phase::Hold
        };
        Ok(CommandLoop {
            phase,
            controller,
            insertion,
            supervisor,
            prev_fired: ReasonSet::EMPTY,
            engage,
            timeout_s: start_s + timeout_s,
            inject_len_s,
            t_inject_start: f64::NAN,
            insertion_ff,
            tick_period_s,
            next_tick_s: start_s,
            requested: TipVelocity::ZERO,
            insertion_cmd: TipVelocity::ZERO,
            last_scan: None,
        })
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }
    /// Longest warm-up including the wait for a turning point (s).
    pub fn max_warmup_s(&self) -> f64 {
        self.engage.max_warmup_s()
    }
    /// When the injection started (NaN before).
    pub fn inject_start_s(&self) -> f64 {
        self.t_inject_start
    }
    pub fn inject_len_s(&self) -> f64 {
        self.inject_len_s
    }
    /// Restarts the injection's clock at `t` for `len_s` (an operator's
    /// "inject" after an insertion that holds the depth): the loop keeps
    /// compensating in the retina and ends `len_s` from now. Only in the
    /// injection phase; returns whether it took.
    pub fn restart_injection(&mut self, t: f64, len_s: f64) -> bool {
        if self.phase != Phase::Inject || !(len_s.is_finite() && len_s >= 0.0) {
            return false;
        }
        self.t_inject_start = t;
        self.inject_len_s = len_s;
        true
    }
    pub fn controller(&self) -> &dyn Controller {
        self.controller.as_ref()
    }
    /// The supervisor, if this loop is supervised.
    pub fn supervisor(&self) -> Option<&Supervisor> {
        self.supervisor.as_ref()
    }
    /// Rules active at the last command.
    pub fn fired(&self) -> ReasonSet {
        self.prev_fired
    }

    /// Whether compensation engages now (warm-up over and, if asked, the
    /// retina at a turning point). `robot` is read only if it does.
    pub fn engage_due(&self, t: f64) -> bool {
        self.phase == Phase::Warmup && self.engage.due(t)
    }

    /// Engages compensation at `t` (call when [`Self::engage_due`]).
    pub fn engage(&mut self, t: f64, robot: Option<TipPosition>) {
        self.phase = Phase::Hold;
        if let Some(m) = self.last_scan {
            self.controller.anchor(t, &m, robot, TipPlace::AboveRetina);
        }
    }

    /// The supervisor (if any) filters `requested`; new interventions go to
    /// `log`. The controller learns what was sent.
    fn supervise(
        &mut self,
        t: f64,
        requested: TipVelocity,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> TipVelocity {
        let v = match self.supervisor.as_mut() {
            Some(s) => {
                let (v, fired) = s.filter(t, requested, robot);
                for r in fired.without(self.prev_fired).iter() {
                    log(Fired {
                        t_s: t,
                        reason: r.name(),
                    });
                }
                self.prev_fired = fired;
                v
            }
            None if requested.is_finite() => requested,
            None => TipVelocity::ZERO,
        };
        self.controller.sent(t, v);
        v
    }

    /// A processed scan reaches the controller at `t`.
    pub fn on_scan(
        &mut self,
        t: f64,
        m: &ScanMeasurement,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> Result<ScanStep, LoopError> {
        let mut inserted = false;
        // The supervisor judges the scan first: a scan it finds bad (too
        // little ILM, an implausible jump) must not end the insertion. A
        // wrongly segmented scan can put the tip's relative depth at the
        // target while the tip is still above the ILM (faults campaign, seed
        // 2 trial 5, streamed: the median ILM jumped 175 um, the depth read
        // 0.39 at -0.1, and the pump started in the vitreous).
        let good = match self.supervisor.as_mut() {
            Some(s) => s.on_scan(t, m, robot),
            None => true,
        };
        self.requested = match self.phase {
            Phase::Warmup => {
                self.controller.observe(t, m, robot);
                self.engage.observe(t, m, self.controller.as_ref());
                TipVelocity::ZERO
            }
            Phase::Hold | Phase::Inject => self.controller.on_scan(t, m, robot),
            Phase::Insert => {
                self.controller.observe(t, m, robot);
                let ins = self
                    .insertion
                    .as_mut()
                    .ok_or(LoopError::InsertWithoutInsertion)?;
                // On a bad scan the insertion coasts on its last command
                // (the supervisor holds after `coast_scans` of them).
                if good {
                    self.insertion_cmd = ins.on_scan(m);
                }
                if ins.state() == InsertionState::Reached {
                    self.phase = Phase::Inject;
                    inserted = true;
                    self.t_inject_start = t;
                    self.controller.anchor(t, m, robot, TipPlace::InRetina);
                    self.controller
                        .on_tick(t, robot)
                        .unwrap_or(TipVelocity::ZERO)
                } else {
                    with_feedforward(
                        self.insertion_cmd,
                        self.insertion_ff,
                        self.controller.as_ref(),
                        t,
                    )
                }
            }
            Phase::Done => TipVelocity::ZERO,
        };
        self.last_scan = Some(*m);
        let command = self.supervise(t, self.requested, robot, log);
        Ok(ScanStep { command, inserted })
    }

    /// One B-scan's retinal sample (slot `b`, acquired at `t_s`) reaches
    /// the controller at `t`, ahead of its B5-scan (a streaming pipeline).
    /// It changes no command by itself: the controller folds it into its
    /// estimate, and the next tick or scan acts on it.
    pub fn on_bscan(&mut self, t: f64, b: usize, t_s: f64, dz_um: f64) {
        if self.phase != Phase::Done {
            self.controller.observe_bscan(t, b, t_s, dz_um);
        }
    }

    /// Whether a between-scan command is due at `t` (advances the schedule).
    pub fn tick_due(&mut self, t: f64) -> bool {
        match self.tick_period_s {
            // A time that is not finite is never due (and cannot loop).
            Some(tp) if t.is_finite() && t + 1e-9 >= self.next_tick_s => {
                while self.next_tick_s <= t + 1e-9 {
                    self.next_tick_s += tp;
                }
                true
            }
            _ => false,
        }
    }

    /// The between-scan command at `t` (call when [`Self::tick_due`]);
    /// `None` once the task is done (nothing is sent).
    pub fn on_tick(
        &mut self,
        t: f64,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> Option<TipVelocity> {
        self.requested = match self.phase {
            Phase::Hold | Phase::Inject => {
                self.controller.on_tick(t, robot).unwrap_or(self.requested)
            }
            Phase::Insert => with_feedforward(
                self.insertion_cmd,
                self.insertion_ff,
                self.controller.as_ref(),
                t,
            ),
            Phase::Warmup | Phase::Done => TipVelocity::ZERO,
        };
        if self.phase == Phase::Done {
            None
        } else {
            Some(self.supervise(t, self.requested, robot, log))
        }
    }

    /// End of a time step, before the caller's bookkeeping of the injection:
    /// the insertion time-out and a supervisor abort.
    pub fn end_step(&mut self, t: f64) -> StepEnd {
        let mut e = StepEnd::default();
        if self.phase == Phase::Insert && t > self.timeout_s {
            self.phase = Phase::Done;
            e.stop = true;
        }
        // A supervisor retraction stops the pump: the injection is aborted.
        if self.phase == Phase::Inject && self.prev_fired.contains(Reason::Retract) {
            e.aborted = true;
            self.phase = Phase::Done;
        }
        e
    }

    /// After the caller's bookkeeping: the injection ends when the pump has
    /// delivered the volume. Returns whether the robot must be stopped.
    pub fn end_injection(&mut self, t: f64) -> bool {
        if self.phase == Phase::Inject && t >= self.t_inject_start + self.inject_len_s {
            self.phase = Phase::Done;
            true
        } else {
            false
        }
    }
}

impl CommandLoop {
    /// Whether this is an injection task.
    pub fn is_injection(&self) -> bool {
        self.insertion.is_some()
    }
}
