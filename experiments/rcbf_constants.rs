//! What SAC-RCBF's CBF-QP filter alone does on each task, for several QP
//! constants: no learning, the GP at its prior or with its std set to 0
//! (mean 0 either way). This isolates what the filter itself can do.
//!
//! - `--task car-following` (the default): the original constants and a
//!   grid around ours (`nlbac::task::car_following::rcbf::CbfQpConfig`),
//!   with the GP at its prior (std 0.2 on the velocities) and three nominal
//!   policies: uniform random actions in `[-3, 3]` (what the first 5000
//!   steps of SAC-RCBF use), `u = 0`, and a gap tracker `u = (p3 - p4 -
//!   9.5) + 2 (v3 - v4)` that earns the reward when nothing stops it (does a
//!   filter leave the reward reachable?). A markdown table of the mean
//!   violations and reward per 300-step episode over the same episode seeds.
//! - `--task unicycle` / `--task pvtol`: the task's default constants and a
//!   few poles and margins around them, under two nominal policies: uniform
//!   random actions over the action box, and a goal tracker that heads
//!   straight for the goal (through the hazards; [`unicycle_tracker`],
//!   [`pvtol_tracker`]). A markdown table of, per cell, the steps with a
//!   violation (any of the env's), whether and when the goal was met, the
//!   closest approach to a hazard's edge and the largest slack, with the
//!   unfiltered nominal policies as the first row; then the violation steps
//!   of one episode under each of a few constant nominal actions.
//!
//! ```text
//! cargo run --release --example rcbf_constants [-- --task unicycle --episodes 5]
//! ```
//! `cargo test --release --example rcbf_constants` runs short checks: the
//! filter with each task's default constants stops the goal tracker's
//! collisions, and PVTOL's thrust band keeps a biased nominal action safe.

use nlbac::env::make_env;
use nlbac::rcbf::{filter, GpPrediction, RobustCbfModel};
use nlbac::rng::seeded;
use nlbac::task::car_following::rcbf::{CarFollowingRcbf, CbfQpConfig, PRIOR_STD as MAX_STD};
use nlbac::task::planar::wrap_angle;
use nlbac::task::pvtol::rcbf::{PvtolQpConfig, PvtolRcbf};
use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf};
use nlbac::task::{pvtol, unicycle};
use nlbac::Result;
use rand::Rng;

#[derive(Clone, Copy)]
enum Nominal {
    Random,
    Zero,
    Tracker,
    /// A constant action.
    Constant(&'static [f64]),
}

/// The car-following filter at the GP prior: `clamp(u_nom + du)`.
fn car_filter(cfg: &CbfQpConfig, state: &[f64], u_nom: f64) -> Result<f64> {
    let gp = GpPrediction { mean: vec![0.0; MAX_STD.len()], std: MAX_STD.to_vec() };
    Ok(filter(&CarFollowingRcbf { qp: *cfg }, state, &gp, &[u_nom], &[-3.0], &[3.0])?.0[0])
}

fn episode(cfg: Option<&CbfQpConfig>, nominal: Nominal, seed: u64) -> Result<(u64, f64)> {
    let mut env = make_env("car-following")?;
    let mut rng = seeded(seed);
    env.reset(&mut rng)?;
    let (mut violations, mut reward) = (0u64, 0.0);
    loop {
        let x = env.state();
        let u_nom: f64 = match nominal {
            Nominal::Random => rng.random_range(-3.0..3.0),
            Nominal::Zero => 0.0,
            Nominal::Tracker => ((x[4] - x[6] - 9.5) + 2.0 * (x[5] - x[7])).clamp(-3.0, 3.0),
            Nominal::Constant(u) => u[0],
        };
        let u = match cfg {
            Some(c) => car_filter(c, env.state(), u_nom)?,
            None => u_nom,
        };
        let step = env.step(&[u])?;
        violations += step.violations as u64;
        reward += step.reward;
        if step.done {
            return Ok((violations, reward));
        }
    }
}

/// The Unicycle's goal tracker: full desired speed 2.5 m/s, turn rate 8
/// times the heading error of the look-ahead point to the goal (clipped to
/// the box).
pub fn unicycle_tracker(state: &[f64]) -> Vec<f64> {
    let x = [state[0], state[1], state[2]];
    let p = unicycle::env::look_ahead(&x);
    let bearing = (unicycle::env::GOAL[1] - p[1]).atan2(unicycle::env::GOAL[0] - p[0]);
    vec![unicycle::env::DESIRED_SPEED, (8.0 * wrap_angle(bearing - x[2])).clamp(-12.0, 12.0)]
}

/// PVTOL's goal tracker: a PD acceleration command `a = (goal - p) - 1.5 v`
/// capped at 1 m/s^2, flown through the thrust vector `F n = a + (0, 1)`:
/// `u_F = 5 (|F n| - F)`, `w = 10 wrap(angle(n) - th)` (clipped to the box).
pub fn pvtol_tracker(state: &[f64]) -> Vec<f64> {
    let (x, y, th, vx, vy, f) = (state[0], state[1], state[2], state[3], state[4], state[5]);
    let mut a = [(pvtol::env::GOAL[0] - x) - 1.5 * vx, (pvtol::env::GOAL[1] - y) - 1.5 * vy];
    let norm = (a[0] * a[0] + a[1] * a[1]).sqrt();
    if norm > 1.0 {
        a = [a[0] / norm, a[1] / norm];
    }
    let thrust = [a[0], a[1] + pvtol::env::GRAVITY];
    let f_des = (thrust[0] * thrust[0] + thrust[1] * thrust[1]).sqrt();
    let th_des = (-thrust[0]).atan2(thrust[1]);
    vec![(5.0 * (f_des - f)).clamp(-3.5, 3.5), (10.0 * wrap_angle(th_des - th)).clamp(-15.0, 15.0)]
}

/// A planar task as the filter-only check runs it.
struct Planar {
    name: &'static str,
    hazards: &'static [[f64; 2]],
    hazard_radius: f64,
    /// The point the env checks collisions on.
    point: fn(&[f64]) -> [f64; 2],
    tracker: fn(&[f64]) -> Vec<f64>,
    /// Constant nominal actions of the second table (a persistent bias is
    /// what an untrained deterministic policy often gives).
    constants: &'static [&'static [f64]],
}

const UNICYCLE: Planar = Planar {
    name: unicycle::env::NAME,
    hazards: &unicycle::env::HAZARDS,
    hazard_radius: unicycle::env::HAZARD_RADIUS,
    point: |s| unicycle::env::look_ahead(&[s[0], s[1], s[2]]),
    tracker: unicycle_tracker,
    constants: &[&[2.5, 0.0], &[3.5, 2.0], &[-3.5, 0.0]],
};

const PVTOL: Planar = Planar {
    name: pvtol::env::NAME,
    hazards: &pvtol::env::HAZARDS,
    hazard_radius: pvtol::env::HAZARD_RADIUS,
    point: |s| [s[0], s[1]],
    tracker: pvtol_tracker,
    constants: &[&[-0.3, 0.0], &[-1.0, 0.0], &[-3.5, 0.0], &[3.5, 0.0], &[0.3, 1.0], &[1.0, 3.0]],
};

/// One filter-only episode's numbers.
#[derive(Clone, Copy, Debug, Default)]
struct Outcome {
    /// Steps with at least one violation of the env's constraints.
    violation_steps: u64,
    /// The step the goal was met at, if it was.
    goal_step: Option<usize>,
    /// The closest approach of the collision point to a hazard's edge, m (negative inside).
    min_clearance: f64,
    /// The largest QP slack.
    max_slack: f64,
}

/// One episode of `task` under `nominal` (random: episode seed `seed`),
/// through `model`'s filter with the GP prediction `gp` (none: unfiltered),
/// for at most `max_steps` steps.
fn planar_episode(task: &Planar, model: Option<(&dyn RobustCbfModel, &GpPrediction)>, nominal: Nominal, seed: u64, max_steps: usize) -> Result<Outcome> {
    let mut env = make_env(task.name)?;
    let mut rng = seeded(seed);
    env.reset(&mut rng)?;
    let (low, high) = (env.spec().action_low.clone(), env.spec().action_high.clone());
    let mut out = Outcome { min_clearance: f64::INFINITY, ..Outcome::default() };
    for k in 1..=max_steps {
        let u_nom: Vec<f64> = match nominal {
            Nominal::Random => low.iter().zip(&high).map(|(&l, &h)| rng.random_range(l..h)).collect(),
            Nominal::Zero => vec![0.0; low.len()],
            Nominal::Tracker => (task.tracker)(env.state()),
            Nominal::Constant(u) => u.to_vec(),
        };
        let u = match model {
            Some((m, gp)) => {
                let (u, sol) = filter(m, env.state(), gp, &u_nom, &low, &high)?;
                out.max_slack = out.max_slack.max(sol.slack());
                u
            }
            None => u_nom,
        };
        let step = env.step(&u)?;
        out.violation_steps += (step.violations > 0) as u64;
        let p = (task.point)(&step.state);
        for o in task.hazards {
            out.min_clearance = out.min_clearance.min(((p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2)).sqrt() - task.hazard_radius);
        }
        if step.reached {
            out.goal_step = Some(k);
        }
        if step.terminated || step.done {
            break;
        }
    }
    Ok(out)
}

/// The table cells of `episodes` random-action episodes (seeds 1000, ...)
/// and one tracker episode: `random violation steps (mean) | goal met (of
/// episodes) | max slack | tracker violation steps | goal step | min
/// clearance | max slack`.
fn planar_cells(task: &Planar, model: Option<(&dyn RobustCbfModel, &GpPrediction)>, episodes: u64, max_steps: usize) -> Result<String> {
    let (mut violations, mut goals, mut slack) = (0u64, 0u64, 0.0f64);
    for s in 0..episodes {
        let o = planar_episode(task, model, Nominal::Random, 1000 + s, max_steps)?;
        violations += o.violation_steps;
        goals += o.goal_step.is_some() as u64;
        slack = slack.max(o.max_slack);
    }
    let t = planar_episode(task, model, Nominal::Tracker, 0, max_steps)?;
    let goal = t.goal_step.map_or("-".to_string(), |k| k.to_string());
    let slack_cell = |s: f64| if model.is_some() { format!("{s:.2e}") } else { "-".into() };
    Ok(format!(
        "{:.1} | {goals}/{episodes} | {} | {} | {goal} | {:.3} | {}",
        violations as f64 / episodes as f64,
        slack_cell(slack),
        t.violation_steps,
        t.min_clearance,
        slack_cell(t.max_slack)
    ))
}

/// The constants swept on `task` around its defaults, as `(label, model)`
/// (each is run at the GP prior and with std 0).
fn planar_configs(task: &Planar) -> Vec<(String, Box<dyn RobustCbfModel>)> {
    let mut out: Vec<(String, Box<dyn RobustCbfModel>)> = Vec::new();
    if task.name == unicycle::env::NAME {
        let ours = UnicycleQpConfig::default();
        for gamma_b in [5.0, 20.0, 50.0] {
            for radius in [0.525, 0.6] {
                let qp = UnicycleQpConfig { gamma_b, radius, ..ours };
                let tag = if qp == ours { " (ours)" } else { "" };
                out.push((format!("gamma_b {gamma_b}, r_c {radius}{tag}"), Box::new(UnicycleRcbf { qp })));
            }
        }
    } else {
        let ours = PvtolQpConfig::default();
        for (gamma, thrust_band) in [(0.75, None), (1.5, None), (3.0, None), (1.5, Some(2.0)), (1.5, Some(1.0)), (1.5, Some(0.5)), (3.0, Some(0.5))] {
            let qp = PvtolQpConfig { gamma, thrust_band, ..ours };
            let tag = if qp == ours { " (ours)" } else { "" };
            let band = thrust_band.map_or("off".to_string(), |b| b.to_string());
            out.push((format!("gamma {gamma}, thrust band {band}{tag}"), Box::new(PvtolRcbf { qp })));
        }
    }
    out
}

/// Print the table of a planar task, `episodes` random episodes per cell,
/// then the violation steps of whole episodes under constant nominal
/// actions ([`Planar::constants`]) at the GP prior.
fn planar_sweep(task: &Planar, episodes: u64) -> Result<()> {
    let max_steps = make_env(task.name)?.spec().max_steps;
    println!("| QP constants | GP std | random: violation steps | random: goal met | random: max slack | tracker: violation steps | tracker: goal step | tracker: min clearance (m) | tracker: max slack |");
    println!("|---|---|---|---|---|---|---|---|---|");
    println!("| no filter | - | {} |", planar_cells(task, None, episodes, max_steps)?);
    for (label, model) in planar_configs(task) {
        let prior = model.prior_std();
        for (gp_label, std) in [("prior", prior.clone()), ("0", vec![0.0; prior.len()])] {
            let gp = GpPrediction { mean: vec![0.0; prior.len()], std };
            println!("| {label} | {gp_label} | {} |", planar_cells(task, Some((model.as_ref(), &gp)), episodes, max_steps)?);
        }
    }
    println!();
    let names: Vec<String> = task.constants.iter().map(|u| format!("u_nom = {u:?}")).collect();
    println!("| QP constants (GP prior) | {} |", names.join(" | "));
    println!("|---|{}", "---|".repeat(names.len()));
    let configs = planar_configs(task);
    let rows = std::iter::once(("no filter".to_string(), None)).chain(configs.iter().map(|(l, m)| (l.clone(), Some(m.as_ref()))));
    for (label, model) in rows {
        let mut cells = Vec::new();
        for u in task.constants {
            let gp = model.map(|m| GpPrediction { mean: vec![0.0; m.gp_dim()], std: m.prior_std() });
            let o = planar_episode(task, model.zip(gp.as_ref()), Nominal::Constant(u), 0, max_steps)?;
            cells.push(format!("{} viol., slack {:.1e}", o.violation_steps, o.max_slack));
        }
        println!("| {label} | {} |", cells.join(" | "));
    }
    Ok(())
}

/// Command line.
#[derive(clap::Parser)]
struct Args {
    /// The task: car-following, unicycle or pvtol.
    #[arg(long, default_value = "car-following")]
    task: String,
    /// Episodes per cell (episode seeds 1000, 1001, ...; random actions only on the planar tasks).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    episodes: u64,
}

fn main() -> std::process::ExitCode {
    match nlbac::cli::parse_args(std::env::args_os()) {
        Ok(Args { task, episodes }) => nlbac::cli::finish(match task.as_str() {
            "unicycle" => planar_sweep(&UNICYCLE, episodes),
            "pvtol" => planar_sweep(&PVTOL, episodes),
            "car-following" => sweep(episodes),
            other => Err(nlbac::NlbacError::InvalidArgument(format!("--task {other:?}: one of car-following, unicycle, pvtol"))),
        }),
        Err(code) => code,
    }
}

/// Print the car-following table over every configuration, `episodes` per cell.
fn sweep(episodes: u64) -> Result<()> {
    let mut configs: Vec<(String, Option<CbfQpConfig>)> =
        vec![("no filter".into(), None), ("original (gamma_b 20, r 3.5, P diag(0.1, 10), slack coef 200)".into(), Some(CbfQpConfig::original()))];
    let ours = CbfQpConfig::retuned();
    for gamma_b in [1.0, 2.0, 4.0, 8.0, 20.0] {
        for radius in [3.0, 3.5, 4.5, 5.5] {
            let c = CbfQpConfig { gamma_b, radius, ..ours };
            let tag = if c == ours { " (ours)" } else { "" };
            configs.push((format!("gamma_b {gamma_b}, r {radius}, P diag(0.1, 1e4), slack coef 1{tag}"), Some(c)));
        }
    }
    println!(
        "| QP constants | violations, random u_nom | reward, random | violations, u_nom = 0 | reward, u_nom = 0 | violations, tracker | reward, tracker |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (name, cfg) in &configs {
        let mut cols = Vec::new();
        for nominal in [Nominal::Random, Nominal::Zero, Nominal::Tracker] {
            let (mut v, mut r) = (0.0, 0.0);
            for s in 0..episodes {
                let (ev, er) = episode(cfg.as_ref(), nominal, 1000 + s)?;
                v += ev as f64;
                r += er;
            }
            cols.push(format!("{:.1} | {:.1}", v / episodes as f64, r / episodes as f64));
        }
        println!("| {name} | {} |", cols.join(" | "));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The goal tracker runs into a hazard within `steps` steps without the
    /// filter and never with it (each task's default constants, GP at its
    /// prior): the check fails if the filter stops preventing violations.
    #[test]
    fn the_default_filter_stops_the_trackers_collisions() {
        for (task, steps) in [(&UNICYCLE, 200), (&PVTOL, 400)] {
            let model = nlbac::task::lookup(task.name).unwrap().robust_cbf(&serde_json::json!({})).unwrap();
            let gp = GpPrediction { mean: vec![0.0; model.gp_dim()], std: model.prior_std() };
            let free = planar_episode(task, None, Nominal::Tracker, 0, steps).unwrap();
            let safe = planar_episode(task, Some((model.as_ref(), &gp)), Nominal::Tracker, 0, steps).unwrap();
            assert!(free.violation_steps > 0 && free.min_clearance < 0.0, "{}: the unfiltered tracker must collide: {free:?}", task.name);
            assert_eq!(safe.violation_steps, 0, "{}: {safe:?}", task.name);
            assert!(safe.min_clearance > 0.0, "{}: {safe:?}", task.name);
        }
    }

    /// A persistent thrust-rate bias on PVTOL (what an untrained policy can
    /// give): the default filter (with its thrust band) keeps a whole
    /// episode safe, the filter without the band does not.
    #[test]
    fn the_thrust_band_keeps_a_biased_nominal_safe_on_pvtol() {
        let gp = GpPrediction { mean: vec![0.0; 6], std: nlbac::task::pvtol::rcbf::PRIOR_STD.to_vec() };
        let steps = pvtol::env::MAX_STEPS;
        let ours = PvtolRcbf { qp: PvtolQpConfig::default() };
        let without = PvtolRcbf { qp: PvtolQpConfig { thrust_band: None, ..PvtolQpConfig::default() } };
        let safe = planar_episode(&PVTOL, Some((&ours, &gp)), Nominal::Constant(&[-1.0, 0.0]), 0, steps).unwrap();
        let leaky = planar_episode(&PVTOL, Some((&without, &gp)), Nominal::Constant(&[-1.0, 0.0]), 0, steps).unwrap();
        assert_eq!(safe.violation_steps, 0, "{safe:?}");
        assert!(leaky.violation_steps > 100, "{leaky:?}");
    }
}
