//! The baselines on the authors' other tasks (issue 17): the Lagrangian
//! methods get per-task defaults sized in full-length episodes with the
//! task's cost limit, LAC its target entropy and learning-rate decay from the
//! task's action dimension and step budget (`nlbac::task::baseline_defaults`),
//! and every baseline (SAC-RCBF with the task's robust barriers) trains and
//! evaluates on Unicycle and PVTOL through the common entry points, from its
//! defaults alone.

mod common;
use common::{single_threaded, train_options_on, TempDir};

use nlbac::algo::registry::resolve_config;
use nlbac::cli::eval::evaluate;
use nlbac::cli::train::run_train;
use nlbac::env::make_env;

/// (task, episode length, the task's cost limit).
const TASKS: [(&str, usize, f64); 2] = [("unicycle", 1200, 1.0), ("pvtol", 2000, 10.0)];

#[test]
fn lac_takes_the_task_action_dimension_and_step_budget() {
    // Both tasks have 2-D actions; their README budgets are 200 x 1200 and 400 x 2000 steps.
    for (task, budget) in [("unicycle", 240_000), ("pvtol", 800_000)] {
        let cfg = resolve_config("lac", task, None).unwrap();
        assert_eq!(cfg["target_entropy"], -2.0, "lac on {task}");
        assert_eq!(cfg["max_global_steps"], budget, "lac on {task}");
    }
    // Car following keeps LAC's own: -dim(A) = -1 and its 200 x 300 budget.
    let cfg = resolve_config("lac", "car-following", None).unwrap();
    assert_eq!((cfg["target_entropy"].as_f64(), cfg["max_global_steps"].as_u64()), (Some(-1.0), Some(60_000)));
}

#[test]
fn lagrangian_baselines_are_sized_by_the_task_episode_and_take_its_cost_limit() {
    for (task, len, limit) in TASKS {
        assert_eq!(make_env(task).unwrap().spec().max_steps, len);
        for algo in ["ppo-lag", "trpo-lag", "cpo"] {
            let cfg = resolve_config(algo, task, None).unwrap();
            assert_eq!(cfg["core"]["epoch_steps"], 4 * len, "{algo} on {task}");
            assert_eq!(cfg["core"]["cost_limit"], limit, "{algo} on {task}");
        }
        let cfg = resolve_config("mbppo-lag", task, None).unwrap();
        assert_eq!(cfg["real_steps_per_epoch"], 10 * len, "mbppo-lag on {task}");
        assert_eq!(cfg["horizon"], len);
        assert_eq!(cfg["time_input"], "none");
        assert_eq!(cfg["domain_margin"], 0.1, "imagined paths are cut outside the data");
        assert_eq!(cfg["model"]["scale_targets"], true);
        assert_eq!(cfg["agent"]["core"]["epoch_steps"], 20 * len);
        assert_eq!(cfg["agent"]["core"]["cost_limit"], limit);
    }
    // Car following keeps its own.
    assert_eq!(resolve_config("ppo-lag", "car-following", None).unwrap()["core"]["epoch_steps"], 1200);
    assert_eq!(resolve_config("mbppo-lag", "car-following", None).unwrap()["horizon"], 300);
    let car = resolve_config("mbppo-lag", "car-following", None).unwrap();
    assert!(car["domain_margin"].is_null(), "car following never cuts");
    assert_eq!(car["model"]["scale_targets"], false);
}

#[test]
fn every_baseline_trains_and_evaluates_on_both_tasks_from_its_defaults() {
    single_threaded();
    let dir = TempDir::new("baselines_on_tasks");
    for (task, _, _) in TASKS {
        for algo in ["ppo-lag", "trpo-lag", "cpo", "mbppo-lag", "lac", "sac-rcbf"] {
            let out = dir.path().join(format!("{algo}_{task}"));
            let opts = train_options_on(task, algo, 0, &out, None, 1, 1);
            assert_eq!(run_train(&opts).unwrap_or_else(|e| panic!("{algo} on {task}: {e}")), 1);
            let summary = evaluate(&out.join("checkpoint.safetensors"), 1, 0, false, &mut Vec::new()).unwrap_or_else(|e| panic!("eval {algo} on {task}: {e}"));
            assert_eq!(summary["summary"]["episodes"], 1, "{algo} on {task}: {summary}");
            assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite(), "{algo} on {task}: {summary}");
        }
    }
}
