//! `paper/REPRODUCTION.md` agrees with `experiments/results/`: its generated
//! table and claim verdicts are recomputed from the committed CSVs
//! (`nlbac::reproduction`), and a tampered copy is caught.

mod common;
use common::TempDir;
use std::path::Path;

use nlbac::reproduction::{check_report, render, summarize, Verdict, BEGIN, END};

#[test]
fn the_committed_report_matches_the_committed_csvs() {
    check_report(Path::new("paper/REPRODUCTION.md"), Path::new("experiments/results")).unwrap();
}

#[test]
fn a_tampered_report_or_a_changed_csv_is_caught() {
    let dir = TempDir::new("tamper");
    // A results tree with one method, two seeds of 200 episodes.
    for (seed, violations) in [(0u64, 0.0), (1, 2.0)] {
        let run = dir.path().join("results/nlbac").join(format!("s{seed}"));
        std::fs::create_dir_all(&run).unwrap();
        let mut csv = String::from("episode,reward,violations,wall_seconds\n");
        for e in 0..200 {
            csv.push_str(&format!("{e},{},{violations},{}\n", e as f64 + seed as f64, 6.0 * (e + 1) as f64));
        }
        std::fs::write(run.join("progress.csv"), csv).unwrap();
    }
    let results = dir.path().join("results");
    let s = summarize(&results, "nlbac").unwrap().unwrap();
    assert_eq!(s.seeds, vec![0, 1]);
    assert!((s.reward_last.mean - 175.0).abs() < 1e-12, "{}", s.reward_last.mean); // mean of 150..199 is 174.5, +0 / +1
    assert!((s.violations_last.mean - 1.0).abs() < 1e-12);
    assert!((s.violations_last.std - 2f64.sqrt()).abs() < 1e-12);
    assert!((s.wall_seconds.mean - 1200.0).abs() < 1e-9);
    let block = render(&results).unwrap();
    assert!(block.starts_with(BEGIN) && block.ends_with(END));
    assert!(block.contains("| nlbac | 2 (0, 1) | 175.0 ± 0.7 | 1.00 ± 1.41 |"), "{block}");
    assert!(block.contains("| sac-rcbf | 0 | - |"));
    let claims = nlbac::reproduction::claims(&[s]);
    assert_eq!(claims[1].verdict, Verdict::Holds, "mean violations 1.0 <= 1");
    assert_eq!(claims[2].verdict, Verdict::NotEvaluated);

    let report = dir.file("REPRODUCTION.md", format!("# Report\n\nprose\n\n{block}\n\nmore prose\n"));
    check_report(&report, &results).unwrap();
    // Editing a number in the file is caught.
    let tampered = std::fs::read_to_string(&report).unwrap().replace("175.0 ± 0.7", "195.0 ± 0.7");
    std::fs::write(&report, tampered).unwrap();
    let err = check_report(&report, &results).unwrap_err().to_string();
    assert!(err.contains("195.0") && err.contains("175.0"), "{err}");
    // So is a CSV that changed under an unchanged report.
    nlbac::reproduction::update_report(&report, &results).unwrap();
    check_report(&report, &results).unwrap();
    let csv = results.join("nlbac/s1/progress.csv");
    let text = std::fs::read_to_string(&csv).unwrap().replacen(",2,", ",3,", 1);
    std::fs::write(&csv, text).unwrap();
    assert!(check_report(&report, &results).is_err());
    // A seed short of 200 episodes does not count.
    let short = results.join("nlbac/s2");
    std::fs::create_dir_all(&short).unwrap();
    std::fs::write(short.join("progress.csv"), "episode,reward,violations,wall_seconds\n0,1,0,1\n").unwrap();
    assert_eq!(summarize(&results, "nlbac").unwrap().unwrap().seeds, vec![0, 1]);
}
