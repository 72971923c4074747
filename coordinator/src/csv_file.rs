//! A CSV file written as a run goes, in whole batches of rows: rows are gathered in
//! memory and appended to the file at [`CsvFile::flush`] in one write. When a write
//! fails (a full disk), the file is cut back to its last whole batch, so it never ends
//! in half a line, and the error names the file.

use anyhow::{Context, Result};
use serde::Serialize;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct CsvFile {
    path: PathBuf,
    file: File,
    rows: csv::Writer<Vec<u8>>,
    /// Bytes of the file that are whole batches.
    len: u64,
    /// The length before the last batch (for [`CsvFile::undo_last`]).
    before: u64,
}

fn batch() -> csv::Writer<Vec<u8>> {
    // Headers are written by `create`; rows are tuples or structs without a header.
    csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::new())
}

impl CsvFile {
    /// Creates `dir/name` with its header line.
    pub fn create(dir: &Path, name: &str, header: &[&str]) -> Result<CsvFile> {
        let path = dir.join(name);
        let file =
            File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut f = CsvFile {
            path,
            file,
            rows: batch(),
            len: 0,
            before: 0,
        };
        f.rows
            .write_record(header)
            .with_context(|| format!("cannot write {}", f.path.display()))?;
        f.flush()?;
        Ok(f)
    }

    /// Adds a row to the batch.
    pub fn serialize<T: Serialize>(&mut self, row: T) -> Result<()> {
        self.rows
            .serialize(row)
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// Appends the batch to the file; on failure cuts the file back to its last whole
    /// batch.
    pub fn flush(&mut self) -> Result<()> {
        let rows = std::mem::replace(&mut self.rows, batch());
        let bytes = rows
            .into_inner()
            .map_err(|e| anyhow::anyhow!("{}", e.error()))
            .with_context(|| format!("cannot write {}", self.path.display()))?;
        if bytes.is_empty() {
            return Ok(());
        }
        if let Err(e) = self.file.write_all(&bytes) {
            let _ = self.file.set_len(self.len);
            return Err(e).with_context(|| format!("cannot write {}", self.path.display()));
        }
        self.before = self.len;
        self.len += bytes.len() as u64;
        Ok(())
    }

    /// Takes the last batch back out of the file (when a sibling file could not take
    /// its share of the same step).
    pub fn undo_last(&mut self) {
        if self.file.set_len(self.before).is_ok() {
            self.len = self.before;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_land_whole() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("x.csv");
        let mut f = CsvFile::create(tmp.path(), "x.csv", &["a", "b"]).unwrap();
        f.serialize((1, 2.5)).unwrap();
        f.serialize((2, 3.5)).unwrap();
        // Nothing reaches the file before the flush.
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "a,b\n");
        f.flush().unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "a,b\n1,2.5\n2,3.5\n"
        );
    }
}
