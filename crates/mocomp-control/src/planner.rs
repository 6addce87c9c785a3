//! Receding-horizon velocity planner with an acceleration limit.
//!
//! Why: a heartbeat's systolic upstroke accelerates the retina faster than
//! the robot can (the seated pulse exceeds 5 mm/s^2 about a tenth of the
//! time). A feedback law that only looks at the error now hits the
//! acceleration limit late and overshoots; a planner that sees the
//! predicted goal over the next few tenths of a second starts accelerating
//! early and spreads the deficit. Every command period it solves
//!
//! ```text
//! min_a  sum_k w_k (z_k(a) - g_k)^2 + lambda sum_k a_k^2,   |a_k| <= a_max
//! ```
//!
//! over `PLAN_STEPS` steps of the command period: `a_k` is the rate of
//! change of the velocity command at step `k`, boxed by the acceleration
//! limit (a first-order velocity loop driven by such a command never
//! accelerates faster, and the supervisor's own limit on the command is
//! never hit); `z_k` is the tip depth the robot model predicts (commands
//! take effect after the robot's latency, then through its first-order
//! velocity response), `g_k` the goal (the predicted retina minus the
//! anchor). The problem is a small box-constrained least-squares problem;
//! projected coordinate descent, warm-started from the previous plan,
//! solves it in a few microseconds. Only the first step is sent.
//!
//! No allocation: fixed-size arrays, matrices precomputed at construction.

// Matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

/// Steps of the plan (command periods).
pub const PLAN_STEPS: usize = 32;
const N: usize = PLAN_STEPS;
/// Coordinate-descent sweeps per plan.
const SWEEPS: usize = 24;

/// Robot model and cost of the planner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerModel {
    /// Step (the command period), s.
    pub dt_s: f64,
    /// Command latency of the robot, s (rounded to whole steps).
    pub latency_s: f64,
    /// Time constant of the robot's velocity response, s.
    pub tau_s: f64,
    /// Acceleration limit of the command, um/s^2.
    pub accel_max_um_per_s2: f64,
    /// Weights fall off as `exp(-t / trust_s)` along the plan: the
    /// prediction is less certain further ahead.
    pub trust_s: f64,
    /// Cost of using the full acceleration for one step, um^2.
    pub accel_cost_um2: f64,
}

/// The planner (see the module docs).
#[derive(Debug, Clone)]
pub struct Planner {
    m: PlannerModel,
    alpha: f64,
    delay: usize,
    w: [f64; N],
    /// `b[k][i]`: change of `z_{k+1}` per unit `a_i`.
    b: [[f64; N]; N],
    /// `B^T W B + lambda I`.
    h: [[f64; N]; N],
    /// The last plan (warm start).
    a: [f64; N],
}

impl Planner {
    /// A planner for `m` (validated by the caller: positive, finite).
    pub fn new(m: PlannerModel) -> Self {
        let dt = m.dt_s;
        let alpha = 1.0 - (-dt / m.tau_s).exp();
        let delay = ((m.latency_s / dt).round() as usize).min(N - 1);
        // Response of z_{k+1} to a unit command step acting from step 0 on.
        let mut step = [0.0; N];
        let (mut z, mut v) = (0.0, 0.0);
        for s in step.iter_mut() {
            let v1 = v + alpha * (1.0 - v);
            z += dt * 0.5 * (v + v1);
            v = v1;
            *s = z;
        }
        // a_i raises every command from plan step i on by dt; plan step i
        // acts from model step delay + i on.
        let mut b = [[0.0; N]; N];
        for k in 0..N {
            for i in 0..N {
                let start = i + delay;
                if k >= start {
                    b[k][i] = dt * step[k - start];
                }
            }
        }
        let w: [f64; N] = std::array::from_fn(|k| (-((k + 1) as f64) * dt / m.trust_s).exp());
        let lambda = m.accel_cost_um2 / (m.accel_max_um_per_s2 * m.accel_max_um_per_s2);
        let mut h = [[0.0; N]; N];
        for i in 0..N {
            for j in 0..N {
                h[i][j] = (0..N).map(|k| w[k] * b[k][i] * b[k][j]).sum();
            }
            h[i][i] += lambda.max(1e-12);
        }
        Self {
            m,
            alpha,
            delay,
            w,
            b,
            h,
            a: [0.0; N],
        }
    }

    /// Steps before a command sent now takes effect.
    pub fn delay_steps(&self) -> usize {
        self.delay
    }

    /// Forgets the warm start.
    pub fn reset(&mut self) {
        self.a = [0.0; N];
    }

    /// One step of the robot model: first-order response to command `c`.
    pub fn robot_step(&self, v_um_per_s: f64, c_um_per_s: f64) -> f64 {
        v_um_per_s + self.alpha * (c_um_per_s - v_um_per_s)
    }

    /// Plans from tip depth `z0_um` and actual velocity `v0_um_per_s` now,
    /// with `pending[k]` the commands already sent that act during the
    /// first `delay_steps()` steps, `u_prev` the last command sent, and
    /// `goal[k]` the wanted depth at step `k + 1`. Returns the command to
    /// send now (um/s): `u_prev` changed by at most the acceleration limit
    /// times the step.
    pub fn plan(
        &mut self,
        z0_um: f64,
        v0_um_per_s: f64,
        pending: &[f64],
        u_prev: f64,
        goal: &[f64; N],
    ) -> f64 {
        // Free response: the pending commands, then `u_prev` held.
        let (mut z, mut v) = (z0_um, v0_um_per_s);
        let mut r = [0.0; N];
        for k in 0..N {
            let c = match pending.get(k) {
                Some(&c) if k < self.delay => c,
                _ => u_prev,
            };
            let v1 = self.robot_step(v, c);
            z += self.m.dt_s * 0.5 * (v + v1);
            v = v1;
            r[k] = goal[k] - z;
        }
        // Linear term f = B^T W r.
        let mut f = [0.0; N];
        for i in 0..N {
            f[i] = (0..N).map(|k| self.b[k][i] * self.w[k] * r[k]).sum();
        }
        // Warm start: the previous plan shifted by one step.
        let mut a = [0.0; N];
        a[..N - 1].copy_from_slice(&self.a[1..]);
        let amax = self.m.accel_max_um_per_s2;
        // Gradient g = H a - f, kept up to date.
        let mut g = [0.0; N];
        for i in 0..N {
            g[i] = (0..N).map(|j| self.h[i][j] * a[j]).sum::<f64>() - f[i];
        }
        for _ in 0..SWEEPS {
            for i in 0..N {
                let hii = self.h[i][i];
                let new = (a[i] - g[i] / hii).clamp(-amax, amax);
                let d = new - a[i];
                if d != 0.0 {
                    a[i] = new;
                    for j in 0..N {
                        g[j] += self.h[j][i] * d;
                    }
                }
            }
        }
        self.a = if a.iter().all(|x| x.is_finite()) {
            a
        } else {
            [0.0; N]
        };
        u_prev + self.m.dt_s * self.a[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> PlannerModel {
        PlannerModel {
            dt_s: 0.01,
            latency_s: 0.02,
            tau_s: 0.03,
            accel_max_um_per_s2: 5000.0,
            trust_s: 0.2,
            accel_cost_um2: 0.1,
        }
    }

    /// Simulates the planner's own robot model closed around the planner.
    fn track(goal: &dyn Fn(f64) -> f64, t_end: f64) -> (f64, f64) {
        let m = model();
        let mut p = Planner::new(m);
        let (mut z, mut v) = (goal(0.0), 0.0);
        let d = p.delay_steps();
        let mut sent: Vec<f64> = vec![0.0; d];
        let (mut worst, mut amax_used, mut t) = (0.0f64, 0.0f64, 0.0);
        while t < t_end {
            let g: [f64; N] = std::array::from_fn(|k| goal(t + (k + 1) as f64 * m.dt_s));
            let pending = &sent[sent.len() - d..];
            let u = p.plan(z, v, pending, *sent.last().unwrap(), &g);
            sent.push(u);
            // The robot: the command sent `delay` steps ago acts now.
            let c = sent[sent.len() - 1 - d];
            let v1 = p.robot_step(v, c);
            amax_used = amax_used.max((v1 - v).abs() / m.dt_s);
            z += m.dt_s * 0.5 * (v + v1);
            v = v1;
            t += m.dt_s;
            if t > 1.0 {
                worst = worst.max((z - goal(t)).abs());
            }
        }
        (worst, amax_used)
    }

    /// Like `track`, but the robot is simulated in 1 ms steps with its
    /// own latency queue and a low-speed deficit (as the twin's axis).
    fn track_fine(goal: &dyn Fn(f64) -> f64, t_end: f64) -> (f64, f64) {
        let m = model();
        let mut p = Planner::new(m);
        let (mut z, mut v, mut tgt) = (goal(0.0), 0.0, 0.0);
        let mut queue: std::collections::VecDeque<(f64, f64)> = Default::default();
        let mut log: Vec<(f64, f64)> = vec![];
        let (mut worst, mut s2, mut n, mut t) = (0.0f64, 0.0, 0.0, 0.0);
        let mut k = 0usize;
        while t < t_end {
            if k.is_multiple_of(10) {
                let g: [f64; N] = std::array::from_fn(|j| goal(t + (j + 1) as f64 * m.dt_s));
                let d = p.delay_steps();
                let pending: Vec<f64> = (0..d)
                    .map(|i| {
                        let s = t + i as f64 * m.dt_s - m.latency_s + 1e-9;
                        log.iter().rev().find(|e| e.0 <= s).map_or(0.0, |e| e.1)
                    })
                    .collect();
                // The planner's velocity: the true one (best case).
                let u_prev = log.last().map_or(0.0, |e| e.1);
                let u = p.plan(z, v, &pending, u_prev, &g);
                log.push((t, u));
                queue.push_back((t + m.latency_s, u));
            }
            while queue.front().is_some_and(|q| q.0 <= t + 1e-9) {
                tgt = queue.pop_front().unwrap().1;
            }
            let tg: f64 = tgt.signum() * (tgt.abs() - 3.0).max(0.0);
            let dv = ((tg - v) * (0.001 / m.tau_s)).clamp(-5.0, 5.0);
            let v0 = v;
            v += dv;
            z += 0.5 * (v0 + v) * 0.001;
            t += 0.001;
            k += 1;
            if t > 1.0 {
                let e = z - goal(t);
                worst = worst.max(e.abs());
                s2 += e * e;
                n += 1.0;
            }
        }
        (worst, (s2 / n).sqrt())
    }

    #[test]
    fn tracks_a_heartbeat_faster_than_the_robot_can_accelerate() {
        // The twin's seated pulse shape, 60 um, 1 Hz: peaks near 7 mm/s^2.
        let wave = |t: f64| {
            let ph = std::f64::consts::TAU * t;
            60.0 * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin() + 0.12 * (3.0 * ph - 1.2).sin())
        };
        let (worst, rms) = track_fine(&wave, 10.0);
        assert!(
            worst < 8.0 && rms < 3.0,
            "worst {worst:.2} um, RMS {rms:.2} um"
        );
    }

    #[test]
    fn follows_a_slow_sinusoid_without_lag() {
        let (worst, _) = track(&|t| 100.0 * (std::f64::consts::TAU * t / 5.0).sin(), 10.0);
        assert!(worst < 0.5, "worst error {worst} um");
    }

    #[test]
    fn anticipates_a_step_within_the_acceleration_limit() {
        // A 50 um step at 2 s: the planner starts moving before it (it sees
        // the goal ahead) and never exceeds the acceleration limit.
        let goal = |t: f64| if t < 2.0 { 0.0 } else { 50.0 };
        let (worst, amax_used) = track(&goal, 4.0);
        assert!(amax_used <= 5000.0 + 1e-6, "{amax_used}");
        // A bang-bang move of 50 um at 5 mm/s^2 takes 0.2 s; centred on the
        // step the error stays below ~25 um.
        assert!(worst < 30.0, "worst error {worst} um");
    }
}
