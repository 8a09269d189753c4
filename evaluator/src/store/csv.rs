//! CSV dump of every table, for spreadsheets and pandas.
//!
//! One `<table>.csv` per table, header row first, rows in key order. Values: integers in
//! decimal, reals in Rust's shortest round-trip form (`f64` `Display`), NULL as an empty field,
//! text quoted per RFC 4180 when it holds a comma, quote or line break (`config_toml` does).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use rusqlite::types::ValueRef;

use super::schema::TABLES;
use super::{Store, StoreError};

impl Store {
    /// Writes `<dir>/<table>.csv` for every table the file's version has (creating `dir` if
    /// needed) and returns the files written. All tables are read in one read transaction, so
    /// the files agree with each other even while another process writes.
    pub fn dump_csv(&self, dir: impl AsRef<Path>) -> Result<Vec<PathBuf>, StoreError> {
        let dir = dir.as_ref();
        let io_err = |file: &Path| {
            let file = file.to_path_buf();
            move |source| StoreError::Csv {
                path: self.path.clone(),
                file,
                source,
            }
        };
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let op = "dumping CSV";
        let tx = self.conn.unchecked_transaction().map_err(self.err(op))?;
        let mut files = Vec::with_capacity(TABLES.len());
        for (table, order_by, _) in TABLES.iter().filter(|t| t.2 <= self.version) {
            let file = dir.join(format!("{table}.csv"));
            let mut out = BufWriter::new(fs::File::create(&file).map_err(io_err(&file))?);
            let mut stmt = tx
                .prepare(&format!("SELECT * FROM {table} ORDER BY {order_by}"))
                .map_err(self.err(op))?;
            let header: Vec<String> = stmt.column_names().map(quote).collect();
            writeln!(out, "{}", header.join(",")).map_err(io_err(&file))?;
            let n_columns = stmt.column_count();
            let mut rows = stmt.query([]).map_err(self.err(op))?;
            while let Some(row) = rows.next().map_err(self.err(op))? {
                let mut fields = Vec::with_capacity(n_columns);
                for idx in 0..n_columns {
                    fields.push(field(row.get_ref(idx).map_err(self.err(op))?));
                }
                writeln!(out, "{}", fields.join(",")).map_err(io_err(&file))?;
            }
            out.flush().map_err(io_err(&file))?;
            files.push(file);
        }
        tx.finish().map_err(self.err(op))?;
        Ok(files)
    }
}

/// One CSV field for an SQLite value.
fn field(value: ValueRef<'_>) -> String {
    match value {
        ValueRef::Null => String::new(),
        ValueRef::Integer(i) => i.to_string(),
        ValueRef::Real(x) => x.to_string(),
        ValueRef::Text(bytes) => quote(&String::from_utf8_lossy(bytes)),
        ValueRef::Blob(bytes) => bytes.iter().map(|b| format!("{b:02x}")).collect(),
    }
}

/// Quotes a text field per RFC 4180 when it needs it.
fn quote(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}
