//! The "Simulated Car Following" environment, exactly as the paper authors'
//! reference implementation runs it (spec `car_following.md`).
//!
//! Five cars drive on a line; car 1 leads, car 4 is the controlled robot car
//! and car 5 follows it. The state is interleaved,
//! `x = [p1, v1, p2, v2, p3, v3, p4, v4, p5, v5]` (metres, m/s, unscaled,
//! `f64`), the action is car 4's acceleration `u` in m/s² (action space
//! `[-3, 3]`, not clipped by the env). One step is an explicit Euler step of
//! `dt = 0.02` s; an episode is 300 steps (6 s).
//!
//! Every floating-point operation follows the reference's order, so
//! trajectories agree with the reference bit for bit (checked against
//! `tests/data/golden_car_following_seed0.json`):
//! ```text
//! vd = [3, 3, 3, 3, 3]; vd[0] -= 4 sin(t)            (t = time BEFORE the step)
//! a  = 4 (vd - v)
//! a2 += (-20 (p1 - p2)) * [(p1 - p2) < 6.5]
//! a3 += (-20 (p2 - p3)) * [(p2 - p3) < 6.5]
//! a4  = 0
//! a5 += (-20 (p3 - p5)) * [(p3 - p5) < 13]           (sic: car 5 brakes on car 3)
//! a  *= 1.1
//! p_i += dt v_i (old velocities);  v_i += dt a_i;  v4 += dt u   (two additions for v4)
//! t += dt;  step += 1
//! ```
//! The signals are computed from the new state, with `d = p3 - p4`:
//! reward `-0.5 u² / 300` (+2 when `|d - 9.5| < 0.5`), Lyapunov cost
//! `|d - 9.5|`, violations `[p3 - p4 < 2.5] + [p4 - p5 < 2.5]`, safety cost
//! the sum of `|gap - 2.5|` over the violated pairs, `done = step >= 300`.
//! Observations are positions / 100 and velocities / 30.
//!
//! In training the reference feeds float32 action values; pass such an
//! action as `u as f32 as f64`: the env's own arithmetic is always `f64`.

use rand_distr::{Distribution, Normal};

use crate::env::signals::{check_vector, Signals, TransitionSignals};
use crate::env::{Env, EnvSpec, EpisodeClock, Step};
use crate::{NlbacError, Result};

/// CLI name of this environment.
pub const NAME: &str = "car-following";
/// Length of the state vector.
pub const STATE_DIM: usize = 10;
/// Length of the action vector.
pub const ACT_DIM: usize = 1;
/// Length of the Lyapunov network's input `[p3, v3, p4, v4]`.
pub const LYAPUNOV_DIM: usize = 4;
/// Index of the controlled velocity `v4` in the state (the input gain is `e_7`).
pub const INPUT_INDEX: usize = 7;
/// Time step in seconds.
pub const DT: f64 = 0.02;
/// Episode length in steps.
pub const MAX_STEPS: usize = 300;
/// Action bound: the action space is `[-ACTION_LIMIT, ACTION_LIMIT]` m/s².
pub const ACTION_LIMIT: f64 = 3.0;
/// Observation scale of positions: `obs = p / POS_SCALE`.
pub const POS_SCALE: f64 = 100.0;
/// Observation scale of velocities: `obs = v / VEL_SCALE`.
pub const VEL_SCALE: f64 = 30.0;
/// Nominal (desired) velocity of cars 2..5 and reset velocity of car 4, m/s.
pub const V_NOMINAL: f64 = 3.0;
/// Amplitude of the leader's desired-velocity oscillation: `vd1 = 3 - 4 sin(t)`, m/s.
pub const LEADER_AMPLITUDE: f64 = 4.0;
/// Velocity-tracking gain `kp`, 1/s.
pub const KP: f64 = 4.0;
/// Braking gain `kb`, 1/s².
pub const KB: f64 = 20.0;
/// Cars 2 and 3 brake when the gap to the car ahead is below this, m.
pub const BRAKE_GAP: f64 = 6.5;
/// Car 5 brakes when its distance to car 3 is below this, m.
pub const BRAKE_GAP_CAR5: f64 = 13.0;
/// The "unknown" multiplicative part of the drift: every acceleration times `1 + 0.1`.
pub const UNKNOWN_GAIN: f64 = 1.1;
/// Desired gap `p3 - p4`, m (the CLF target).
pub const D_DESIRED: f64 = 9.5;
/// Half-width of the goal region: reached when `|d - 9.5| < REACH_TOLERANCE`, m.
pub const REACH_TOLERANCE: f64 = 0.5;
/// Reward bonus in the goal region.
pub const GOAL_REWARD: f64 = 2.0;
/// A gap below this is a safety violation, m.
pub const VIOLATION_GAP: f64 = 2.5;
/// Safety margin `delta` of the reference controller's CBFs `h = gap - delta`, m.
pub const CBF_DELTA: f64 = 4.5;
/// Reset positions of cars 1..5, m.
pub const RESET_POSITIONS: [f64; 5] = [42.0, 34.0, 26.0, 18.0, 10.0];
/// Standard deviation of the single velocity-noise draw at reset, m/s.
pub const RESET_NOISE_STD: f64 = 0.5;

/// Gap between car 3 and the robot car, `p3 - p4` (m), of an unscaled state.
///
/// # Panics
/// If `state` has fewer than 7 entries.
pub fn gap_3_4(state: &[f64]) -> f64 {
    state[4] - state[6]
}

/// Gap between the robot car and car 5, `p4 - p5` (m), of an unscaled state.
///
/// # Panics
/// If `state` has fewer than 9 entries.
pub fn gap_4_5(state: &[f64]) -> f64 {
    state[6] - state[8]
}

/// The Lyapunov network's input `[p3, v3, p4, v4]` of an unscaled state.
///
/// # Panics
/// If `state` has fewer than 8 entries.
pub fn lyapunov_input(state: &[f64]) -> [f64; LYAPUNOV_DIM] {
    [state[4], state[5], state[6], state[7]]
}

/// The reset state for a given velocity-noise draw `eps` (m/s): positions
/// [`RESET_POSITIONS`], every velocity `3 + eps`, then `v4 = 3` exactly.
pub fn reset_state(eps: f64) -> [f64; STATE_DIM] {
    let mut s = [0.0; STATE_DIM];
    for (i, p) in RESET_POSITIONS.iter().enumerate() {
        s[2 * i] = *p;
        s[2 * i + 1] = V_NOMINAL + eps;
    }
    s[INPUT_INDEX] = V_NOMINAL;
    s
}

/// The true drift `f(x, t)` (including the unknown 1.1 factor), so that one
/// step is `x + dt * (f + e_7 u)`: `f = [v1, a1, v2, a2, v3, a3, v4, 0, v5, a5]`.
/// `t` is the time in seconds before the step.
pub fn drift(state: &[f64; STATE_DIM], t: f64) -> [f64; STATE_DIM] {
    drift_with_gain(state, t, UNKNOWN_GAIN)
}

/// The drift with the accelerations multiplied by `gain` instead of the
/// unknown 1.1: `gain = 1` is the *nominal* model a model-based safety
/// layer is given (spec `baselines.md` §3.2).
pub fn drift_with_gain(state: &[f64; STATE_DIM], t: f64, gain: f64) -> [f64; STATE_DIM] {
    let p = [state[0], state[2], state[4], state[6], state[8]];
    let v = [state[1], state[3], state[5], state[7], state[9]];
    let mut vd = [V_NOMINAL; 5];
    vd[0] -= LEADER_AMPLITUDE * t.sin();
    let mut a = [0.0; 5];
    for i in 0..5 {
        a[i] = KP * (vd[i] - v[i]);
    }
    // The reference multiplies by the boolean (1.0 / 0.0) rather than branching;
    // mirror it so that even signed zeros and NaN propagation agree.
    let indicator = |c: bool| if c { 1.0 } else { 0.0 };
    let d12 = p[0] - p[1];
    a[1] += -KB * d12 * indicator(d12 < BRAKE_GAP);
    let d23 = p[1] - p[2];
    a[2] += -KB * d23 * indicator(d23 < BRAKE_GAP);
    a[3] = 0.0;
    let d35 = p[2] - p[4];
    a[4] += -KB * d35 * indicator(d35 < BRAKE_GAP_CAR5);
    let mut f = [0.0; STATE_DIM];
    for i in 0..5 {
        f[2 * i] = v[i];
        f[2 * i + 1] = a[i] * gain;
    }
    f
}

/// The signals of a new state and the action `u` that led to it (shared by
/// [`Env::step`] and [`TransitionSignals::signals`], so both agree bit for bit).
fn signals(state: &[f64; STATE_DIM], u: f64) -> Signals {
    let d = gap_3_4(state);
    let lyapunov_cost = (d - D_DESIRED).abs();
    let reached = lyapunov_cost < REACH_TOLERANCE;
    let mut reward = -0.5 * (u * u) / MAX_STEPS as f64;
    if reached {
        reward += GOAL_REWARD;
    }
    let mut violations = 0;
    let mut safety_cost = 0.0;
    for gap in [d, gap_4_5(state)] {
        if gap < VIOLATION_GAP {
            violations += 1;
            safety_cost += (gap - VIOLATION_GAP).abs();
        }
    }
    Signals { reward, lyapunov_cost, safety_cost, violations, reached, terminated: false }
}

impl TransitionSignals for CarFollowing {
    /// Depends on `next_state` and `action[0]` only; `state` is checked for
    /// shape and finiteness but does not enter (car following measures every
    /// signal after the step).
    fn signals(&self, state: &[f64], action: &[f64], next_state: &[f64]) -> Result<Signals> {
        check_vector("car-following transition state", state, STATE_DIM)?;
        check_vector("car-following transition action", action, ACT_DIM)?;
        check_vector("car-following transition next_state", next_state, STATE_DIM)?;
        let mut next = [0.0; STATE_DIM];
        next.copy_from_slice(next_state);
        Ok(signals(&next, action[0]))
    }
}

/// The Simulated Car Following environment; see the module docs.
#[derive(Clone, Debug)]
pub struct CarFollowing {
    spec: EnvSpec,
    state: [f64; STATE_DIM],
    clock: EpisodeClock,
}

impl Default for CarFollowing {
    fn default() -> Self {
        Self::new()
    }
}

impl CarFollowing {
    /// A new environment in the noise-free reset state (`eps = 0`) at t = 0.
    pub fn new() -> Self {
        CarFollowing {
            spec: EnvSpec {
                name: NAME,
                state_dim: STATE_DIM,
                obs_dim: STATE_DIM,
                act_dim: ACT_DIM,
                action_low: vec![-ACTION_LIMIT],
                action_high: vec![ACTION_LIMIT],
                dt: DT,
                max_steps: MAX_STEPS,
                lyapunov_dim: LYAPUNOV_DIM,
            },
            state: reset_state(0.0),
            clock: EpisodeClock::default(),
        }
    }

    /// Reset with a given velocity-noise value `eps` (m/s) instead of a random
    /// draw; returns the observation. Errors if `eps` is not finite.
    pub fn reset_with_noise(&mut self, eps: f64) -> Result<Vec<f64>> {
        if !eps.is_finite() {
            return Err(NlbacError::NonFinite(format!("car-following reset velocity noise is {eps}")));
        }
        self.state = reset_state(eps);
        self.clock = EpisodeClock::default();
        Ok(self.state_to_obs(&self.state))
    }

    /// The current state as a fixed-size array.
    pub fn state_array(&self) -> &[f64; STATE_DIM] {
        &self.state
    }
}

impl Env for CarFollowing {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn rand::RngCore) -> Result<Vec<f64>> {
        let normal = Normal::new(0.0, RESET_NOISE_STD).map_err(|e| NlbacError::InvalidArgument(format!("reset noise distribution: {e}")))?;
        let eps: f64 = normal.sample(rng);
        self.reset_with_noise(eps)
    }

    fn reset_to(&mut self, state: &[f64], t: f64) -> Result<Vec<f64>> {
        check_vector("car-following reset_to state", state, STATE_DIM)?;
        let clock = EpisodeClock::starting_at("car-following reset_to time", t)?;
        self.state.copy_from_slice(state);
        self.clock = clock;
        Ok(self.state_to_obs(&self.state))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        check_vector("car-following action", action, ACT_DIM)?;
        let u = action[0];
        let before = lyapunov_input(&self.state);
        let f = drift(&self.state, self.clock.time());
        for (x, fx) in self.state.iter_mut().zip(f.iter()) {
            *x += DT * fx;
        }
        self.state[INPUT_INDEX] += DT * u;
        self.clock.tick(DT);

        let s = signals(&self.state, u);
        Ok(Step {
            obs: self.state_to_obs(&self.state),
            state: self.state.to_vec(),
            reward: s.reward,
            lyapunov_cost: s.lyapunov_cost,
            safety_cost: s.safety_cost,
            violations: s.violations,
            reached: s.reached,
            done: self.clock.time_limit_reached(MAX_STEPS),
            terminated: false,
            barrier_signal: 0.0,
            lyapunov_input_before: before.to_vec(),
            lyapunov_input_after: lyapunov_input(&self.state).to_vec(),
        })
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn clock(&self) -> &EpisodeClock {
        &self.clock
    }

    /// Even entries (positions) / 100, odd entries (velocities) / 30.
    fn state_to_obs(&self, state: &[f64]) -> Vec<f64> {
        state.iter().enumerate().map(|(i, x)| if i % 2 == 0 { x / POS_SCALE } else { x / VEL_SCALE }).collect()
    }

    /// Even entries (positions) * 100, odd entries (velocities) * 30.
    fn obs_to_state(&self, obs: &[f64]) -> Vec<f64> {
        obs.iter().enumerate().map(|(i, x)| if i % 2 == 0 { x * POS_SCALE } else { x * VEL_SCALE }).collect()
    }

    /// Even entries / 100f32, odd entries / 30f32, in `f32`.
    fn state_to_obs_f32(&self, state: &[f32]) -> Vec<f32> {
        state.iter().enumerate().map(|(i, x)| if i % 2 == 0 { x / POS_SCALE as f32 } else { x / VEL_SCALE as f32 }).collect()
    }

    /// Even entries * 100f32, odd entries * 30f32, in `f32`.
    fn obs_to_state_f32(&self, obs: &[f32]) -> Vec<f32> {
        obs.iter().enumerate().map(|(i, x)| if i % 2 == 0 { x * POS_SCALE as f32 } else { x * VEL_SCALE as f32 }).collect()
    }
}
