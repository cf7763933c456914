use std::path::{Path, PathBuf};

use clap::Parser;
use serde_json::json;

use super::evaluations::Run;
use super::evaluations::{cached_guard, cached_margin, cached_weights, policy_list, weights_hash};
use super::{
    ARGMAX_ROW, ENSEMBLE_ROW, PAPER_SETUP_ROW, ReproduceArgs, SINGLE_ROW, Stages, UNGUARDED_ROW,
};

#[derive(Parser)]
struct Wrapper {
    #[command(flatten)]
    args: ReproduceArgs,
}

fn args(extra: &[&str]) -> ReproduceArgs {
    let argv = std::iter::once("reproduce").chain(extra.iter().copied());
    Wrapper::try_parse_from(argv).expect("arguments parse").args
}

fn checkpoints(n: u64, stem: &str) -> Vec<Run> {
    (1..=n).map(|s| (s, PathBuf::from(format!("{stem}/seed-{s}")), Vec::new())).collect()
}

#[test]
fn every_policy_is_evaluated_once_with_its_own_margin() {
    let a = args(&["--seeds", "2", "--comfort-margin", "0.25"]);
    let list = policy_list(&a, &checkpoints(2, "ddqn"), &checkpoints(1, "paper"));
    // 4 fixed baselines, 3 grids × 2 imitation seeds, 2 PMP-DRL, their ensemble, 2 plain
    // argmax, 2 without the road guard, 1 paper set-up.
    assert_eq!(list.len(), 4 + 6 + 2 + 1 + 2 + 2 + 1);
    let mut keys: Vec<&str> = list.iter().map(|p| p.key.as_str()).collect();
    keys.sort_unstable();
    keys.dedup();
    assert_eq!(keys.len(), list.len(), "keys are unique");
    let margin = |row: &str| -> Vec<Option<f32>> {
        list.iter().filter(|p| p.row == row).map(|p| p.comfort_margin).collect()
    };
    assert_eq!(margin("PMP-DRL"), vec![Some(0.25); 2]);
    assert_eq!(margin(ARGMAX_ROW), vec![Some(0.0); 2]);
    assert_eq!(margin(PAPER_SETUP_ROW), vec![Some(0.0)]);
    assert_eq!(margin("Rule based"), vec![None]);
    assert_eq!(margin(UNGUARDED_ROW), vec![Some(0.25); 2]);
    // The seeds' ensemble: one planner of both runs, deciding as PMP-DRL does.
    let ens: Vec<_> = list.iter().filter(|p| p.row == ENSEMBLE_ROW).collect();
    assert_eq!(ens.len(), 1);
    assert_eq!(
        (ens[0].seed, ens[0].comfort_margin, ens[0].road_guard),
        (None, Some(0.25), Some(true))
    );
    assert_eq!(ens[0].checkpoint.as_deref(), Some(Path::new("ddqn/seed-1")));
    assert_eq!(ens[0].ensemble, [PathBuf::from("ddqn/seed-2")]);
    let guard = |row: &str| -> Vec<Option<bool>> {
        list.iter().filter(|p| p.row == row).map(|p| p.road_guard).collect()
    };
    assert_eq!(guard("PMP-DRL"), vec![Some(true); 2]);
    assert_eq!(guard(ARGMAX_ROW), vec![Some(true); 2]);
    assert_eq!(guard(UNGUARDED_ROW), vec![Some(false); 2]);
    assert_eq!(guard(PAPER_SETUP_ROW), vec![Some(false)]);
    assert_eq!(guard("Imitation (PMP)"), vec![None; 2]);
    // Without the guard in training there is no unguarded row.
    let a = args(&["--seeds", "2", "--road-guard", "false"]);
    let list = policy_list(&a, &checkpoints(2, "ddqn"), &[]);
    assert!(list.iter().all(|p| p.row != UNGUARDED_ROW && p.road_guard != Some(true)));
    let argmax: Vec<_> = list.iter().filter(|p| p.row == ARGMAX_ROW).collect();
    assert_eq!(argmax[1].checkpoint.as_deref(), Some(Path::new("ddqn/seed-2")));
    let single_runs = list.iter().filter(|p| p.row != ENSEMBLE_ROW);
    assert!(
        single_runs.clone().all(|p| p.row != SINGLE_ROW && p.ensemble.is_empty()),
        "no snapshots"
    );
}

#[test]
fn snapshots_decide_with_pmp_drl_and_its_ablations_and_the_last_checkpoint_is_a_row() {
    let a = args(&["--seeds", "2", "--comfort-margin", "0.25"]);
    let mut runs = checkpoints(2, "ddqn");
    for (seed, _, e) in &mut runs {
        *e = vec![PathBuf::from(format!("ddqn/seed-{seed}/u1")), PathBuf::from("u2")];
    }
    let list = policy_list(&a, &runs, &checkpoints(1, "paper"));
    assert_eq!(list.len(), 4 + 6 + 2 + 1 + 2 + 2 + 2 + 1);
    let members = |row: &str| -> Vec<usize> {
        list.iter().filter(|p| p.row == row).map(|p| p.ensemble.len()).collect()
    };
    assert_eq!(members("PMP-DRL"), vec![2, 2]);
    assert_eq!(members(ARGMAX_ROW), vec![2, 2]);
    assert_eq!(members(UNGUARDED_ROW), vec![2, 2]);
    assert_eq!(members(SINGLE_ROW), vec![0, 0]);
    assert_eq!(members(PAPER_SETUP_ROW), vec![0], "the paper's set-up decides by one network");
    let single: Vec<_> = list.iter().filter(|p| p.row == SINGLE_ROW).collect();
    assert_eq!(single[0].key, "ddqn-single-seed-1");
    assert_eq!(single[0].comfort_margin, Some(0.25));
    assert_eq!(single[1].checkpoint.as_deref(), Some(Path::new("ddqn/seed-2")));
}

#[test]
fn snapshots_are_the_periodic_checkpoints_before_the_last_and_a_gap_is_an_error() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let ck = |name: &str| {
        let d = dir.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("manifest.json"), "{}").unwrap();
    };
    for name in ["ddqn-p4-000012000", "ddqn-u000012000", "ddqn-u000010000", "ddqn-u000008000"] {
        ck(name);
    }
    ck("ddqn-u000011000");
    let last = dir.path().join("ddqn-p4-000012000").display().to_string();
    let got = super::ddqn::snapshot_members(dir.path(), &last, 3, 2000).expect("both there");
    let names: Vec<String> = got
        .iter()
        .map(|p| Path::new(p).file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["ddqn-u000010000", "ddqn-u000008000"]);
    assert!(super::ddqn::snapshot_members(dir.path(), &last, 1, 2000).unwrap().is_empty());
    let e = super::ddqn::snapshot_members(dir.path(), &last, 4, 2000).unwrap_err().to_string();
    assert!(e.contains("ddqn-u000006000") && e.contains("missing"), "{e}");
    let e = super::ddqn::snapshot_members(dir.path(), &last, 2, 20_000).unwrap_err().to_string();
    assert!(e.contains("need more than 12000 updates"), "{e}");
    let a = args(&["--snapshots", "3"]);
    assert_eq!((a.snapshots, a.snapshot_every), (3, 1000), "a period of 1,000 by default");
}

#[test]
fn the_plain_argmax_row_needs_a_margin() {
    let a = args(&["--seeds", "1", "--comfort-margin", "0"]);
    let list = policy_list(&a, &checkpoints(1, "ddqn"), &[]);
    assert!(list.iter().all(|p| p.row != ARGMAX_ROW && p.row != PAPER_SETUP_ROW));
    assert!(list.iter().all(|p| p.row != ENSEMBLE_ROW), "one seed is no ensemble");
    assert_eq!(list.len(), 4 + 3 + 1 + 1);
}

#[test]
fn a_cached_evaluation_stands_for_the_weights_it_evaluated() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ddqn/seed-1");
    std::fs::create_dir_all(&ck).unwrap();
    std::fs::write(ck.join("manifest.json"), r#"{"weights_xxh3": "00ff00ff00ff00ff"}"#).unwrap();
    let a = args(&["--seeds", "1"]);
    let list = policy_list(&a, &[(1, ck.clone(), Vec::new())], &[]);
    let ddqn = list.iter().find(|p| p.row == "PMP-DRL").unwrap();
    assert_eq!(weights_hash(ddqn).as_deref(), Some("00ff00ff00ff00ff"));
    let rule = list.iter().find(|p| p.row == "Rule based").unwrap();
    assert_eq!(weights_hash(rule), None, "a baseline has no weights");
    // Retrained: another hash, so the cached evaluation no longer matches.
    std::fs::write(ck.join("manifest.json"), r#"{"weights_xxh3": "1111222233334444"}"#).unwrap();
    let cached = json!({ "key": "ddqn-seed-1", "weights_xxh3": "00ff00ff00ff00ff" });
    assert_ne!(cached_weights(&cached), weights_hash(ddqn).as_deref());
    assert_eq!(cached_weights(&json!({ "key": "rule" })), None);
    // An ensemble's hash covers every member: one member retrained, another hash.
    let snap = dir.path().join("ddqn/seed-1-u");
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::write(snap.join("manifest.json"), r#"{"weights_xxh3": "aaaa"}"#).unwrap();
    let list = policy_list(&a, &[(1, ck.clone(), vec![snap.clone()])], &[]);
    let ens = list.iter().find(|p| p.row == "PMP-DRL").unwrap();
    assert_eq!(weights_hash(ens).as_deref(), Some("1111222233334444+aaaa"));
    std::fs::write(snap.join("manifest.json"), r#"{"weights_xxh3": "bbbb"}"#).unwrap();
    assert_eq!(weights_hash(ens).as_deref(), Some("1111222233334444+bbbb"));
}

#[test]
fn evaluations_from_before_the_margin_decided_by_argmax() {
    assert_eq!(cached_margin(&json!({ "key": "ddqn-seed-1" })), 0.0);
    assert_eq!(cached_margin(&json!({ "comfort_margin": null })), 0.0);
    assert_eq!(cached_margin(&json!({ "comfort_margin": 0.25 })), 0.25);
    assert!(!cached_guard(&json!({ "key": "ddqn-seed-1" })), "before the guard: unguarded");
    assert!(cached_guard(&json!({ "road_guard": true })));
}

#[test]
fn the_final_checkpoint_is_the_last_phase() {
    let dir = tempfile::tempdir().expect("temporary directory");
    for name in ["ddqn-p2-000200", "ddqn-p10-000900", "ddqn-p9-001000", "ddqn-u000040000"] {
        std::fs::create_dir(dir.path().join(name)).expect("checkpoint dir");
    }
    let last = super::ddqn::final_checkpoint(dir.path()).expect("a phase checkpoint");
    assert!(last.ends_with("ddqn-p10-000900"), "{last}");
    let empty = tempfile::tempdir().expect("temporary directory");
    let err = super::ddqn::final_checkpoint(empty.path()).expect_err("none there");
    assert!(err.to_string().contains("no phase checkpoint"), "{err}");
}

#[test]
fn training_logs_are_thinned_to_400_points_keeping_the_last() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let path = dir.path().join("training.jsonl");
    let lines: Vec<String> = (0..1001).map(|i| format!("{{\"updates\":{i}}}")).collect();
    std::fs::write(&path, lines.join("\n") + "\nnot json\n").expect("log written");
    let curve = super::ddqn::read_training_log(&path);
    assert!(curve.len() <= 401, "{}", curve.len());
    assert_eq!(curve.first().map(|v| v["updates"].clone()), Some(json!(0)));
    assert_eq!(curve.last().map(|v| v["updates"].clone()), Some(json!(1000)));
    assert!(super::ddqn::read_training_log(&dir.path().join("missing")).is_empty());
}

#[test]
fn stage_times_add_up_over_invocations() {
    let dir = tempfile::tempdir().expect("temporary directory");
    for _ in 0..2 {
        let mut stages = Stages::new(dir.path());
        stages.step(1, 2, "data").expect("stage");
        std::thread::sleep(std::time::Duration::from_millis(20));
        stages.finish().expect("finished");
    }
    let stages = Stages::new(dir.path());
    assert_eq!(stages.seconds.len(), 1, "{:?}", stages.seconds);
    assert!(stages.total() >= 0.04, "{}", stages.total());
}

#[test]
fn a_data_directory_without_ngsim_files_is_refused() {
    let dir = tempfile::tempdir().expect("temporary directory");
    std::fs::write(dir.path().join("notes.md"), "no data").expect("file");
    let out = dir.path().join("out");
    let a =
        args(&["--data", &dir.path().display().to_string(), "--out", &out.display().to_string()]);
    let err = super::data::make_plan(&a).expect_err("no NGSIM files");
    assert!(err.to_string().contains("no NGSIM files"), "{err}");
}

#[test]
fn the_synthetic_plan_is_the_papers_curriculum_and_is_stable() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let out = dir.path().display().to_string();
    let a = args(&["--out", &out, "--synth-minutes", "0.2"]);
    let plan = super::data::make_plan(&a).expect("plan");
    assert_eq!(plan.provenance, "synthetic");
    assert_eq!(
        plan.train,
        ["us-101:0750-0805", "i-80:1715-1730", "i-80:1600-1615", "us-101:0820-0835"]
    );
    assert_eq!(plan.test, ["i-80:1700-1715", "us-101:0805-0820"]);
    assert_eq!(plan.files.len(), 6);
    assert!(plan.files.iter().all(|f| f.is_file()), "{:?}", plan.files);
    assert!(plan.excerpt.as_deref().is_some_and(Path::is_file));
    // The DDQN starts on the excerpt's training vehicles unless told not to, and never
    // without the excerpt.
    assert!(plan.excerpt_phase);
    assert_eq!(plan.settings["excerpt_updates"], json!(2 * a.updates_per_phase));
    let no_training = args(&["--out", &out, "--synth-minutes", "0.2", "--no-excerpt-training"]);
    assert!(!super::data::make_plan(&no_training).expect("plan").excerpt_phase);
    let no_excerpt = args(&["--out", &out, "--synth-minutes", "0.2", "--no-excerpt"]);
    let p = super::data::make_plan(&no_excerpt).expect("plan");
    assert!(p.excerpt.is_none() && !p.excerpt_phase);
    // A second plan reuses the synthesised files and equals the first (a study resumes).
    assert_eq!(super::data::make_plan(&a).expect("plan again"), plan);
}

#[test]
fn the_replay_is_kept_across_phases_unless_reset_and_the_plan_says_which() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let out = dir.path().join("out").display().to_string();
    let kept = args(&["--out", &out, "--synth-minutes", "0.2"]);
    assert!(!kept.reset_replay);
    let plan = super::data::make_plan(&kept).expect("plan");
    assert_eq!(plan.settings["keep_replay"], json!(true));
    let reset = args(&["--out", &out, "--synth-minutes", "0.2", "--reset-replay"]);
    let plan = super::data::make_plan(&reset).expect("plan");
    // As the plans of studies from before the replay was kept: no key.
    assert!(plan.settings.get("keep_replay").is_none(), "{}", plan.settings);
}

#[test]
fn the_ddqn_encoder_is_the_pmp_imitation_network_unless_plain_is_asked() {
    let paper = args(&["--out", "study"]);
    assert_eq!(super::encoder_dir(&paper, 3), Path::new("study/imitation/pmp-seed-3"));
    let plain = args(&["--out", "study", "--encoder-training", "plain"]);
    assert_eq!(super::encoder_dir(&plain, 3), Path::new("study/imitation/encoder-seed-3"));
    assert!(Wrapper::try_parse_from(["reproduce", "--encoder-training", "both"]).is_err());
}

#[test]
fn the_plan_names_the_encoder_only_when_it_is_not_the_papers() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let out = dir.path().join("out").display().to_string();
    let paper = super::data::make_plan(&args(&["--out", &out, "--synth-minutes", "0.2"]));
    assert!(paper.expect("plan").settings.get("encoder_training").is_none());
    let plain = args(&["--out", &out, "--synth-minutes", "0.2", "--encoder-training", "plain"]);
    let plan = super::data::make_plan(&plain).expect("plan");
    assert_eq!(plan.settings["encoder_training"], json!("plain"));
}

#[test]
fn the_choice_weighs_the_last_phases_checkpoints_at_its_period_and_the_last() {
    let dir = tempfile::tempdir().expect("temporary directory");
    for name in [
        "ddqn-u000078000",
        "ddqn-u000082000",
        "ddqn-u000083000",
        "ddqn-u000120000",
        "ddqn-u000084000",
        "ddqn-p3-000080000",
        "ddqn-p4-000120000",
        "ddqn-u00008x000",
    ] {
        std::fs::create_dir(dir.path().join(name)).expect("checkpoint directory");
    }
    let last = dir.path().join("ddqn-p4-000120000").display().to_string();
    let got =
        super::ddqn::selection_candidates(dir.path(), &last, 80_000, 2_000).expect("candidates");
    let names: Vec<String> = got
        .iter()
        .map(|p| Path::new(p).file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    // Past the start of the last phase, on the period, in order; the curriculum's end last.
    assert_eq!(
        names,
        ["ddqn-u000082000", "ddqn-u000084000", "ddqn-u000120000", "ddqn-p4-000120000"]
    );
    let plan = |extra: &[&str]| {
        let out = dir.path().join("study").display().to_string();
        let mut a = vec!["--out", out.as_str(), "--synth-minutes", "0.2"];
        a.extend_from_slice(extra);
        super::data::make_plan(&args(&a)).expect("plan").settings
    };
    assert!(plan(&[]).get("select_checkpoint").is_none());
    let chosen = plan(&["--select-checkpoint", "validation", "--select-every", "2000"]);
    assert_eq!(chosen["select_checkpoint"], json!("validation"));
    assert_eq!(chosen["select_every"], json!(2000));
}

#[test]
fn render_only_writes_the_report_from_its_json_and_runs_nothing() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let out = dir.path().display().to_string();
    let none = super::run(&args(&["--out", &out, "--render-only"]));
    let err = format!("{:#}", none.expect_err("no report.json"));
    assert!(err.contains("report.json") && err.contains("does not exist"), "{err}");
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/reproduce/report.json");
    std::fs::copy(&docs, dir.path().join("report.json")).expect("report.json copied");
    super::run(&args(&["--out", &out, "--render-only"])).expect("rendered");
    let md = std::fs::read_to_string(dir.path().join("report.md")).expect("report.md");
    assert!(md.contains("DATA: SYNTHETIC"), "{}", &md[..md.len().min(300)]);
    // No stage ran: no plan, no data.
    assert!(!dir.path().join("plan.json").exists() && !dir.path().join("data").exists());
}

#[test]
fn the_choice_on_validation_is_refused_when_the_training_windows_are_split_already() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let out = dir.path().join("out").display().to_string();
    let mut plan =
        super::data::make_plan(&args(&["--out", &out, "--synth-minutes", "0.2"])).expect("plan");
    super::ddqn::validation_possible(&plan).expect("whole synthetic windows");
    // As a study of a few NGSIM files: trained on their train splits, tested on the rest.
    plan.train = vec!["us-101:0750-0805@train".into()];
    plan.test = vec!["us-101:0750-0805@test".into()];
    let err = format!("{:#}", super::ddqn::validation_possible(&plan).expect_err("refused"));
    assert!(err.contains("us-101:0750-0805@train") && err.contains("test set"), "{err}");
}
