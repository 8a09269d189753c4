//! `maskrl report csv`: each run's results store as CSV (`OUT/<run id>/<table>.csv`, one file
//! per table, as `evaluator::store::Store::dump_csv` writes them), for spreadsheets and pandas.

use std::collections::BTreeSet;
use std::path::PathBuf;

use anyhow::bail;

use evaluator::store::Store;

use super::RunsArgs;
use crate::report::runs;

#[derive(clap::Args)]
pub struct CsvArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// Folder the CSV files are written to, one sub-folder per run (created if missing).
    #[arg(long)]
    out: PathBuf,
}

pub(super) fn run(args: CsvArgs) -> anyhow::Result<usize> {
    let mut stores = Vec::new();
    let mut n_skipped = 0;
    for dir in &args.runs.runs {
        // `runs::load` checks the folder (one run, a config that parses) the way every
        // report does.
        let loaded = runs::load(dir).and_then(|r| {
            let store = Store::open_read_only(dir.join("results.sqlite"))?;
            Ok((r.stored.info.run_id, store))
        });
        match loaded {
            Ok(s) => stores.push(s),
            Err(e) => {
                eprintln!("maskrl report: left out {}: {e:#}", dir.display());
                n_skipped += 1;
            }
        }
    }
    let mut ids = BTreeSet::new();
    for (id, _) in &stores {
        if !ids.insert(id) {
            bail!(
                "two of the folders given hold run {id}: their CSV files would share \
                 {}/{id}; give one folder per run",
                args.out.display()
            );
        }
    }
    for (id, store) in &stores {
        for file in store.dump_csv(args.out.join(id))? {
            println!("{}", file.display());
        }
    }
    Ok(n_skipped)
}
