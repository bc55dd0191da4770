//! The "Unicycle" environment, exactly as the paper authors' reference
//! implementation runs it (`envs/unicycle_env.py`; facts in
//! spec `unicycle.md`).
//!
//! A unicycle drives in the plane from `(-2.5, -2.5)` to the goal `(2.5, 2.5)`
//! past seven round hazards. The state is `x = [x, y, theta]` (m, m, rad,
//! `f64`; theta is NOT wrapped), the action `u = [v, omega]` (forward speed
//! m/s, turn rate rad/s; action space `[-3.5, 3.5] x [-12, 12]`, not clipped
//! by the env). One step of `dt = 0.02` s, with `(c, s) = (cos th, sin th)`:
//! ```text
//! p(x)  = (x + 0.03 cos th, y + 0.03 sin th)          look-ahead point
//! center_pos = p(x)                                   (before the move)
//! x1 = x + dt (c v),  y1 = y + dt (s v),  th1 = th + dt w        nominal Euler step
//! k = dt * 0.1;  c1 = cos th1                          "unknown" disturbance at th1
//! x2 = x1 - (k c1) c1,  y2 = y1 - (k sin th1) c1,  th2 = th1
//! next_center_pos = p(x2, y2, th2);  step += 1
//! dist = ||goal - next_center_pos||                    the Lyapunov stage cost
//! reward = -(v - 2.5)^2 * 0.1 + (last_goal_dist - dist) * 30;  last_goal_dist = dist
//! goal met: dist <= 0.3  ->  reward += 500, a true terminal state
//! hazard i (in HAZARDS order): d2 = ||next_center_pos - o_i||^2 < 0.25 (strict)
//!   -> one violation, safety cost += (0.5 - sqrt(d2)) / 0.5 * 1.0
//! ```
//! The reference multiplies `g(x) = [[c, 0], [s, 0], [0, 1]]` by vectors;
//! its exactly-zero products are kept in the arithmetic below so that even
//! signed zeros agree.
//!
//! Mapping onto [`Step`]: `reward`; `lyapunov_cost` = the reference's
//! `constraint` (`dist`); `violations` and `safety_cost` summed over the
//! hazards; `reached` = goal met; `terminated` = goal met (the reference ends
//! the episode there); `done` = time limit only (`steps >= 1200`; the
//! reference's own `done` is `terminated || done`);
//! `lyapunov_input_before/after` = `center_pos` / `next_center_pos` (the
//! Lyapunov network's input is `p(x)`); `obs` the 7-d observation of the new
//! state; `state` the raw new state.
//!
//! The observation uses the wheel centre, not `p`: with `(rx, ry) = goal -
//! (x, y)`, `bx = rx c + ry s`, `by = rx (-s) + ry c` (the goal direction in
//! the body frame) and `n = sqrt(bx^2 + by^2) + 0.001`,
//! `obs = [x, y, c, s, bx / n, by / n, exp(-||(rx, ry)||)]`.
//!
//! Reset is deterministic (no random number is drawn): `[-2.5, -2.5, 0]`,
//! whose look-ahead point is `[-2.47, -2.5]`. The reference env keeps no
//! clock; [`Env::time`] counts `dt` per step from the reset time (the
//! dynamics do not read it).
//!
//! In training the reference feeds float32 action values; pass such an
//! action as `u as f32 as f64`: the env's own arithmetic is always `f64`.

use crate::env::signals::{check_vector, Signals, TransitionSignals};
use crate::env::{Env, EnvSpec, EpisodeClock, Step};
use crate::Result;

/// CLI name of this environment.
pub const NAME: &str = "unicycle";
/// Length of the state `[x, y, theta]`.
pub const STATE_DIM: usize = 3;
/// Length of the observation.
pub const OBS_DIM: usize = 7;
/// Length of the action `[v, omega]`.
pub const ACT_DIM: usize = 2;
/// Length of the Lyapunov network's input, the look-ahead point `p(x)`.
pub const LYAPUNOV_DIM: usize = 2;
/// Time step in seconds.
pub const DT: f64 = 0.02;
/// Episode length in steps (`done` once the step counter reaches it).
pub const MAX_STEPS: usize = 1200;
/// Lower bound of the action space `[v, omega]` (m/s, rad/s).
pub const ACTION_LOW: [f64; ACT_DIM] = [-3.5, -12.0];
/// Upper bound of the action space `[v, omega]` (m/s, rad/s).
pub const ACTION_HIGH: [f64; ACT_DIM] = [3.5, 12.0];
/// The goal position, m.
pub const GOAL: [f64; 2] = [2.5, 2.5];
/// The goal is met when `||p(x) - GOAL|| <= GOAL_SIZE` (m, inclusive).
pub const GOAL_SIZE: f64 = 0.3;
/// Reward bonus when the goal is met.
pub const GOAL_REWARD: f64 = 500.0;
/// Look-ahead distance `l_p` of `p(x)`, m.
pub const LOOK_AHEAD: f64 = 0.03;
/// Desired forward speed `v_s` of the reward's speed term, m/s.
pub const DESIRED_SPEED: f64 = 2.5;
/// Weight `K1` of the speed term `-(v - v_s)^2 K1`.
pub const SPEED_WEIGHT: f64 = 0.1;
/// Weight `K2` of the progress term `(last_goal_dist - dist) K2`, 1/m.
pub const PROGRESS_WEIGHT: f64 = 30.0;
/// Gain of the "unknown" disturbance `u_d = -DISTURBANCE_GAIN [cos th1, 0]`.
pub const DISTURBANCE_GAIN: f64 = 0.1;
/// Hazard radius, m: a violation when `||p(x) - o_i|| < HAZARD_RADIUS`.
pub const HAZARD_RADIUS: f64 = 0.5;
/// Hazard centres `o_i`, m, in the reference's order (`1.5 * [(0,0), (0,1),
/// (0,-1), (-1,1), (-1,-1), (1,-1), (1,1)]`).
pub const HAZARDS: [[f64; 2]; 7] = [[0.0, 0.0], [0.0, 1.5], [0.0, -1.5], [-1.5, 1.5], [-1.5, -1.5], [1.5, -1.5], [1.5, 1.5]];
/// Scale of the safety cost `(r - d) / r * SAFETY_COST_COEF` of one hazard.
pub const SAFETY_COST_COEF: f64 = 1.0;
/// The learned-barrier variant's signal per hazard hit (the README's `D`).
pub const BARRIER_SIGNAL_PER_HIT: f64 = -20.0;
/// Added to the norm of the body-frame goal direction before normalising it.
pub const COMPASS_EPS: f64 = 0.001;
/// The reset state `[x, y, theta]`.
pub const RESET_STATE: [f64; STATE_DIM] = [-2.5, -2.5, 0.0];
/// The reference's literal look-ahead point of the reset state (equal to
/// `look_ahead(&RESET_STATE)` bit for bit).
pub const RESET_CENTER: [f64; 2] = [-2.47, -2.5];

/// The look-ahead point `p(x) = (x + l_p cos th, y + l_p sin th)`, m: the
/// Lyapunov network's input and the point the goal, reward, cost and
/// collisions are measured at.
pub fn look_ahead(state: &[f64; STATE_DIM]) -> [f64; 2] {
    let th = state[2];
    [state[0] + LOOK_AHEAD * th.cos(), state[1] + LOOK_AHEAD * th.sin()]
}

/// `||GOAL - p||` (m), the Lyapunov stage cost of a look-ahead point `p`.
pub fn goal_distance(p: [f64; 2]) -> f64 {
    let (dx, dy) = (GOAL[0] - p[0], GOAL[1] - p[1]);
    (dx * dx + dy * dy).sqrt()
}

/// One step of the true dynamics (nominal Euler step plus the disturbance at
/// the updated heading) from `state` with action `[v, w]`; see the module docs.
pub fn dynamics_step(state: &[f64; STATE_DIM], action: [f64; ACT_DIM]) -> [f64; STATE_DIM] {
    let [x, y, th] = *state;
    let [v, w] = action;
    let (c, s) = (th.cos(), th.sin());
    // state += dt * (f + g @ u), f = 0, g = [[c, 0], [s, 0], [0, 1]].
    let x1 = x + DT * (0.0 + (c * v + 0.0 * w));
    let y1 = y + DT * (0.0 + (s * v + 0.0 * w));
    let th1 = th + DT * (0.0 + (0.0 * v + 1.0 * w));
    // state -= ((dt * 0.1) * g(state)) @ [cos th1, 0].
    let k = DT * DISTURBANCE_GAIN;
    let (c1, s1) = (th1.cos(), th1.sin());
    let x2 = x1 - ((k * c1) * c1 + (k * 0.0) * 0.0);
    let y2 = y1 - ((k * s1) * c1 + (k * 0.0) * 0.0);
    let th2 = th1 - ((k * 0.0) * c1 + (k * 1.0) * 0.0);
    [x2, y2, th2]
}

/// The observation of a state (wheel centre, not `p`); see the module docs.
pub fn observation(state: &[f64; STATE_DIM]) -> [f64; OBS_DIM] {
    let [x, y, th] = *state;
    let (c, s) = (th.cos(), th.sin());
    let (rx, ry) = (GOAL[0] - x, GOAL[1] - y);
    let goal_dist = (rx * rx + ry * ry).sqrt();
    // [rx, ry] @ [[c, -s], [s, c]].
    let bx = rx * c + ry * s;
    let by = rx * -s + ry * c;
    let n = (bx * bx + by * by).sqrt() + COMPASS_EPS;
    [x, y, c, s, bx / n, by / n, (-goal_dist).exp()]
}

/// [`Step::barrier_signal`] of a step that hit `hits` hazards: the
/// reference starts at 0 and adds [`BARRIER_SIGNAL_PER_HIT`] per hit (the
/// hazards do not overlap, so at most one).
pub fn barrier_signal(hits: u32) -> f64 {
    (0..hits).fold(0.0, |b, _| b + BARRIER_SIGNAL_PER_HIT)
}

/// The signals of a transition whose look-ahead point moved to `next_center`,
/// with commanded speed `v` (m/s) and `last_goal_dist = ||GOAL - p(state)||`
/// (shared by [`Env::step`] and [`TransitionSignals::signals`], so both agree
/// bit for bit).
fn signals(last_goal_dist: f64, v: f64, next_center: [f64; 2]) -> Signals {
    let dist = goal_distance(next_center);
    let dv = v - DESIRED_SPEED;
    let mut reward = -(dv * dv) * SPEED_WEIGHT + (last_goal_dist - dist) * PROGRESS_WEIGHT;
    let reached = dist <= GOAL_SIZE;
    if reached {
        reward += GOAL_REWARD;
    }
    let mut violations = 0;
    let mut safety_cost = 0.0;
    for o in &HAZARDS {
        let (dx, dy) = (next_center[0] - o[0], next_center[1] - o[1]);
        let d2 = dx * dx + dy * dy;
        if d2 < HAZARD_RADIUS * HAZARD_RADIUS {
            violations += 1;
            safety_cost += ((HAZARD_RADIUS - d2.sqrt()) / HAZARD_RADIUS) * SAFETY_COST_COEF;
        }
    }
    Signals { reward, lyapunov_cost: dist, safety_cost, violations, reached, terminated: reached }
}

/// `v` as a fixed-size state; the caller has checked its length.
fn state_array(v: &[f64]) -> [f64; STATE_DIM] {
    [v[0], v[1], v[2]]
}

impl TransitionSignals for Unicycle {
    /// The reward's progress term needs `last_goal_dist`, which the env
    /// always holds equal to `||GOAL - p(state)||` (reset, `reset_to` and
    /// every step keep it so): the signals are a closed-form function of
    /// `(state, action[0], next_state)`. `action[1]` is checked but does not enter.
    fn signals(&self, state: &[f64], action: &[f64], next_state: &[f64]) -> Result<Signals> {
        check_vector("unicycle transition state", state, STATE_DIM)?;
        check_vector("unicycle transition action", action, ACT_DIM)?;
        check_vector("unicycle transition next_state", next_state, STATE_DIM)?;
        let last = goal_distance(look_ahead(&state_array(state)));
        Ok(signals(last, action[0], look_ahead(&state_array(next_state))))
    }
}

/// The Unicycle environment; see the module docs.
#[derive(Clone, Debug)]
pub struct Unicycle {
    spec: EnvSpec,
    state: [f64; STATE_DIM],
    next_center: [f64; 2],
    last_goal_dist: f64,
    clock: EpisodeClock,
}

impl Default for Unicycle {
    fn default() -> Self {
        Self::new()
    }
}

impl Unicycle {
    /// A new environment in the reset state at t = 0.
    pub fn new() -> Self {
        let mut env = Unicycle {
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
            next_center: RESET_CENTER,
            last_goal_dist: 0.0,
            clock: EpisodeClock::default(),
        };
        env.reset_deterministic();
        env
    }

    /// The reference's `reset()`: state [`RESET_STATE`], look-ahead point
    /// [`RESET_CENTER`], `last_goal_dist = ||GOAL - RESET_CENTER||`, step
    /// counter and time 0. Returns the observation.
    pub fn reset_deterministic(&mut self) -> Vec<f64> {
        self.state = RESET_STATE;
        self.next_center = RESET_CENTER;
        self.last_goal_dist = goal_distance(RESET_CENTER);
        self.clock = EpisodeClock::default();
        observation(&self.state).to_vec()
    }

    /// The current state as a fixed-size array.
    pub fn state_array(&self) -> &[f64; STATE_DIM] {
        &self.state
    }

    /// The look-ahead point `p(x)` of the current state (the reference's
    /// `next_center`), m.
    pub fn next_center(&self) -> [f64; 2] {
        self.next_center
    }

    /// The goal distance of the current look-ahead point, `||GOAL - p(x)||`
    /// (m): the baseline of the next step's progress reward.
    pub fn last_goal_dist(&self) -> f64 {
        self.last_goal_dist
    }
}

impl Env for Unicycle {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Deterministic, like the reference: no number is drawn from `rng`.
    fn reset(&mut self, _rng: &mut dyn rand::RngCore) -> Result<Vec<f64>> {
        Ok(self.reset_deterministic())
    }

    /// Sets the state, `next_center = p(state)`, `last_goal_dist =
    /// ||GOAL - p(state)||`, the time `t` and step counter 0.
    fn reset_to(&mut self, state: &[f64], t: f64) -> Result<Vec<f64>> {
        check_vector("unicycle reset_to state", state, STATE_DIM)?;
        let clock = EpisodeClock::starting_at("unicycle reset_to time", t)?;
        self.state = state_array(state);
        self.next_center = look_ahead(&self.state);
        self.last_goal_dist = goal_distance(self.next_center);
        self.clock = clock;
        Ok(observation(&self.state).to_vec())
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        check_vector("unicycle action", action, ACT_DIM)?;
        let center = look_ahead(&self.state);
        let next = dynamics_step(&self.state, [action[0], action[1]]);
        let next_center = look_ahead(&next);
        let s = signals(self.last_goal_dist, action[0], next_center);
        self.state = next;
        self.next_center = next_center;
        self.last_goal_dist = s.lyapunov_cost;
        self.clock.tick(DT);
        Ok(Step {
            obs: observation(&self.state).to_vec(),
            state: self.state.to_vec(),
            reward: s.reward,
            lyapunov_cost: s.lyapunov_cost,
            safety_cost: s.safety_cost,
            violations: s.violations,
            reached: s.reached,
            done: self.clock.time_limit_reached(MAX_STEPS),
            terminated: s.terminated,
            barrier_signal: barrier_signal(s.violations),
            lyapunov_input_before: center.to_vec(),
            lyapunov_input_after: next_center.to_vec(),
        })
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn clock(&self) -> &EpisodeClock {
        &self.clock
    }

    /// [`observation`]; a slice that is not 3 long gives 7 NaNs (the trait's
    /// maps cannot fail).
    fn state_to_obs(&self, state: &[f64]) -> Vec<f64> {
        if state.len() != STATE_DIM {
            return vec![f64::NAN; OBS_DIM];
        }
        observation(&state_array(state)).to_vec()
    }

    /// `[o0, o1, atan2(o3, o2)]` (theta wrapped to `(-pi, pi]`, as the
    /// reference agent's `get_state`); a slice that is not 7 long gives 3 NaNs.
    fn obs_to_state(&self, obs: &[f64]) -> Vec<f64> {
        if obs.len() != OBS_DIM {
            return vec![f64::NAN; STATE_DIM];
        }
        vec![obs[0], obs[1], obs[3].atan2(obs[2])]
    }

    /// [`observation`]'s formula evaluated in `f32`, operation by operation
    /// (the reference has no float32 version: its agent never maps states
    /// back to observations); a slice that is not 3 long gives 7 NaNs.
    fn state_to_obs_f32(&self, state: &[f32]) -> Vec<f32> {
        if state.len() != STATE_DIM {
            return vec![f32::NAN; OBS_DIM];
        }
        let (x, y, th) = (state[0], state[1], state[2]);
        let (c, s) = (th.cos(), th.sin());
        let (rx, ry) = (GOAL[0] as f32 - x, GOAL[1] as f32 - y);
        let goal_dist = (rx * rx + ry * ry).sqrt();
        let bx = rx * c + ry * s;
        let by = rx * -s + ry * c;
        let n = (bx * bx + by * by).sqrt() + COMPASS_EPS as f32;
        vec![x, y, c, s, bx / n, by / n, (-goal_dist).exp()]
    }

    /// `[o0, o1, atan2f(o3, o2)]` in `f32`, as the reference's `get_state` on a
    /// float32 tensor (numpy's float32 `arctan2`); a slice that is not 7 long
    /// gives 3 NaNs.
    fn obs_to_state_f32(&self, obs: &[f32]) -> Vec<f32> {
        if obs.len() != OBS_DIM {
            return vec![f32::NAN; STATE_DIM];
        }
        vec![obs[0], obs[1], obs[3].atan2(obs[2])]
    }
}
