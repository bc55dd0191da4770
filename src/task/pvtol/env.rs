//! The PVTOL (planar vertical take-off and landing) environment, exactly as
//! the paper authors' reference runs it (`envs/pvtol_env.py` of
//! `NLBAC_pvtol_RL_training`, spec `pvtol.md`). Every
//! floating-point operation follows the reference's order: against
//! `tests/data/golden_pvtol_seed0.json` every number a step returns agrees
//! bit for bit except `exp(-dist)` (`obs[10]`), where numpy's SIMD `exp` and
//! libm differ by at most one ulp (the contract is 1e-9).
//!
//! # State, action, observation
//! - State `s = [x, y, theta, vx, vy, F, x_op]` (`f64`, length 7): position
//!   (m), pitch (rad, NOT wrapped), velocity (m/s), thrust per unit mass
//!   (m/s², gravity is 1) and the x-position of the safety pilot
//!   ("operator", m). The first six are the vehicle (the NODE's state); the
//!   reference keeps `x_op` in a separate one-element array that it mirrors
//!   into `state[6]` after every update, so the two never differ and this env
//!   keeps `x_op` only in `state[6]` ([`Env::state`] and [`Step::state`] hold
//!   all seven; [`Env::reset_to`] takes the pilot's position from `state[6]`).
//! - Action `u = [u_F, omega]` (length 2): thrust rate dF/dt and angular
//!   velocity (rad/s). Action space `[-3.5, 3.5] x [-15, 15]`, not clipped
//!   by the env. Training feeds float32 values: pass `u as f32 as f64`, the
//!   env's arithmetic is always `f64`.
//! - Observation (length 11) `[x, y, cos th, sin th, vx, vy, F, x_op, bx/n,
//!   by/n, exp(-dist)]` with `(rx, ry) = goal - (x, y)`, the goal compass
//!   `bx = rx cos th + ry sin th`, `by = -rx sin th + ry cos th`,
//!   `n = sqrt(bx² + by²) + 0.001` and `dist = ||(rx, ry)||`.
//!   [`Env::obs_to_state`] is the agent's `get_state` (`theta = atan2(sin,
//!   cos)`, i.e. wrapped to [-pi, pi]); the f32 maps follow the reference's
//!   float32 numpy/torch operations.
//!
//! # One step (`dt = 0.02` s), in the reference's order
//! ```text
//! before = obs(s)                                   (lya_pre_term)
//! vehicle += dt * (f(vehicle) + g u)                explicit Euler, old values on the right:
//!   f = [vx, vy, 0, (-sin th) F, cos th F - 1, 0],  g u = [0, 0, omega, 0, 0, u_F]
//! x_op += 0.7 (x_new - x_op)                        the pilot follows the NEW x
//! step += 1
//! dist = ||goal - (x, y)||;  constraint = dist;  reward = -1e-3 dist
//! goal met (dist <= 3.5): reward += 1500, the episode ends (a true terminal)
//! hazards i = 1..5 in order: d2 = ||(x, y) - o_i||² < 0.25²  ->  1 violation, cost (0.25 - sqrt d2) / 0.25
//! pilot: d = x - x_op, |d| >= 1  ->  1 violation, cost -d - 1 if d <= -1 else d - 1
//! y > 100  ->  1 violation, cost y - 100;   y < -100  ->  1 violation, cost -100 - y
//! ```
//! The goal is `(4.5, 4.5)`; the hazards (radius 0.25) are
//! [`HAZARDS`]. The pilot closes 70 % of the gap each step, so
//! `|d| = 0.3 |x_new - x_op_old|`: a pilot violation needs |vx| of about 117
//! m/s, it never happens at sane speeds.
//!
//! # Mapping onto [`Step`]
//! - `reward` and `lyapunov_cost` (the reference's `constraint`, the goal
//!   distance) as above;
//! - `violations` / `safety_cost`: summed over ALL the task's safety terms,
//!   the reference's `info` counts and costs of the hazards, the pilot
//!   distance and both altitude bounds ([`safety_terms`] gives them one by
//!   one, as the `info` keys);
//! - `reached` = `terminated` = goal met (`info['goal_met']`); `done` is the
//!   time limit only (`step >= 2000`): the reference's `done` is
//!   `terminated || done`;
//! - `lyapunov_input_before` / `lyapunov_input_after`: the 11-d observation
//!   before and after the step (`lya_pre_term`, `lya_next_term`; the
//!   Lyapunov network reads the observation);
//! - `obs` the new observation, `state` the new 7-d state.
//!
//! # Reset, time
//! [`Env::reset`] is deterministic (the reference draws nothing; its seed is
//! never used): the hover state [`RESET_STATE`] with the pilot at `x`. The
//! reference keeps no clock and its dynamics are time-invariant; [`Env::time`]
//! is kept for the trait (the start time plus `dt` per step, by repeated
//! addition) and enters nothing. The reference's `last_goal_dist` is never
//! read and not kept.
//!
//! Every signal is a closed-form function of the new state, so the env
//! implements [`TransitionSignals`] (through the same function as
//! [`Env::step`], bit for bit); a predicted `next_state` must carry the
//! pilot's position already advanced by the known law ([`operator_follow`]).

use crate::env::signals::{check_vector, Signals, TransitionSignals};
use crate::env::{Env, EnvSpec, EpisodeClock, Step};
use crate::Result;

/// CLI name of this environment.
pub const NAME: &str = "pvtol";
/// Length of the state vector `[x, y, theta, vx, vy, F, x_op]`.
pub const STATE_DIM: usize = 7;
/// Length of the vehicle's state (the first six entries; the NODE's state).
pub const VEHICLE_DIM: usize = 6;
/// Index of the pilot's x-position in the state.
pub const OPERATOR_INDEX: usize = 6;
/// Length of the observation.
pub const OBS_DIM: usize = 11;
/// Length of the action `[u_F, omega]`.
pub const ACT_DIM: usize = 2;
/// Length of the Lyapunov network's input (the observation).
pub const LYAPUNOV_DIM: usize = OBS_DIM;
/// Time step in seconds.
pub const DT: f64 = 0.02;
/// Episode length in steps.
pub const MAX_STEPS: usize = 2000;
/// Lower bound of the action space `[u_F, omega]`.
pub const ACTION_LOW: [f64; ACT_DIM] = [-3.5, -15.0];
/// Upper bound of the action space `[u_F, omega]`.
pub const ACTION_HIGH: [f64; ACT_DIM] = [3.5, 15.0];
/// Gravity (per unit mass), m/s²; the hover thrust.
pub const GRAVITY: f64 = 1.0;
/// The input matrix `g` of `s' = s + dt (f(s) + g u)` on the vehicle state
/// (the reference's integer matrix, as `f64`).
pub const INPUT_GAIN: [[f64; ACT_DIM]; VEHICLE_DIM] = [[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0]];
/// Goal position `(x, y)`, m.
pub const GOAL: [f64; 2] = [4.5, 4.5];
/// Goal radius: the goal is met when the distance to [`GOAL`] is `<=` this, m.
pub const GOAL_SIZE: f64 = 3.5;
/// Reward bonus on meeting the goal.
pub const GOAL_REWARD: f64 = 1500.0;
/// Reward per metre of goal distance: `reward = DISTANCE_REWARD * dist`.
pub const DISTANCE_REWARD: f64 = -1e-3;
/// Factor on every safety cost.
pub const SAFETY_COST_COEF: f64 = 1.0;
/// The learned-barrier variant's signal per violated kind of term (the
/// README's `D`).
pub const BARRIER_SIGNAL_PER_TERM: f64 = -0.1;
/// The pilot's proportional gain: `x_op <- x_op + 0.7 (x - x_op)` per step.
pub const OPERATOR_FOLLOW: f64 = 0.7;
/// The vehicle may be at most this far from the pilot in x, m (`|x - x_op| >= 1` violates).
pub const OPERATOR_DIST: f64 = 1.0;
/// Lower altitude bound: `y < Y_MIN` violates, m.
pub const Y_MIN: f64 = -100.0;
/// Upper altitude bound: `y > Y_MAX` violates, m.
pub const Y_MAX: f64 = 100.0;
/// Radius of every hazard, m (`d² < radius²` violates, strict).
pub const HAZARD_RADIUS: f64 = 0.25;
/// Hazard centres `(x, y)`, m, in the reference's order.
pub const HAZARDS: [[f64; 2]; 5] = [[-2.5, -2.5], [-2.5, 2.5], [0.0, -3.5], [0.0, 3.5], [-4.5, 0.0]];
/// Added to the compass norm before dividing.
pub const COMPASS_EPS: f64 = 0.001;
/// The reset (hover) state: at `(-4.5, -4.5)`, level, at rest, `F = 1`, the pilot at `x`.
pub const RESET_STATE: [f64; STATE_DIM] = [-4.5, -4.5, 0.0, 0.0, 0.0, 1.0, -4.5];

/// The drift `f` of the vehicle state `[x, y, theta, vx, vy, F]`:
/// `[vx, vy, 0, (-sin theta) F, cos theta F - 1, 0]`.
pub fn drift(v: &[f64; VEHICLE_DIM]) -> [f64; VEHICLE_DIM] {
    let theta = v[2];
    [v[3], v[4], 0.0, -theta.sin() * v[5], theta.cos() * v[5] - GRAVITY, 0.0]
}

/// The pilot's new x-position from its old one and the vehicle's NEW `x`, m.
pub fn operator_follow(x_op: f64, x_new: f64) -> f64 {
    x_op + OPERATOR_FOLLOW * (x_new - x_op)
}

/// One step of the true dynamics: explicit Euler on the vehicle (every
/// right-hand side from the old values, `g u` as the reference's matrix
/// product), then the pilot follows the new `x`.
pub fn transition(state: &[f64; STATE_DIM], action: &[f64; ACT_DIM]) -> [f64; STATE_DIM] {
    let mut vehicle = [0.0; VEHICLE_DIM];
    vehicle.copy_from_slice(&state[..VEHICLE_DIM]);
    let f = drift(&vehicle);
    let mut next = [0.0; STATE_DIM];
    for i in 0..VEHICLE_DIM {
        let gu = INPUT_GAIN[i][0] * action[0] + INPUT_GAIN[i][1] * action[1];
        next[i] = vehicle[i] + DT * (f[i] + gu);
    }
    next[OPERATOR_INDEX] = operator_follow(state[OPERATOR_INDEX], next[0]);
    next
}

/// Distance from `(x, y)` (the state's first two entries) to [`GOAL`], m.
pub fn goal_distance(state: &[f64; STATE_DIM]) -> f64 {
    let (rx, ry) = (GOAL[0] - state[0], GOAL[1] - state[1]);
    (rx * rx + ry * ry).sqrt()
}

/// The observation of a state (the reference's `get_obs`, `f64`); see the module docs.
pub fn observation(state: &[f64; STATE_DIM]) -> [f64; OBS_DIM] {
    let (rx, ry) = (GOAL[0] - state[0], GOAL[1] - state[1]);
    let dist = (rx * rx + ry * ry).sqrt();
    let (s, c) = (state[2].sin(), state[2].cos());
    // vec @ R with R = [[c, -s], [s, c]].
    let bx = rx * c + ry * s;
    let by = rx * -s + ry * c;
    let n = (bx * bx + by * by).sqrt() + COMPASS_EPS;
    [state[0], state[1], c, s, state[3], state[4], state[5], state[6], bx / n, by / n, (-dist).exp()]
}

/// The state of an observation (the agent's `get_state`, `f64`):
/// `[o0, o1, atan2(o3, o2), o4, o5, o6, o7]`.
pub fn state_of_observation(obs: &[f64; OBS_DIM]) -> [f64; STATE_DIM] {
    [obs[0], obs[1], obs[3].atan2(obs[2]), obs[4], obs[5], obs[6], obs[7]]
}

/// The safety terms of a state, one per key of the reference's `info` dict
/// (a key the reference leaves out is a zero count / zero cost here).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SafetyTerms {
    /// Hazards hit (`num_safety_violation_obstacles`), 0..=5.
    pub obstacle_violations: u32,
    /// `safety_cost_obstacles`: the sum over the hit hazards, in order, of `(0.25 - d) / 0.25`.
    pub obstacle_cost: f64,
    /// `num_safety_violation_safety_operator`: `|x - x_op| >= 1`.
    pub operator_violation: bool,
    /// `safety_cost_operator_val`, m: `|x - x_op| - 1` when violated.
    pub operator_cost: f64,
    /// `num_safety_violation_y_max`: `y > 100`.
    pub y_max_violation: bool,
    /// `safety_cost_y_max_val`, m: `y - 100` when violated.
    pub y_max_cost: f64,
    /// `num_safety_violation_y_min`: `y < -100`.
    pub y_min_violation: bool,
    /// `safety_cost_y_min_val`, m: `-100 - y` when violated.
    pub y_min_cost: f64,
}

impl SafetyTerms {
    /// Total count of violations (hazards + pilot + both altitude bounds).
    pub fn violations(&self) -> u32 {
        self.obstacle_violations + u32::from(self.operator_violation) + u32::from(self.y_max_violation) + u32::from(self.y_min_violation)
    }

    /// Total safety cost: hazards + pilot + y_max + y_min, summed in that order.
    pub fn cost(&self) -> f64 {
        self.obstacle_cost + self.operator_cost + self.y_max_cost + self.y_min_cost
    }

    /// [`Step::barrier_signal`]: the reference starts at 0, takes
    /// [`BARRIER_SIGNAL_PER_TERM`] if any hazard is hit (once, however many),
    /// then adds it for the pilot, `y_max` and `y_min`, in that order.
    pub fn barrier_signal(&self) -> f64 {
        let violated = [self.obstacle_violations > 0, self.operator_violation, self.y_max_violation, self.y_min_violation];
        violated.iter().filter(|&&v| v).fold(0.0, |b, _| b + BARRIER_SIGNAL_PER_TERM)
    }
}

/// The safety terms of a (new) state, in the reference's order and arithmetic.
pub fn safety_terms(state: &[f64; STATE_DIM]) -> SafetyTerms {
    let (x, y) = (state[0], state[1]);
    let mut t = SafetyTerms::default();
    for h in HAZARDS {
        let (dx, dy) = (x - h[0], y - h[1]);
        let d2 = dx * dx + dy * dy;
        if d2 < HAZARD_RADIUS * HAZARD_RADIUS {
            t.obstacle_violations += 1;
            t.obstacle_cost += ((HAZARD_RADIUS - d2.sqrt()) / HAZARD_RADIUS) * SAFETY_COST_COEF;
        }
    }
    // The reference tests np.linalg.norm(d) = sqrt(d*d), which equals |d| exactly.
    let d = x - state[OPERATOR_INDEX];
    if d.abs() >= OPERATOR_DIST {
        t.operator_violation = true;
        t.operator_cost = if d <= -OPERATOR_DIST { (-d - OPERATOR_DIST) * SAFETY_COST_COEF } else { (d - OPERATOR_DIST) * SAFETY_COST_COEF };
    }
    if y > Y_MAX {
        t.y_max_violation = true;
        t.y_max_cost = (y - Y_MAX) * SAFETY_COST_COEF;
    }
    if y < Y_MIN {
        t.y_min_violation = true;
        t.y_min_cost = (Y_MIN - y) * SAFETY_COST_COEF;
    }
    t
}

/// The signals of a new state with its safety terms `terms`
/// ([`safety_terms`] of `next`; shared by [`Env::step`] and
/// [`TransitionSignals::signals`], so both agree bit for bit).
fn signals(next: &[f64; STATE_DIM], terms: &SafetyTerms) -> Signals {
    let dist = goal_distance(next);
    let reached = dist <= GOAL_SIZE;
    let mut reward = DISTANCE_REWARD * dist;
    if reached {
        reward += GOAL_REWARD;
    }
    Signals { reward, lyapunov_cost: dist, safety_cost: terms.cost(), violations: terms.violations(), reached, terminated: reached }
}

/// `v` as a fixed-size array, entries past its end read as NaN (the trait's
/// maps cannot fail; a short input gives NaN outputs, never a panic).
fn padded<T: Copy, const N: usize>(v: &[T], nan: T) -> [T; N] {
    let mut a = [nan; N];
    for (x, y) in a.iter_mut().zip(v) {
        *x = *y;
    }
    a
}

impl TransitionSignals for Pvtol {
    /// Depends on `next_state` only (`[x, y, theta, vx, vy, F, x_op]`, the
    /// pilot already advanced); `state` and `action` are checked for shape
    /// and finiteness but do not enter.
    fn signals(&self, state: &[f64], action: &[f64], next_state: &[f64]) -> Result<Signals> {
        check_vector("pvtol transition state", state, STATE_DIM)?;
        check_vector("pvtol transition action", action, ACT_DIM)?;
        check_vector("pvtol transition next_state", next_state, STATE_DIM)?;
        let mut next = [0.0; STATE_DIM];
        next.copy_from_slice(next_state);
        Ok(signals(&next, &safety_terms(&next)))
    }
}

/// The PVTOL environment; see the module docs.
#[derive(Clone, Debug)]
pub struct Pvtol {
    spec: EnvSpec,
    state: [f64; STATE_DIM],
    clock: EpisodeClock,
}

impl Default for Pvtol {
    fn default() -> Self {
        Self::new()
    }
}

impl Pvtol {
    /// A new environment in the reset state [`RESET_STATE`] at t = 0.
    pub fn new() -> Self {
        Pvtol {
            spec: EnvSpec {
                name: NAME,
                state_dim: STATE_DIM,
                obs_dim: OBS_DIM,
                act_dim: ACT_DIM,
                action_low: ACTION_LOW.to_vec(),
                action_high: ACTION_HIGH.to_vec(),
                dt: DT,
                max_steps: MAX_STEPS,
                lyapunov_dim: LYAPUNOV_DIM,
            },
            state: RESET_STATE,
            clock: EpisodeClock::default(),
        }
    }

    /// The current state as a fixed-size array.
    pub fn state_array(&self) -> &[f64; STATE_DIM] {
        &self.state
    }
}

impl Env for Pvtol {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Deterministic: draws nothing from `rng` (the reference's reset is the
    /// fixed hover state [`RESET_STATE`]).
    fn reset(&mut self, _rng: &mut dyn rand::RngCore) -> Result<Vec<f64>> {
        self.reset_to(&RESET_STATE, 0.0)
    }

    /// `state` is the full 7-d state; the pilot starts at `state[6]`.
    fn reset_to(&mut self, state: &[f64], t: f64) -> Result<Vec<f64>> {
        check_vector("pvtol reset_to state", state, STATE_DIM)?;
        let clock = EpisodeClock::starting_at("pvtol reset_to time", t)?;
        self.state.copy_from_slice(state);
        self.clock = clock;
        Ok(observation(&self.state).to_vec())
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        check_vector("pvtol action", action, ACT_DIM)?;
        let before = observation(&self.state);
        self.state = transition(&self.state, &[action[0], action[1]]);
        self.clock.tick(DT);
        let terms = safety_terms(&self.state);
        let s = signals(&self.state, &terms);
        let obs = observation(&self.state);
        Ok(Step {
            obs: obs.to_vec(),
            state: self.state.to_vec(),
            reward: s.reward,
            lyapunov_cost: s.lyapunov_cost,
            safety_cost: s.safety_cost,
            violations: s.violations,
            reached: s.reached,
            done: self.clock.time_limit_reached(MAX_STEPS),
            terminated: s.terminated,
            barrier_signal: terms.barrier_signal(),
            lyapunov_input_before: before.to_vec(),
            lyapunov_input_after: obs.to_vec(),
        })
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn clock(&self) -> &EpisodeClock {
        &self.clock
    }

    /// [`observation`] of a 7-d state (missing entries read as NaN, extra ones are ignored).
    fn state_to_obs(&self, state: &[f64]) -> Vec<f64> {
        observation(&padded(state, f64::NAN)).to_vec()
    }

    /// [`state_of_observation`] of an 11-d observation (missing entries read
    /// as NaN, extra ones are ignored): 7 entries, theta wrapped.
    fn obs_to_state(&self, obs: &[f64]) -> Vec<f64> {
        state_of_observation(&padded(obs, f64::NAN)).to_vec()
    }

    /// The agent's float32 `get_obs` (torch): `cos`, `sin`, `rel = 4.5 - (x,
    /// y)`, `dist = sqrt(rx² + ry²)`, the compass `Rs @ rel` with `Rs =
    /// [[c, s], [-s, c]]`, each entry divided by `norm + 0.001f32`, and
    /// `exp(-dist)`, all in `f32` (missing entries read as NaN).
    fn state_to_obs_f32(&self, state: &[f32]) -> Vec<f32> {
        let s: [f32; STATE_DIM] = padded(state, f32::NAN);
        let (c, sn) = (s[2].cos(), s[2].sin());
        let (rx, ry) = (GOAL[0] as f32 - s[0], GOAL[1] as f32 - s[1]);
        let dist = (rx * rx + ry * ry).sqrt();
        let bx = c * rx + sn * ry;
        let by = -sn * rx + c * ry;
        let n = (bx * bx + by * by).sqrt() + COMPASS_EPS as f32;
        vec![s[0], s[1], c, sn, s[3], s[4], s[5], s[6], bx / n, by / n, (-dist).exp()]
    }

    /// The agent's `get_state` on float32 observations (numpy float32
    /// `arctan2`): `[o0, o1, atan2(o3, o2), o4, o5, o6, o7]` (missing entries read as NaN).
    fn obs_to_state_f32(&self, obs: &[f32]) -> Vec<f32> {
        let o: [f32; OBS_DIM] = padded(obs, f32::NAN);
        vec![o[0], o[1], o[3].atan2(o[2]), o[4], o[5], o[6], o[7]]
    }
}
