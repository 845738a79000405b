//! Every CSV the repository ships under `results/` reads with a standard CSV reader: a
//! header, then rows with as many fields as the header (a label holding a comma, written
//! unquoted, once gave `fig14-reward.csv` rows of five fields under four).

use std::path::{Path, PathBuf};

fn csv_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            csv_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "csv") {
            out.push(path);
        }
    }
}

#[test]
fn every_results_csv_has_a_header_and_rows_of_its_width() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results");
    let mut files = Vec::new();
    csv_files(&root, &mut files);
    files.sort();
    assert!(
        files.len() >= 20,
        "only {} CSVs under results/",
        files.len()
    );
    let mut bad = Vec::new();
    for f in &files {
        // Not flexible: a row of another width is an error naming its line.
        let mut r = match csv::ReaderBuilder::new().flexible(false).from_path(f) {
            Ok(r) => r,
            Err(e) => {
                bad.push(format!("{}: {e}", f.display()));
                continue;
            }
        };
        let width = match r.headers() {
            Ok(h) if !h.is_empty() && h.iter().all(|c| !c.trim().is_empty()) => h.len(),
            Ok(h) => {
                bad.push(format!(
                    "{}: header {h:?} has an empty column name",
                    f.display()
                ));
                continue;
            }
            Err(e) => {
                bad.push(format!("{}: {e}", f.display()));
                continue;
            }
        };
        let mut rows = 0;
        for record in r.records() {
            match record {
                Ok(rec) => {
                    assert_eq!(rec.len(), width);
                    rows += 1;
                }
                Err(e) => {
                    bad.push(format!("{}: {e}", f.display()));
                    break;
                }
            }
        }
        if rows == 0 {
            bad.push(format!("{}: no rows", f.display()));
        }
    }
    assert!(
        bad.is_empty(),
        "{} of {} CSVs do not read:\n{}",
        bad.len(),
        files.len(),
        bad.join("\n")
    );
}
