//! Replays every `ctgraph_*.json` golden file (env episodes, dataset, MT19937 draws).

#[test]
fn every_ctgraph_vector_file_replays_exactly() {
    let files = testkit::family_files("ctgraph_");
    let mut failed = Vec::new();
    for path in &files {
        let report = envs::vectors::replay(path)
            .unwrap_or_else(|e| panic!("{}: cannot replay: {e}", path.display()));
        for m in &report.mismatches {
            eprintln!("{}: {m}", path.display());
        }
        eprintln!(
            "{}: {} checks, {} mismatches",
            path.display(),
            report.checks,
            report.mismatches.len()
        );
        if !report.passed() {
            failed.push(path.display().to_string());
        }
    }
    assert!(
        failed.is_empty(),
        "vector files with mismatches: {failed:?}"
    );
}
