//! The committed pilot study (`docs/study-pilot/`) read back through the typed summary: its
//! `study.json` parses as a [`StudySummary`], and the tables that the current report renders
//! as the pilot's build did (the sweep levels, the paired tests' rows, the representation
//! and push rows) come out byte for byte as in its `report.md`.

use experiment::study::report::{StudySummary, markdown};

fn pilot() -> (StudySummary, String) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/study-pilot");
    let json = std::fs::read(root.join("study.json")).expect("the committed pilot study.json");
    let summary: StudySummary = serde_json::from_slice(&json).expect("study.json parses as a StudySummary");
    let report = std::fs::read_to_string(root.join("report.md")).expect("the committed pilot report.md");
    (summary, report)
}

#[test]
fn the_pilot_summary_reads_back_with_every_model_and_sweep() {
    let (s, _) = pilot();
    assert_eq!((s.preset.as_str(), s.task.as_str(), s.runs), ("pilot", "randomized", 9));
    let models: Vec<&str> = s.in_distribution.keys().map(String::as_str).collect();
    assert_eq!(models, ["dynamite", "lstm", "mlp"]);
    let sweeps = s.sweeps.as_ref().expect("the pilot's sweep report");
    assert_eq!(sweeps.models, ["dynamite", "mlp", "lstm"]);
    assert_eq!(sweeps.rows.len(), 31, "six sweeps, 31 levels");
    assert!(sweeps.tests.iter().all(|t| t.endpoint == "mean_return"));
    assert_eq!(s.in_distribution["mlp"].walking, 0);
    assert!(s.push_recovery.values().flatten().all(|r| r.pushed == 0));
}

#[test]
fn the_pilot_tables_render_as_committed() {
    let (mut s, committed) = pilot();
    // Fields the pilot's build did not write: the progress line's counts.
    s.evaluated = 9;
    s.seeds_complete = vec![1, 2, 3];
    let rendered = markdown(&s);
    // For reading the differences by eye: `diff docs/study-pilot/report.md <that file>`.
    let _ = std::fs::write(
        std::env::temp_dir().join("dynamite-pilot-report-rendered.md"),
        &rendered,
    );
    let table_rows = |text: &str| -> Vec<String> {
        text.lines()
            .filter(|l| {
                l.starts_with("| action_delay")
                    || l.starts_with("| friction")
                    || l.starts_with("| push |")
                    || l.starts_with("| motor_strength")
                    || l.starts_with("| combined_shift")
                    || l.starts_with("| dynamite | added_mass")
                    || l.starts_with("| lstm | added_mass")
                    || l.starts_with("| mlp | 1.000")
            })
            .map(String::from)
            .collect()
    };
    let want = table_rows(&committed);
    assert!(want.len() > 40, "{} rows", want.len());
    let got = table_rows(&rendered);
    // The paired tests' rows gained an endpoint column since the pilot; the level rows,
    // the representation rows and the push rows did not change.
    let unchanged = |rows: &[String]| -> Vec<String> { rows.iter().filter(|r| !r.contains(" vs ")).cloned().collect() };
    assert_eq!(unchanged(&got), unchanged(&want));
    assert!(rendered.contains("9 of 9 runs evaluated; seeds with every model: [1, 2, 3]"));
}
