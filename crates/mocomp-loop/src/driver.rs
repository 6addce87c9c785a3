//! The closed loop once. A [`Driver`] takes timed inputs (a B-scan's
//! retinal sample or a measured B5-scan with the time it reaches the
//! controller, a robot reading, the current time) and makes the command
//! loop's calls in one fixed order, sends the commands through a [`Plant`]
//! and tells a [`LoopObserver`] every call (what a recording logs). The
//! twin runner (simulated time, simulated processing), the ROS node (wall
//! time, a perception thread) and replay (recorded calls) are adapters
//! around it: where inputs come from is theirs, the loop is this.
//!
//! One step at time `t`: engage if due, then every arrival due by `t` in
//! arrival order (a B5-scan's own B-scans never after it), then the
//! between-scan command if one is due. The end-of-step rules (insertion
//! time-out, abort, the pump's end) follow with [`Driver::end_step`] and
//! [`Driver::end_injection`], after the adapter's own bookkeeping.

use crate::command_loop::{CommandLoop, ScanStep, StepEnd};
use crate::events::{Fired, LoopEvent, LoopObserver, Phase};
use crate::perception::{MeasuredScan, RetinaSample};
use crate::LoopError;
use mocomp_core::{TipPosition, TipVelocity};
use std::collections::VecDeque;

/// The robot side of the loop, as an adapter provides it.
pub trait Plant {
    /// The robot's tip reading at `t_s` (`None`: none, or too old).
    fn robot(&mut self, t_s: f64) -> Option<TipPosition>;
    /// Sends `v` to the robot at `t_s`.
    fn send(&mut self, t_s: f64, v: TipVelocity) -> Result<(), LoopError>;
}

/// A B-scan's retinal sample on its way to the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BscanArrival {
    /// When it reaches the controller (s).
    pub at_s: f64,
    /// Its B5-scan and its slot there.
    pub seq: u64,
    pub b: usize,
    pub sample: RetinaSample,
}

/// A measured B5-scan on its way to the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanArrival {
    /// When it reaches the controller (s): its processing is done.
    pub at_s: f64,
    pub measured: MeasuredScan,
    /// Its acquisition window (s).
    pub t_start_s: f64,
    pub t_end_s: f64,
    /// When its last B-scan reached the pipeline (s).
    pub received_s: f64,
}

/// A scan the controller acted on, as the last call delivered it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeliveredScan {
    /// When it reached the controller (s).
    pub t_s: f64,
    pub arrival: ScanArrival,
    /// The task phase after it.
    pub phase: Phase,
    /// The command sent (through the supervisor).
    pub command: TipVelocity,
    /// The insertion reached its target with it.
    pub inserted: bool,
    /// The controller's predicted retinal displacement then (um), where an
    /// observer is active or [`Driver::with_predictions`] asked for it.
    pub predicted_um: Option<f64>,
}

/// What one [`Driver::step`] did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepReport {
    /// Compensation engaged in this step.
    pub engaged: bool,
    /// A scan of this step ended the insertion (the injection starts).
    pub inserted: bool,
    /// The last command sent in this step, if any.
    pub sent: Option<TipVelocity>,
}

/// The loop of one trial: a [`CommandLoop`] and the arrivals on their way
/// to it. Nothing is allocated per scan once the queues have grown, unless
/// an observer is active (a recorder: its events are built then).
pub struct Driver {
    trial: usize,
    lp: CommandLoop,
    bscans: VecDeque<BscanArrival>,
    scans: VecDeque<ScanArrival>,
    /// Interventions of the call under way.
    fired: Vec<Fired>,
    /// Interventions since the adapter last took them.
    interventions: Vec<Fired>,
    delivered: Vec<DeliveredScan>,
    /// Predict at every delivered scan even without an active observer.
    predictions: bool,
}

impl Driver {
    /// The loop of trial `trial` around `lp`.
    pub fn new(trial: usize, lp: CommandLoop) -> Self {
        Driver {
            trial,
            lp,
            bscans: VecDeque::with_capacity(16),
            scans: VecDeque::with_capacity(16),
            fired: Vec::with_capacity(8),
            interventions: Vec::with_capacity(8),
            delivered: Vec::with_capacity(4),
            predictions: false,
        }
    }

    /// Every delivered scan carries the controller's prediction (the ROS
    /// node publishes it); otherwise only an active observer's do.
    pub fn with_predictions(mut self) -> Self {
        self.predictions = true;
        self
    }

    pub fn trial(&self) -> usize {
        self.trial
    }

    /// The command loop (phase, controller, supervisor).
    pub fn command_loop(&self) -> &CommandLoop {
        &self.lp
    }

    /// A B-scan's sample is on its way (in the order of acquisition).
    /// An arrival time that is not a number is due at once (it must not
    /// block what comes after it).
    pub fn push_bscan(&mut self, mut a: BscanArrival) {
        if a.at_s.is_nan() {
            a.at_s = f64::NEG_INFINITY;
        }
        self.bscans.push_back(a);
    }

    /// A measured B5-scan is on its way (in the order of acquisition). Its
    /// own B-scans' samples reach the controller no later than it does.
    /// An arrival time that is not a number is due at once.
    pub fn push_scan(&mut self, mut a: ScanArrival) {
        if a.at_s.is_nan() {
            a.at_s = f64::NEG_INFINITY;
        }
        let seq = a.measured.measurement.seq;
        for e in self.bscans.iter_mut().filter(|e| e.seq == seq) {
            e.at_s = e.at_s.min(a.at_s);
        }
        self.scans.push_back(a);
    }

    /// Scans the last [`Self::deliver`] (or [`Self::step`]) handed to the
    /// controller.
    pub fn delivered(&self) -> &[DeliveredScan] {
        &self.delivered
    }

    /// Supervisor interventions since the last call of this.
    pub fn take_interventions(&mut self) -> std::vec::Drain<'_, Fired> {
        self.interventions.drain(..)
    }

    /// One step at `t`: engage if due, deliver what is due, tick if due.
    pub fn step(
        &mut self,
        t: f64,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<StepReport, LoopError> {
        let engaged = self.engage_if_due(t, plant, obs)?;
        let mut sent = self.deliver(t, plant, obs)?;
        if let Some(v) = self.tick(t, plant, obs)? {
            sent = Some(v);
        }
        Ok(StepReport {
            engaged,
            inserted: self.delivered.iter().any(|d| d.inserted),
            sent,
        })
    }

    /// Engages compensation if it is due at `t`; says whether it did.
    pub fn engage_if_due(
        &mut self,
        t: f64,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<bool, LoopError> {
        if !self.lp.engage_due(t) {
            return Ok(false);
        }
        let robot = plant.robot(t);
        self.engage(t, robot, obs)?;
        Ok(true)
    }

    /// Engages compensation at `t` (replay: when the recording did).
    pub fn engage(
        &mut self,
        t: f64,
        robot: Option<TipPosition>,
        obs: &mut dyn LoopObserver,
    ) -> Result<(), LoopError> {
        self.lp.engage(t, robot);
        obs.event(&LoopEvent::Engage {
            trial: self.trial,
            t_s: t,
            robot,
        })
    }

    /// Hands every arrival due by `t` to the controller, in order (the
    /// scans among them are then in [`Self::delivered`]); returns the last
    /// command sent.
    pub fn deliver(
        &mut self,
        t: f64,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<Option<TipVelocity>, LoopError> {
        self.delivered.clear();
        let mut sent = None;
        loop {
            let next_scan = self.scans.front().map(|p| p.at_s).filter(|&d| d <= t);
            if let Some(&e) = self.bscans.front() {
                if e.at_s <= t && next_scan.is_none_or(|d| e.at_s <= d) {
                    self.bscans.pop_front();
                    self.bscan(t, &e, obs)?;
                    continue;
                }
            }
            if next_scan.is_none() {
                break;
            }
            let Some(a) = self.scans.pop_front() else {
                break;
            };
            let robot = plant.robot(t);
            let step = self.scan(t, &a, robot, plant, obs)?;
            sent = Some(step.command);
        }
        Ok(sent)
    }

    /// One B-scan's sample reaches the controller at `t`.
    pub fn bscan(
        &mut self,
        t: f64,
        e: &BscanArrival,
        obs: &mut dyn LoopObserver,
    ) -> Result<(), LoopError> {
        self.lp.on_bscan(t, e.b, e.sample.t_s, e.sample.dz_um);
        if obs.active() {
            obs.event(&LoopEvent::Bscan {
                trial: self.trial,
                t_s: t,
                seq: e.seq,
                b: e.b,
                sample_t_s: e.sample.t_s,
                dz_um: e.sample.dz_um,
            })?;
        }
        Ok(())
    }

    /// A measured B5-scan reaches the controller at `t`, the robot read as
    /// `robot`; its command goes to `plant`.
    pub fn scan(
        &mut self,
        t: f64,
        a: &ScanArrival,
        robot: Option<TipPosition>,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<ScanStep, LoopError> {
        let m = &a.measured.measurement;
        let fired = &mut self.fired;
        let step = self.lp.on_scan(t, m, robot, &mut |f| fired.push(f))?;
        self.report_fired(obs)?;
        plant.send(t, step.command)?;
        let predicted_um = if self.predictions || obs.active() {
            self.lp.controller().retina_prediction_um(t)
        } else {
            None
        };
        if obs.active() {
            obs.event(&LoopEvent::Scan {
                trial: self.trial,
                t_s: t,
                seq: m.seq,
                robot,
                tampered: a.measured.tampered,
                measurement: Box::new(*m),
                command: step.command,
                predicted_um,
            })?;
        }
        self.delivered.push(DeliveredScan {
            t_s: t,
            arrival: *a,
            phase: self.lp.phase(),
            command: step.command,
            inserted: step.inserted,
            predicted_um,
        });
        Ok(step)
    }

    /// The between-scan command, if one is due at `t`.
    pub fn tick(
        &mut self,
        t: f64,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<Option<TipVelocity>, LoopError> {
        if !self.lp.tick_due(t) {
            return Ok(None);
        }
        let robot = plant.robot(t);
        self.tick_now(t, robot, plant, obs)
    }

    /// The between-scan command at `t` (replay: when the recording had
    /// one); `None` once the task is done (nothing is sent).
    pub fn tick_now(
        &mut self,
        t: f64,
        robot: Option<TipPosition>,
        plant: &mut dyn Plant,
        obs: &mut dyn LoopObserver,
    ) -> Result<Option<TipVelocity>, LoopError> {
        let fired = &mut self.fired;
        let sent = self.lp.on_tick(t, robot, &mut |f| fired.push(f));
        self.report_fired(obs)?;
        if let Some(v) = sent {
            plant.send(t, v)?;
        }
        if obs.active() {
            obs.event(&LoopEvent::Tick {
                trial: self.trial,
                t_s: t,
                robot,
                command: sent,
                predicted_um: self.lp.controller().retina_prediction_um(t),
            })?;
        }
        Ok(sent)
    }

    /// End of a step: the insertion time-out and a supervisor abort.
    pub fn end_step(&mut self, t: f64, obs: &mut dyn LoopObserver) -> Result<StepEnd, LoopError> {
        let end = self.lp.end_step(t);
        if end.stop || end.aborted {
            obs.event(&LoopEvent::EndStep {
                trial: self.trial,
                t_s: t,
                stop: end.stop,
                aborted: end.aborted,
            })?;
        }
        Ok(end)
    }

    /// Restarts the injection's clock (see
    /// [`CommandLoop::restart_injection`]); not a recorded call.
    pub fn restart_injection(&mut self, t: f64, len_s: f64) -> bool {
        self.lp.restart_injection(t, len_s)
    }

    /// After the adapter's bookkeeping: the injection ends when the pump
    /// has delivered the volume. Returns whether the robot must be stopped.
    pub fn end_injection(&mut self, t: f64, obs: &mut dyn LoopObserver) -> Result<bool, LoopError> {
        let over = self.lp.end_injection(t);
        if over {
            obs.event(&LoopEvent::EndInjection {
                trial: self.trial,
                t_s: t,
            })?;
        }
        Ok(over)
    }

    /// New interventions go to the observer and the adapter's log.
    fn report_fired(&mut self, obs: &mut dyn LoopObserver) -> Result<(), LoopError> {
        for f in self.fired.drain(..) {
            if obs.active() {
                obs.event(&LoopEvent::Supervisor {
                    trial: self.trial,
                    t_s: f.t_s,
                    reason: f.reason.to_string(),
                })?;
            }
            self.interventions.push(f);
        }
        Ok(())
    }
}
