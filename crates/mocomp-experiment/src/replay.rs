//! Replay: the loop's third adapter. The recorded scans and loop calls go
//! through a fresh pipeline and [`Driver`] (possibly with another segmenter
//! or controller) and its commands are compared with the recorded ones.
//! With the recorded settings the commands are reproduced exactly. Scans
//! recorded without their B-scans (a recording that kept one or none per
//! B5-scan) and scans the fault injector tampered with reuse their recorded
//! measurement, so their commands are reproduced exactly too, with any
//! segmenter: those scans are not segmented again.

use crate::config::ExperimentConfig;
use crate::setup::{make_insertion, trial_controller, SegmenterFactory};
use crate::ExperimentError;
use mocomp_core::{B5Scan, ScanGeometry, TipPosition, TipVelocity};
use mocomp_loop::{
    BscanArrival, CommandLoop, Driver, LoopError, LoopEvent, MeasuredScan, NoObserver, Perception,
    Plant, RetinaSample, ScanArrival, TrialStart,
};
use mocomp_perception::ScanMeasurement;
use std::collections::VecDeque;

/// The recorded robot reading, and what the replayed loop sent.
#[derive(Default)]
struct ReplayPlant {
    robot: Option<TipPosition>,
    sent: Option<TipVelocity>,
}

impl Plant for ReplayPlant {
    fn robot(&mut self, _t_s: f64) -> Option<TipPosition> {
        self.robot
    }
    fn send(&mut self, _t_s: f64, v: TipVelocity) -> Result<(), LoopError> {
        self.sent = Some(v);
        Ok(())
    }
}

/// A command that differs: when, and the recorded and replayed Z
/// velocities (mm/s; NaN where none was sent).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CommandDifference {
    pub t_s: f64,
    pub recorded_mm_per_s: f64,
    pub replayed_mm_per_s: f64,
}

/// How the replayed commands compare with the recorded ones.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct ReplayReport {
    pub trials: usize,
    pub scans: usize,
    /// Commands compared (scan and tick events that sent one).
    pub commands: usize,
    /// Bit-identical commands.
    pub identical: usize,
    /// Largest |replayed - recorded| Z velocity (mm/s).
    pub max_abs_diff_mm_per_s: f64,
    pub rms_diff_mm_per_s: f64,
    /// Scans whose replayed median ILM differs from the recorded one.
    pub measurements_differing: usize,
    /// Tampered (fault-injected) scans, whose recorded measurement was reused.
    pub tampered_reused: usize,
    /// Scans recorded without all their B-scans (the recording's B-scan
    /// policy kept one or none), whose recorded measurement was reused:
    /// they were not segmented again, with whatever segmenter replay ran.
    pub measurements_reused: usize,
    /// B-scan samples streamed ahead of their B5-scan, replayed as recorded
    /// (the B5-scan itself is recorded, and re-measured, only when whole).
    pub bscans_reused: usize,
    /// The first differing command.
    pub first_difference: Option<CommandDifference>,
    #[serde(skip)]
    sum_sq: f64,
}

struct TrialState {
    trial: usize,
    perception: Perception,
    driver: Driver,
    /// Measurements of scans not yet handed to the loop (FIFO, as the
    /// runner's pipeline stage); `None`: recorded without its images, the
    /// recorded measurement is used.
    measured: VecDeque<Option<ScanMeasurement>>,
}

/// Feeds recorded items through a fresh pipeline.
pub struct Replayer<'a> {
    cfg: ExperimentConfig,
    segmenters: &'a dyn SegmenterFactory,
    geometry: ScanGeometry,
    state: Option<TrialState>,
    pub report: ReplayReport,
}

impl<'a> Replayer<'a> {
    /// A replayer running `cfg`'s pipeline (the recorded config, possibly
    /// with another segmenter or controller).
    pub fn new(
        cfg: &ExperimentConfig,
        segmenters: &'a dyn SegmenterFactory,
    ) -> Result<Self, ExperimentError> {
        cfg.validate()?;
        Ok(Replayer {
            cfg: cfg.clone(),
            segmenters,
            geometry: cfg.twin.geometry,
            state: None,
            report: ReplayReport::default(),
        })
    }

    /// A new trial: fresh perception and loop, seeded as recorded.
    pub fn trial_start(&mut self, t: &TrialStart) -> Result<(), ExperimentError> {
        let controller = trial_controller(&self.cfg, t.seed)?;
        let insertion = make_insertion(&self.cfg, (t.tool_axis[0], t.tool_axis[1]))?;
        let segmenter = self.segmenters.make(&self.cfg.segmenter, t.seed)?;
        self.state = Some(TrialState {
            trial: t.trial,
            perception: Perception::new(segmenter, &self.geometry, t.seed),
            driver: Driver::new(
                t.trial,
                CommandLoop::new(&self.cfg.loop_config(), controller, insertion)?,
            ),
            measured: VecDeque::new(),
        });
        self.report.trials += 1;
        Ok(())
    }

    fn state(&mut self, trial: usize) -> Result<&mut TrialState, ExperimentError> {
        match self.state.as_mut() {
            Some(s) if s.trial == trial => Ok(s),
            _ => Err(ExperimentError::Recording(format!(
                "data of trial {trial} before its trial start"
            ))),
        }
    }

    /// A recorded B5-scan entered the pipeline: measure it now, as the
    /// runner did (the needle fit's random draws stay in step).
    pub fn scan(&mut self, trial: usize, scan: &B5Scan) -> Result<(), ExperimentError> {
        scan.check(&self.geometry)
            .map_err(|e| ExperimentError::Recording(format!("recorded scan {}: {e}", scan.seq)))?;
        let st = self.state(trial)?;
        let m = st.perception.measure(scan, &mut |_| false)?;
        st.measured.push_back(Some(m.measurement));
        self.report.scans += 1;
        Ok(())
    }

    /// A recorded B5-scan whose B-scans were not all recorded entered the
    /// pipeline: it cannot be measured again, so the measurement recorded
    /// with its loop call is used. (A recording keeps one policy, so the
    /// needle fit's random draws never mix measured and reused scans.)
    pub fn scan_without_images(&mut self, trial: usize) -> Result<(), ExperimentError> {
        self.state(trial)?.measured.push_back(None);
        self.report.scans += 1;
        Ok(())
    }

    fn compare(&mut self, t_s: f64, recorded: Option<TipVelocity>, replayed: Option<TipVelocity>) {
        let (Some(a), Some(b)) = (recorded, replayed) else {
            if recorded.is_some() != replayed.is_some() {
                self.report.commands += 1;
                self.report
                    .first_difference
                    .get_or_insert(CommandDifference {
                        t_s,
                        recorded_mm_per_s: recorded.map_or(f64::NAN, |v| v.vz_mm_per_s),
                        replayed_mm_per_s: replayed.map_or(f64::NAN, |v| v.vz_mm_per_s),
                    });
            }
            return;
        };
        self.report.commands += 1;
        let d = (b.vz_mm_per_s - a.vz_mm_per_s)
            .abs()
            .max((b.vx_mm_per_s - a.vx_mm_per_s).abs());
        if a == b {
            self.report.identical += 1;
        } else {
            self.report
                .first_difference
                .get_or_insert(CommandDifference {
                    t_s,
                    recorded_mm_per_s: a.vz_mm_per_s,
                    replayed_mm_per_s: b.vz_mm_per_s,
                });
        }
        let d = if d.is_finite() { d } else { f64::INFINITY };
        self.report.max_abs_diff_mm_per_s = self.report.max_abs_diff_mm_per_s.max(d);
        self.report.sum_sq += d * d;
        self.report.rms_diff_mm_per_s = (self.report.sum_sq / self.report.commands as f64).sqrt();
    }

    /// Re-issues one recorded loop call and compares its command.
    pub fn event(&mut self, e: &LoopEvent) -> Result<(), ExperimentError> {
        let mut plant = ReplayPlant::default();
        let obs = &mut NoObserver;
        match e {
            LoopEvent::Engage { trial, t_s, robot } => {
                self.state(*trial)?.driver.engage(*t_s, *robot, obs)?;
            }
            LoopEvent::Scan {
                trial,
                t_s,
                seq,
                robot,
                tampered,
                measurement,
                command,
                ..
            } => {
                let st = self.state(*trial)?;
                let measured = st.measured.pop_front().ok_or_else(|| {
                    ExperimentError::Recording(format!(
                        "scan {seq} reached the controller but was never recorded"
                    ))
                })?;
                let reused = measured.is_none();
                let m = match measured {
                    Some(m) if !*tampered => m,
                    _ => **measurement,
                };
                let differs = m.ilm_median_um != measurement.ilm_median_um;
                let arrival = ScanArrival {
                    at_s: *t_s,
                    measured: MeasuredScan {
                        measurement: m,
                        tampered: *tampered,
                    },
                    t_start_s: f64::NAN,
                    t_end_s: f64::NAN,
                    received_s: *t_s,
                };
                st.driver.scan(*t_s, &arrival, *robot, &mut plant, obs)?;
                self.report.tampered_reused += *tampered as usize;
                self.report.measurements_reused += reused as usize;
                self.report.measurements_differing += differs as usize;
                self.compare(*t_s, Some(*command), plant.sent);
            }
            LoopEvent::Tick {
                trial,
                t_s,
                robot,
                command,
                ..
            } => {
                let st = self.state(*trial)?;
                let v = st.driver.tick_now(*t_s, *robot, &mut plant, obs)?;
                self.compare(*t_s, *command, v);
            }
            LoopEvent::EndStep { trial, t_s, .. } => {
                self.state(*trial)?.driver.end_step(*t_s, obs)?;
            }
            LoopEvent::EndInjection { trial, t_s } => {
                self.state(*trial)?.driver.end_injection(*t_s, obs)?;
            }
            LoopEvent::Bscan {
                trial,
                t_s,
                seq,
                b,
                sample_t_s,
                dz_um,
            } => {
                let arrival = BscanArrival {
                    at_s: *t_s,
                    seq: *seq,
                    b: *b,
                    sample: RetinaSample {
                        t_s: *sample_t_s,
                        dz_um: *dz_um,
                    },
                };
                self.state(*trial)?.driver.bscan(*t_s, &arrival, obs)?;
                self.report.bscans_reused += 1;
            }
            LoopEvent::Supervisor { .. } => {}
        }
        Ok(())
    }
}
