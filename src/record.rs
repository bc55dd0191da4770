//! Per-episode metric records and the `progress.csv` writer.
//!
//! A [`Row`] is an ordered list of `(column, value)` pairs. [`CsvLog`] writes
//! the header from the first row and refuses a later row whose columns differ
//! (a silent column shift would corrupt every downstream plot). Values are
//! written with Rust's shortest round-trip formatting, so the CSV of two
//! identical runs is byte-identical.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{NlbacError, Result};

/// One CSV row: column names and their formatted values, in order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Row(pub Vec<(String, String)>);

impl Row {
    /// Append a column.
    pub fn push(&mut self, name: impl Into<String>, value: impl ToString) -> &mut Self {
        self.0.push((name.into(), value.to_string()));
        self
    }

    /// The value of a column, if present.
    pub fn get(&self, name: &str) -> Option<&str> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }
}

/// The records of the CSV file at `path` (the header first), as the csv
/// crate reads them: quoted fields may hold commas, quotes and newlines.
pub fn read_records(path: &Path) -> Result<Vec<csv::StringRecord>> {
    parse_records(path, &std::fs::read(path).map_err(|e| NlbacError::io(path, e))?)
}

/// The records of `bytes`, the text of the CSV file `path` (named in errors).
fn parse_records(path: &Path, bytes: &[u8]) -> Result<Vec<csv::StringRecord>> {
    let mut reader = csv::ReaderBuilder::new().has_headers(false).from_reader(bytes);
    reader.records().map(|r| r.map_err(|e| csv_error(path, e))).collect()
}

/// `records` as CSV text (fields quoted only where needed, `\n` line ends:
/// plain values are written exactly as `join(",")` would).
fn to_csv<'a>(path: &Path, records: impl IntoIterator<Item = Vec<&'a str>>) -> Result<Vec<u8>> {
    let mut writer = csv::WriterBuilder::new().has_headers(false).from_writer(Vec::new());
    for record in records {
        writer.write_record(record).map_err(|e| csv_error(path, e))?;
    }
    writer.into_inner().map_err(|e| NlbacError::InvalidArgument(format!("{}: {e}", path.display())))
}

fn csv_error(path: &Path, e: csv::Error) -> NlbacError {
    match e.into_kind() {
        csv::ErrorKind::Io(io) => NlbacError::io(path, io),
        other => NlbacError::InvalidArgument(format!("{}: not a valid CSV file: {other:?}", path.display())),
    }
}

/// An append-only CSV file with a fixed header.
pub struct CsvLog {
    path: PathBuf,
    header: Option<Vec<String>>,
}

impl CsvLog {
    /// Open (or create) `path`; an existing header is read and enforced.
    pub fn open(path: &Path) -> Result<Self> {
        let header = if path.exists() { read_records(path)?.first().map(|h| h.iter().map(str::to_string).collect()) } else { None };
        Ok(Self { path: path.to_path_buf(), header })
    }

    /// Append one row (writing the header first if the file is new).
    pub fn append(&mut self, row: &Row) -> Result<()> {
        let names: Vec<String> = row.0.iter().map(|(n, _)| n.clone()).collect();
        let mut records: Vec<Vec<&str>> = Vec::with_capacity(2);
        match &self.header {
            Some(h) if *h != names => {
                return Err(NlbacError::InvalidArgument(format!("{}: row columns {:?} differ from the header {:?}", self.path.display(), names, h)))
            }
            Some(_) => {}
            None => records.push(names.iter().map(String::as_str).collect()),
        }
        records.push(row.0.iter().map(|(_, v)| v.as_str()).collect());
        let text = to_csv(&self.path, records)?;
        let mut f = OpenOptions::new().create(true).append(true).open(&self.path).map_err(|e| NlbacError::io(&self.path, e))?;
        let length_before = f.metadata().map_err(|e| NlbacError::io(&self.path, e))?.len();
        if let Err(e) = f.write_all(&text).and_then(|()| f.flush()) {
            // A full disk may take part of the row: cut it off again, so the
            // file holds whole rows only (best effort; a resume also drops
            // an unterminated last line, see `truncate_rows`).
            let _ = f.set_len(length_before);
            return Err(NlbacError::io(&self.path, e));
        }
        if self.header.is_none() {
            self.header = Some(names);
        }
        Ok(())
    }

    /// Keep the header and the first `rows` data rows (used on resume, to drop
    /// episodes logged after the checkpoint that is resumed from).
    ///
    /// An unterminated last line is dropped first: [`CsvLog::append`] ends
    /// every row with `\n`, so such a line is a row cut short by a process
    /// killed inside its write, and that row's episode came after the last
    /// save (a row is appended before its episode's checkpoint).
    pub fn truncate_rows(path: &Path, rows: usize) -> Result<()> {
        if !path.exists() {
            return Ok(());
        }
        let bytes = std::fs::read(path).map_err(|e| NlbacError::io(path, e))?;
        let whole_lines = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |last| last + 1);
        let records = parse_records(path, &bytes[..whole_lines])?;
        let kept = records.iter().take(rows + 1).map(|r| r.iter().collect());
        crate::util::write_atomic(path, &to_csv(path, kept)?)
    }
}
