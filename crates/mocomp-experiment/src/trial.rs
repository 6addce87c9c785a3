//! One trial in the twin: the twin runner's adapter around the loop's
//! [`Driver`]. A discrete-time simulation at the twin's physics step; the
//! twin hands out B-scans and B5-scans as they are acquired, faults act on
//! them, perception measures them, and each measurement reaches the driver
//! when the simulated pipeline is done with it (its latency from the
//! twin's timing model, never from the wall clock, so runs are
//! bit-reproducible).

use crate::config::ExperimentConfig;
use crate::faults::Faults;
use crate::results::{Intervention, RunResult, ScanEvent, TrialOutcome};
use crate::setup::{make_controller, make_insertion, place_tip, trial_motion, SegmenterFactory};
use crate::ExperimentError;
use mocomp_core::{B5Scan, ScanSource, TipPosition, TipRobot, TipVelocity};
use mocomp_loop::{
    BscanArrival, CommandLoop, Driver, LoopError, LoopObserver, MeasuredScan, Perception, Phase,
    Plant, Sample, ScanArrival, TrialStart,
};
use mocomp_perception::Corruption;
use mocomp_twin::{Twin, TwinTruth};
use std::collections::BTreeMap;

/// The twin as the loop's robot, with the command and encoder faults.
struct TwinPlant<'a> {
    twin: &'a mut Twin,
    faults: &'a mut Faults,
}

impl Plant for TwinPlant<'_> {
    fn robot(&mut self, t_s: f64) -> Option<TipPosition> {
        let reading = self.twin.measured(t_s);
        self.faults.robot(t_s, reading)
    }
    /// The robot is told `v` unless the lost-command fault eats it.
    fn send(&mut self, t_s: f64, v: TipVelocity) -> Result<(), LoopError> {
        if !self.faults.lose_command() {
            self.twin
                .command(t_s, v)
                .map_err(|e| LoopError::Robot(Box::new(e)))?;
        }
        Ok(())
    }
}

/// A B5-scan streaming through the pipeline B-scan by B-scan.
struct StreamFrame {
    seq: u64,
    /// A fault drops the whole scan (decided at its first B-scan).
    dropped: bool,
    corrupt: Option<Corruption>,
    /// A latency spike (fault), drawn at its first B-scan: it holds up the
    /// B-scans from there on and the whole scan.
    spike_s: f64,
    /// B-scans measured so far.
    next: usize,
    /// When the pipeline is free for its next B-scan.
    free_s: f64,
}

/// The simulated processing stage: perception, faults, and when each
/// measurement is done.
struct Pipeline {
    perception: Perception,
    /// Each B-scan is measured as it is acquired.
    stream: bool,
    /// B-scan time and each B-scan's share of the processing time (s).
    bscan_s: f64,
    share_s: f64,
    n_bscans: usize,
    a_scans: usize,
    frame: Option<StreamFrame>,
    /// When the pipeline is free for the next B5-scan (s).
    free_s: f64,
}

impl Pipeline {
    /// B-scan `b` of the B5-scan `f` was acquired: a new frame draws its
    /// faults, and the B-scan is measured unless its frame was dropped.
    fn bscan(
        &mut self,
        f: &B5Scan,
        b: usize,
        faults: &mut Faults,
        driver: &mut Driver,
    ) -> Result<(), ExperimentError> {
        if b == 0 {
            let dropped = faults.drop_scan(f.t_start_s);
            let corrupt = if dropped {
                None
            } else {
                faults.wrong_draw(self.a_scans)
            };
            let spike_s = if dropped {
                0.0
            } else {
                faults.latency_spike_s()
            };
            self.frame = Some(StreamFrame {
                seq: f.seq,
                dropped,
                corrupt,
                spike_s,
                next: 0,
                free_s: self.free_s + spike_s,
            });
        }
        let Some(mut fr) = self.frame.take() else {
            return Ok(());
        };
        if fr.seq == f.seq && !fr.dropped {
            self.measure_bscan(&mut fr, f, b, driver)?;
        }
        self.frame = Some(fr);
        Ok(())
    }

    /// Measures B-scan `b` of a streaming frame; its sample reaches the
    /// controller when the pipeline is done with it.
    fn measure_bscan(
        &mut self,
        fr: &mut StreamFrame,
        scan: &B5Scan,
        b: usize,
        driver: &mut Driver,
    ) -> Result<(), ExperimentError> {
        let sample = self
            .perception
            .measure_bscan(scan, b, fr.corrupt.as_ref())?;
        let acquired = scan
            .t_bscan_s
            .get(b)
            .map_or(f64::NAN, |t| t + 0.5 * self.bscan_s);
        fr.free_s = fr.free_s.max(acquired) + self.share_s;
        fr.next = b + 1;
        if let Some(sample) = sample {
            driver.push_bscan(BscanArrival {
                at_s: fr.free_s,
                seq: scan.seq,
                b,
                sample,
            });
        }
        Ok(())
    }

    /// A completed B5-scan: its measurement (unless a fault dropped it),
    /// and its processing time.
    fn scan(
        &mut self,
        scan: &B5Scan,
        twin: &mut Twin,
        faults: &mut Faults,
        driver: &mut Driver,
    ) -> Result<Option<(MeasuredScan, f64)>, ExperimentError> {
        if !self.stream {
            if faults.drop_scan(scan.t_start_s) {
                return Ok(None);
            }
            let measured = self
                .perception
                .measure(scan, &mut |l| faults.wrong_scan(l))?;
            let d_s = twin.draw_processing_s() + faults.latency_spike_s();
            return Ok(Some((measured, d_s)));
        }
        match self.frame.take() {
            Some(fr) if fr.seq == scan.seq && fr.dropped => Ok(None),
            Some(mut fr) if fr.seq == scan.seq => {
                for b in fr.next..self.n_bscans {
                    self.measure_bscan(&mut fr, scan, b, driver)?;
                }
                let m = self.perception.finish(scan)?;
                let d_s = twin.draw_processing_s() + fr.spike_s;
                let measured = MeasuredScan {
                    measurement: m,
                    tampered: fr.corrupt.is_some(),
                };
                Ok(Some((measured, d_s)))
            }
            _ => Err(ExperimentError::Recording(format!(
                "scan {} arrived without its B-scans streaming in",
                scan.seq
            ))),
        }
    }
}

/// Where the injection's tip has been.
fn track_depth(outcome: &mut TrialOutcome, d: f64) {
    outcome.min_relative_depth = outcome.min_relative_depth.min(d);
    outcome.max_relative_depth = outcome.max_relative_depth.max(d);
    if d < 0.0 {
        outcome.vitreous = true;
    }
    if d > 1.0 {
        outcome.rpe_violation = true;
    }
}

/// A scan the loop acted on: its sequence number and median ILM (um).
#[derive(Debug, Clone, Copy)]
struct ActedOn {
    seq: u64,
    ilm_um: Option<f64>,
}

/// One trial under way: the twin, its faults, the simulated pipeline and
/// the loop's driver, with the trial's bookkeeping.
struct TwinTrial {
    trial: usize,
    twin: Twin,
    faults: Faults,
    pipe: Pipeline,
    driver: Driver,
    scan: B5Scan,
    /// The Z command in force.
    command: TipVelocity,
    t_engage: f64,
    /// The distance errors count from (engagement, or the injection's start).
    ref_distance: f64,
    /// The last scan acted on since the last sample.
    pending_event: Option<ActedOn>,
    outcome: TrialOutcome,
}

impl TwinTrial {
    /// A fresh eye, needle and robot for trial `trial` of `cfg`.
    fn new(
        cfg: &ExperimentConfig,
        segmenters: &dyn SegmenterFactory,
        trial: usize,
        seed: u64,
        max_len_s: f64,
        observer: &mut dyn LoopObserver,
    ) -> Result<Self, ExperimentError> {
        let motion = trial_motion(cfg, seed, max_len_s)?;
        let controller = make_controller(&cfg.controller, &motion, cfg.duration_s.max(max_len_s))?;
        let segmenter = segmenters.make(&cfg.segmenter, seed)?;
        let mut twin = Twin::new(&cfg.twin, motion, seed, segmenter.needs_pixels())
            .map_err(|e| ExperimentError::Config(e.to_string()))?;
        let g = *twin.geometry();
        place_tip(cfg, &mut twin, seed);
        let tool_axis = twin.tool_axis();
        let insertion = make_insertion(cfg, tool_axis)?;
        let lp = CommandLoop::new(&cfg.loop_config(), controller, insertion)?;
        let perception = Perception::new(segmenter, &g, seed);
        observer.trial_start(&TrialStart {
            trial,
            seed,
            tool_axis: [tool_axis.0, tool_axis.1],
        })?;
        // Streaming: each B-scan takes its share of the B5-scan's mean
        // processing time (twin timing) as soon as it is acquired.
        let stream =
            cfg.pipeline.stream_bscans && perception.streams() && lp.controller().uses_bscans();
        let pipe = Pipeline {
            perception,
            stream,
            bscan_s: cfg.twin.timing.bscan_s,
            share_s: cfg.twin.timing.processing_s / g.n_bscans.max(1) as f64,
            n_bscans: g.n_bscans,
            a_scans: g.a_scans,
            frame: None,
            free_s: 0.0,
        };
        let driver = Driver::new(trial, lp);
        let t_engage = if driver.command_loop().phase() == Phase::Hold {
            0.0
        } else {
            f64::INFINITY
        };
        let ref_distance = twin.truth().distance_um();
        Ok(TwinTrial {
            trial,
            twin,
            faults: Faults::new(&cfg.faults, seed),
            pipe,
            driver,
            scan: B5Scan::allocate(&g, true),
            command: TipVelocity::ZERO,
            t_engage,
            ref_distance,
            pending_event: None,
            outcome: TrialOutcome::new(trial),
        })
    }

    /// B-scans and B5-scans acquired by `t` enter the pipeline.
    fn acquire(&mut self, t: f64, observer: &mut dyn LoopObserver) -> Result<(), ExperimentError> {
        // Streaming: each B-scan enters the pipeline once acquired.
        while let Some((b, f)) = self.pipe.stream.then(|| self.twin.poll_bscan()).flatten() {
            self.pipe.bscan(f, b, &mut self.faults, &mut self.driver)?;
        }
        // A completed B5-scan enters the pipeline (unless a fault drops it).
        if !self.twin.poll_scan(t, &mut self.scan)? {
            return Ok(());
        }
        let measured = self.pipe.scan(
            &self.scan,
            &mut self.twin,
            &mut self.faults,
            &mut self.driver,
        )?;
        if let Some((measured, d_s)) = measured {
            observer.scan(self.trial, &self.scan)?;
            let done = self.pipe.free_s.max(t) + d_s;
            self.pipe.free_s = done;
            self.driver.push_scan(ScanArrival {
                at_s: done,
                measured,
                t_start_s: self.scan.t_start_s,
                t_end_s: self.scan.t_end_s,
                received_s: t,
            });
        }
        Ok(())
    }

    /// The loop's step at `t`, and what it means for the trial.
    fn control(
        &mut self,
        t: f64,
        out: &mut RunResult,
        observer: &mut dyn LoopObserver,
    ) -> Result<(), ExperimentError> {
        let mut plant = TwinPlant {
            twin: &mut self.twin,
            faults: &mut self.faults,
        };
        let step = self.driver.step(t, &mut plant, observer)?;
        let trial = self.trial;
        out.interventions
            .extend(self.driver.take_interventions().map(|f| Intervention {
                trial,
                t_s: f.t_s,
                reason: f.reason,
            }));
        // Compensation engaged: errors count from here.
        if step.engaged {
            self.t_engage = t;
            self.ref_distance = self.twin.truth().distance_um();
        }
        for d in self.driver.delivered() {
            let m = &d.arrival.measured.measurement;
            if d.inserted {
                self.outcome.inserted = true;
                self.outcome.insertion_time_s = t;
                self.ref_distance = self.twin.truth().distance_um();
            }
            self.pending_event = Some(ActedOn {
                seq: m.seq,
                ilm_um: m.ilm_median_um,
            });
            out.scans.push(ScanEvent {
                trial,
                phase: d.phase,
                m: *m,
                t_start_s: d.arrival.t_start_s,
                t_end_s: d.arrival.t_end_s,
                t_processed_s: d.arrival.at_s,
                command: d.command,
            });
        }
        if let Some(v) = step.sent {
            self.command = v;
        }
        Ok(())
    }

    /// The end of the step at `t`: time-outs, aborts, the injection's
    /// depth and end. Returns the truth at `t`.
    fn end_step(
        &mut self,
        t: f64,
        observer: &mut dyn LoopObserver,
    ) -> Result<TwinTruth, ExperimentError> {
        let truth = self.twin.truth();
        let end = self.driver.end_step(t, observer)?;
        if end.stop {
            self.twin.command(t, TipVelocity::ZERO).ok();
            self.command = TipVelocity::ZERO;
        }
        self.outcome.aborted |= end.aborted;
        if self.driver.command_loop().phase() == Phase::Inject {
            track_depth(&mut self.outcome, truth.relative_depth());
            if self.driver.end_injection(t, observer)? {
                self.twin.command(t, TipVelocity::ZERO).ok();
                self.command = TipVelocity::ZERO;
            }
        }
        Ok(truth)
    }

    /// The time-series row at `t`.
    fn sample(&mut self, t: f64, truth: &TwinTruth) -> Sample {
        let acted = self.pending_event.take();
        let distance = truth.distance_um();
        Sample {
            trial: self.trial,
            t_s: t,
            phase: self.driver.command_loop().phase(),
            stage_z_um: truth.stage_z_um,
            retina_z_um: truth.ilm_under_tip_um,
            needle_tip_z_um: truth.tip_z_um,
            distance_um: distance,
            distance_error_um: distance - self.ref_distance,
            relative_depth: truth.relative_depth(),
            command_mm_per_s: self.command.vz_mm_per_s,
            scan_seq: acted.map(|a| a.seq),
            ilm_measured_um: acted.and_then(|a| a.ilm_um),
        }
    }

    /// Whether the trial is over at `t`.
    fn over(&self, t: f64, max_len_s: f64) -> bool {
        let lp = self.driver.command_loop();
        let phase = lp.phase();
        let inject_over = t > lp.inject_start_s() + lp.inject_len_s() + 0.5;
        (lp.is_injection() && phase == Phase::Done && inject_over)
            || (phase == Phase::Done && !self.outcome.inserted)
            || (phase == Phase::Hold && t >= self.t_engage + max_len_s - 1e-9)
    }

    /// The supervisor's counts into the run's, and the injection's outcome.
    fn finish(mut self, out: &mut RunResult) -> Option<TrialOutcome> {
        let lp = self.driver.command_loop();
        if let Some(s) = lp.supervisor() {
            let m = out.supervisor_counts.get_or_insert_with(BTreeMap::new);
            for (r, n) in s.counts() {
                *m.entry(r.name().to_string()).or_insert(0) += n;
            }
        }
        if !lp.is_injection() {
            return None;
        }
        let o = &mut self.outcome;
        o.success = o.inserted && !o.aborted && !o.vitreous && !o.rpe_violation;
        Some(self.outcome)
    }
}

/// One trial: a fresh eye, needle and robot, stepped at the twin's
/// physics step until the task is over.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_trial(
    cfg: &ExperimentConfig,
    segmenters: &dyn SegmenterFactory,
    trial: usize,
    seed: u64,
    max_len_s: f64,
    out: &mut RunResult,
    observer: &mut dyn LoopObserver,
    progress: &mut dyn FnMut(f64),
) -> Result<Option<TrialOutcome>, ExperimentError> {
    let mut tt = TwinTrial::new(cfg, segmenters, trial, seed, max_len_s, observer)?;
    let dt = mocomp_twin::DT_S;
    let sample_every = ((cfg.output.sample_period_s / dt).round() as usize).max(1);
    let n_steps = ((max_len_s + tt.driver.command_loop().max_warmup_s()) / dt).round() as usize;
    let progress_every = (n_steps / 200).max(1);
    for k in 0..=n_steps {
        let t = k as f64 * dt;
        if k > 0 {
            tt.twin.advance_to(t);
        }
        tt.acquire(t, observer)?;
        tt.control(t, out, observer)?;
        let truth = tt.end_step(t, observer)?;
        if k % sample_every == 0 {
            let sample = tt.sample(t, &truth);
            observer.sample(&sample)?;
            out.samples.push(sample);
        }
        if k % progress_every == 0 {
            progress(k as f64 / n_steps as f64);
        }
        if tt.over(t, max_len_s) {
            break;
        }
    }
    Ok(tt.finish(out))
}
