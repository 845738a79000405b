//! The CSVs that training and evaluation append to.

use anyhow::Result;
use std::io::Write;
use std::path::Path;

/// Appends rows to a CSV, writing the header first when the file is new.
pub fn append_csv(path: &Path, header: &str, line: &str) -> Result<()> {
    let new = !path.exists();
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    if new {
        writeln!(f, "{header}")?;
    }
    writeln!(f, "{line}")?;
    Ok(())
}

/// Appends one serde row to a CSV through the `csv` crate (quoting as needed), writing the
/// header (the field names) first when the file is new.
pub fn append_row<T: serde::Serialize>(path: &Path, row: &T) -> Result<()> {
    let new = !path.exists();
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    let mut w = ::csv::WriterBuilder::new().has_headers(new).from_writer(f);
    w.serialize(row)?;
    w.flush()?;
    Ok(())
}
