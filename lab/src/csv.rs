//! The CSVs that training and evaluation write, all through the `csv` crate: one serde row
//! struct per file, whose field names are the header.
//!
//! A column whose text is fixed by a format (a float at a given precision, or Rust's
//! shortest `Display` of an `f64`, which the `csv` crate's own float writer does not
//! match: it writes `-8.0` for `-8` and exponents for large values) is serialised through
//! [`Fixed`], [`Sci`] or [`plain`] with `#[serde(serialize_with = "...")]`.

use anyhow::Result;
use serde::{Serialize, Serializer};
use std::path::Path;

/// Appends one serde row to a CSV through the `csv` crate (quoting as needed), writing the
/// header (the field names) first when the file is new.
pub fn append_row<T: Serialize>(path: &Path, row: &T) -> Result<()> {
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

/// The header line of `T`'s CSV (its field names, comma-separated, no line end).
pub fn header<T: Serialize + Default>() -> Result<String> {
    let mut w = ::csv::Writer::from_writer(Vec::new());
    w.serialize(T::default())?;
    let text = String::from_utf8(w.into_inner()?)?;
    Ok(text.lines().next().unwrap_or_default().to_string())
}

/// The CSV text of `rows`: the header, then one record per row, each ended by `\n`. The
/// header is written even when there are no rows.
pub fn to_text<T: Serialize + Default>(rows: &[T]) -> Result<String> {
    if rows.is_empty() {
        return Ok(header::<T>()? + "\n");
    }
    let mut w = ::csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)?;
    }
    Ok(String::from_utf8(w.into_inner()?)?)
}

/// Writes `rows` to `path` as [`to_text`] does (replacing the file).
pub fn write_rows<T: Serialize + Default>(path: &Path, rows: &[T]) -> Result<()> {
    std::fs::write(path, to_text(rows)?)?;
    Ok(())
}

/// Serialises a float as `format!("{v:.N}")` (`N` decimals):
/// `#[serde(serialize_with = "Fixed::<6>::serialize")]`.
pub struct Fixed<const N: usize>;

impl<const N: usize> Fixed<N> {
    /// The field's text.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{v:.N$}"))
    }
}

/// Serialises a float as `format!("{v:.Ne}")` (`N` decimals of the mantissa):
/// `#[serde(serialize_with = "Sci::<6>::serialize")]`.
pub struct Sci<const N: usize>;

impl<const N: usize> Sci<N> {
    /// The field's text.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{v:.N$e}"))
    }
}

/// Serialises a float as `format!("{v}")` (the shortest text that reads back, no exponent).
pub fn plain<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Default, Serialize)]
    struct Probe {
        name: String,
        count: usize,
        #[serde(serialize_with = "Fixed::<3>::serialize")]
        three: f64,
        #[serde(serialize_with = "Fixed::<0>::serialize")]
        zero: f64,
        #[serde(serialize_with = "Sci::<6>::serialize")]
        lr: f64,
        #[serde(serialize_with = "plain")]
        snr: f64,
        #[serde(rename = "free text")]
        note: String,
    }

    const VALUES: [f64; 12] = [
        0.0,
        -0.0,
        -8.0,
        0.5,
        2.25,
        1.0 / 3.0,
        -2.0 / 3.0,
        1e-7,
        12345678901234567890.0,
        0.0009995,
        f64::NAN,
        f64::INFINITY,
    ];

    /// The float columns read exactly as the hand-made `format!` lines did.
    #[test]
    fn formatted_columns_match_format() {
        let rows: Vec<Probe> = VALUES
            .iter()
            .enumerate()
            .map(|(i, &v)| Probe {
                name: format!("s{i}"),
                count: i * 1000,
                three: v,
                zero: v,
                lr: v,
                snr: v,
                note: if i % 2 == 0 {
                    String::new()
                } else {
                    "a b/c;d".into()
                },
            })
            .collect();
        let mut expected = String::from("name,count,three,zero,lr,snr,free text\n");
        for r in &rows {
            expected += &format!(
                "{},{},{:.3},{:.0},{:.6e},{},{}\n",
                r.name, r.count, r.three, r.zero, r.lr, r.snr, r.note
            );
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
    }

    /// No rows: the header alone, as the hand-made writers wrote it.
    #[test]
    fn an_empty_table_is_its_header() {
        assert_eq!(
            to_text::<Probe>(&[]).unwrap(),
            "name,count,three,zero,lr,snr,free text\n"
        );
        assert_eq!(
            header::<Probe>().unwrap(),
            "name,count,three,zero,lr,snr,free text"
        );
    }

    /// A field holding a comma or a quote is quoted (the hand-made lines broke the row).
    #[test]
    fn a_comma_is_quoted() {
        let r = Probe {
            note: "a, \"b\"".into(),
            ..Default::default()
        };
        let text = to_text(&[r]).unwrap();
        assert_eq!(
            text.lines().nth(1).unwrap(),
            ",0,0.000,0,0.000000e0,0,\"a, \"\"b\"\"\""
        );
    }

    /// Appending writes the header once, then the rows.
    #[test]
    fn append_row_writes_the_header_once() {
        let path = std::env::temp_dir().join(format!("lab-csv-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let rows: Vec<Probe> = VALUES[..3]
            .iter()
            .map(|&v| Probe {
                three: v,
                ..Default::default()
            })
            .collect();
        for r in &rows {
            append_row(&path, r).unwrap();
        }
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(text, to_text(&rows).unwrap());
    }
}
